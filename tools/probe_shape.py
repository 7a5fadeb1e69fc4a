"""How much of the catheter's configuration does a shape representation carry? A linear probe of each,
beside the true-configuration oracle, on a simulated seed.

  python tools/probe_shape.py --seed 61 [--num_sequences 32] [--folds 4] [--centerline] [--out runs/probe-shape]

Simulates `--num_sequences` recordings of the 'small' preset at `--seed` (use seeds nothing was tuned
on), runs ViBe, the tip angle and the links reading as `cforce.prepare` does, and reads each frame's
shape several ways.
Each representation gets the same linear model as the classical baseline (`cforce.baselines`: causal
history, standardised ridge, strength chosen by grouped CV), fitted and tested over sequence-grouped
folds. Printed (and written to OUT/probe.json):

  representation (test MAE, N)       what the ridge model reads per frame
    image geometry (the baseline)    tip angle + moments of the S-px shape image
    full-resolution moments          tip angle + moments of the full-resolution ViBe mask
    links reading                    tip angle + `cforce.preprocess.links` (the joints' bending off the
                                     tube's edges, the tissue angle): what the shipped networks read
    image geometry + links reading   both (the `ridge_links` baseline of every evaluation)
    true links descriptor            tip angle + the same descriptor from the true joint chain
    centerline (--centerline)        tip angle + `cforce.preprocess.centerline` on the ViBe mask
    centerline, true mask            the same on the simulator's true catheter mask
    true joint chain                 tip angle + the centerline's bend and position entries computed
                                     from the true joint chain (`centerline.true_features`)
    oracle                           the true configuration q and the tissue angle
  and the median and the noise floor;
  readout error of the links reading against the true joint chain (median and 95th percentile |error|
  per entry, deg), and with --centerline of the centerline: |ViBe − true mask| per entry, over all
  frames and over the first ten frames of each sequence (while the stage lifts the phantom into view,
  ViBe's mask is worst), and against the true joint chain. The centerline costs 0.1–0.3 s a frame.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import zlib
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cforce import cli
from cforce import baselines
from cforce.data import recording, sim
from cforce.errors import cli_main
from cforce.io import atomic_write_text
from cforce.preprocess import centerline, history, links, moments, shape, tip_angle
from cforce.preprocess import frames as frames_lib


def read_recording(rec: recording.Recording, image_size: int, seed: int = 0,
                   with_centerline: bool = False) -> dict[str, np.ndarray]:
  """Per-frame shape readings of one recording (ViBe seeded as cforce.prepare seeds it)."""
  key = jax.random.fold_in(jax.random.key(seed), zlib.crc32(rec.name.encode()))
  init_key, step_key = jax.random.split(key)
  state = frames_lib.vibe_init(init_key, rec.frames[0] if rec.background is None else rec.background)
  phi, scale = float(rec.meta['tissue_angle_deg']), float(rec.meta['mm_per_px'])
  box = jnp.asarray(shape.crop_box(rec.frames.shape[1:3]), jnp.float32)
  out = {k: [] for k in ('angle', 'small', 'masks', 'cl', 'cl_true', 'links', 'links_ok')}
  last = None
  for frame, k, true_mask in zip(rec.frames, jax.random.split(step_key, rec.num_frames), rec.truth['mask']):
    state, mask = frames_lib.vibe_step(state, frame, k)
    tip = tip_angle.tip_angle(frame, phi, scale)
    out['angle'].append(float(tip.angle_deg))
    out['small'].append(np.asarray(shape.masked_frame(frame, mask, box, image_size)))
    out['masks'].append(np.asarray(mask))
    values, ok = links.read(frame, np.asarray(tip.centroid_xy), float(tip.axis_deg), bool(tip.valid), phi, scale)
    filled, last = links.carry_forward(values, ok, last)
    out['links'].append(filled)
    out['links_ok'].append(ok)
    if with_centerline:
      args = (tip.centroid_xy, tip.axis_deg, tip.valid, jnp.float32(phi))
      out['cl'].append(np.asarray(centerline.features(frame, mask, *args, mm_per_px=scale)))
      out['cl_true'].append(np.asarray(centerline.features(frame, jnp.asarray(true_mask), *args, mm_per_px=scale)))
  masks = np.stack(out.pop('masks'))
  joints = rec.truth['joints_px']
  result = {
      'angle': np.asarray(out['angle']), 'moments_small': moments.shape_moments(np.stack(out['small'])),
      'moments_full': moments.mask_moments(masks),
      'links': links.fill_leading(np.stack(out['links']), np.stack(out['links_ok'])),
      'links_ok': np.stack(out['links_ok']),
      'links_true': np.stack([np.concatenate([links.true_reading(j), [links.true_attitude(j, phi)]]) for j in joints]),
      'force': rec.force, 'q': rec.truth['q'], 'force_true': rec.truth['force_true'], 'tissue_angle_deg': phi}
  if with_centerline:
    result.update(cl=np.stack(out['cl']), cl_true=np.stack(out['cl_true']),
                  joints=np.stack([centerline.true_features(j, phi, scale) for j in joints]))
  return result


def designs(r: Mapping) -> dict[str, np.ndarray]:
  """The ridge model's design matrix of each representation for one recording's readings."""
  angle = np.deg2rad(r['angle'])[:, None]
  tissue = np.full_like(angle, np.deg2rad(r['tissue_angle_deg']))
  reps = {
      'image geometry (the baseline)': np.concatenate([r['moments_small'], angle], 1),
      'full-resolution moments': np.concatenate([r['moments_full'], angle], 1),
      'links reading': np.concatenate([angle, r['links']], 1),
      'image geometry + links reading': np.concatenate([r['moments_small'], angle, r['links']], 1),
      'true links descriptor': np.concatenate([angle, r['links_true'], tissue], 1),
  }
  if 'cl' in r:
    k = len(centerline.ARC_MM)
    reps.update({
        'centerline': np.concatenate([angle, r['cl'][:, :3 * k + 1]], 1),
        'centerline, true mask': np.concatenate([angle, r['cl_true'][:, :3 * k + 1]], 1),
        'true joint chain': np.concatenate([angle, r['joints']], 1)})
  out = {name: history.causal_history(x.astype(np.float64)) for name, x in reps.items()}
  out['oracle'] = baselines.configuration_design(r, r['tissue_angle_deg'])
  return out


def cross_validate(readings: Sequence[Mapping], folds: int) -> dict[str, float]:
  """Mean test MAE over sequence-grouped folds (sequence i in fold i mod `folds`) per representation."""
  per = [designs(r) for r in readings]
  fold_of = np.arange(len(readings)) % folds
  result = {}
  for name in per[0]:
    result[name] = baselines.cross_validated_mae([p[name] for p in per], [r['force'] for r in readings], folds)
  maes = []
  for f in range(folds):
    train_force = np.concatenate([r['force'] for r, k in zip(readings, fold_of) if k != f])
    test_force = np.concatenate([r['force'] for r, k in zip(readings, fold_of) if k == f])
    maes.append(float(np.abs(test_force - np.median(train_force, 0)).mean()))
  result['median'] = float(np.mean(maes))
  result['noise floor'] = float(np.mean(np.abs(np.concatenate([r['force_true'] - r['force'] for r in readings]))))
  return result


def links_readout_error(readings: Sequence[Mapping]) -> dict[str, list[float]]:
  """Median and 95th-percentile |error| (deg) of each links entry against the true joint chain, over
  the frames where it was read."""
  got = np.concatenate([r['links'] for r in readings])
  true = np.concatenate([r['links_true'] for r in readings])
  ok = np.concatenate([r['links_ok'] for r in readings])
  err = np.where(ok, np.abs(np.degrees(got - true)), np.nan)
  return {'median deg': [round(float(v), 4) for v in np.nanmedian(err, 0)],
          'p95 deg': [round(float(v), 3) for v in np.nanpercentile(err, 95, 0)],
          'read fraction': [round(float(v), 3) for v in ok.mean(0)]}


def readout_error(readings: Sequence[Mapping]) -> dict[str, list[float]]:
  """Median |error| per arc position: bend (deg) and position (mm) of the ViBe-mask centerline against
  the true-mask one, over all frames and the first ten, and against the true joint chain."""
  k = len(centerline.ARC_MM)

  def stats(a, b):
    found = a[:, -1] > 0
    a, b = a[found], b[found]
    bend = np.degrees(np.median(np.abs(a[:, :k] - b[:, :k]), 0))
    pos = np.median(np.hypot(a[:, k:2 * k] - b[:, k:2 * k], a[:, 2 * k:3 * k] - b[:, 2 * k:3 * k]), 0)
    return [round(float(v), 3) for v in bend], [round(float(v), 4) for v in pos]

  cl = np.concatenate([r['cl'] for r in readings])
  cl_true = np.concatenate([r['cl_true'] for r in readings])
  early = np.concatenate([r['cl'][:10] for r in readings]), np.concatenate([r['cl_true'][:10] for r in readings])
  joints = np.concatenate([np.concatenate([r['joints'], r['cl'][:, 3 * k:]], 1) for r in readings])
  out = {}
  for name, (a, b) in {'vs true mask': (cl, cl_true), 'vs true mask, first 10 frames': early,
                       'vs true joint chain': (cl, joints)}.items():
    bend, pos = stats(a, b)
    out[f'bend deg, {name}'] = bend
    out[f'position mm, {name}'] = pos
  return out


@cli_main
def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  p = argparse.ArgumentParser(prog='probe_shape', description=__doc__.split('\n\n')[0])
  p.add_argument('--seed', type=int, default=61, help='simulator seed (one nothing was tuned on)')
  p.add_argument('--num-sequences', type=int, default=32)
  p.add_argument('--folds', type=int, default=4)
  p.add_argument('--image-size', type=int, default=32, help='S of the baseline\'s shape image (the demo\'s)')
  p.add_argument('--centerline', action='store_true', help='also probe the (slow) centerline')
  p.add_argument('--out', default='')
  args = cli.parse_args(p, argv[1:])
  out = pathlib.Path(args.out or f'runs/probe-shape-seed{args.seed}')
  raw = out / 'raw'
  if not (raw.is_dir() and recording.list_recordings(raw)):
    sim.simulate_dataset(raw, args.num_sequences, args.seed, 'small')
  readings = []
  for path in recording.list_recordings(raw):
    print(f'reading {path.name}', file=sys.stderr, flush=True)
    readings.append(read_recording(recording.load_recording(path), args.image_size,
                                   with_centerline=args.centerline))
  result = {'seed': args.seed, 'sequences': len(readings), 'folds': args.folds,
            'test_mae': cross_validate(readings, args.folds),
            'links_readout': {'entries': list(links.feature_names()), **links_readout_error(readings)}}
  if args.centerline:
    result.update(readout=readout_error(readings), arc_mm=list(centerline.ARC_MM))
  oracle = result['test_mae']['oracle']
  print(f'\nlinear probe, seed {args.seed}, {len(readings)} sequences, {args.folds}-fold CV (test MAE, N):')
  print('| representation | MAE | / oracle |\n|---|---|---|')
  for name, v in result['test_mae'].items():
    print(f'| {name} | {v:.4f} | {v / oracle:.2f} |')
  print(f'\nlinks readout error against the true joint chain ({", ".join(links.feature_names())}):')
  for name, v in result['links_readout'].items():
    print(f'  {name}: {v}')
  if args.centerline:
    print(f'\ncenterline readout error (median |error| at arc {list(centerline.ARC_MM)} mm):')
    for name, v in result['readout'].items():
      print(f'  {name}: {v}')
  atomic_write_text(out / 'probe.json', json.dumps(result, indent=2) + '\n')
  return 0


if __name__ == '__main__':
  main()
