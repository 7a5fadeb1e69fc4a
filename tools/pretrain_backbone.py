#!/usr/bin/env python
"""Pretrains a backbone on the simulator's ground truth: a stand-in for ImageNet / UCF101 weights
that nobody has to download.

  python tools/pretrain_backbone.py --config experiments/small.py --modality shape \
      --out weights/sim-shape [--seed 101] [--num_sequences 64] [--steps 1500] [--batch 64]
      [--config.FIELD=VALUE ...]
  python -m cforce.train --config experiments/small.py --workdir runs/x \
      --config.model.backbone.weights=weights/sim-shape --config.model.backbone.weights_flow=weights/sim-flow

The config names the backbone (`model.backbone.depth`, `variant`, `width`, the flow stream's
overrides), the image size, flow stack and preprocessing; `--seed`/`--num_sequences` simulate a
dataset of its own (prepared like the config's), so the sequences a network is later evaluated on
are never seen here. Targets per frame, from each recording's truth.npz (z-scored):

  shape  the catheter's geometry in the frame: the tip's axis (sin, cos of twice its angle), the tip
         position (x, y in frame widths), and the area, centroid and second moments of the true
         catheter mask (`moments.mask_moments`)
  flow   the motion behind each of the L stacked flow fields: the change of those quantities from
         frame t−k−1 to t−k, k = 0..L−1

A ResNet with a linear head is fitted by Adam on MSE (BatchNorm in training mode) over random frames;
one sequence in five is held out and the R² per target on it is printed and written to
OUT/pretrain.json. OUT holds the backbone (variables.npz + meta.json, the layout of
tools/convert_resnet.py), so `model.backbone.weights` / `weights_flow` load it like a converted one.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shlex
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from cforce import experiment
from cforce.data import dataset
from cforce.data import pipeline
from cforce.data import recording
from cforce.errors import ConfigError, cli_main
from cforce.models import convert
from cforce.models import estimator
from cforce.models import resnet
from cforce.preprocess import moments

RECALIBRATION_BATCHES = 100  # 0.9^100: the running statistics forget the training-time ones
SHAPE_TARGETS = ('tip_axis_sin2', 'tip_axis_cos2', 'tip_x', 'tip_y', *(f'mask_{n}' for n in moments.NAMES))


def truth_targets(truth: dict[str, np.ndarray], frame_width: int) -> np.ndarray:
  """(T, 10) float64 per-frame geometry of one recording's ground truth (names in SHAPE_TARGETS).

  The tip's orientation is its axis in the image (sin and cos of twice the angle: an axis has no
  direction), not the angle to the tissue, which a shape image without the tissue does not show.
  """
  axis = np.deg2rad(np.asarray(truth['tip_axis_deg'], np.float64))
  tip = np.asarray(truth['tip_xy_px'], np.float64) / frame_width
  return np.concatenate([np.sin(2 * axis)[:, None], np.cos(2 * axis)[:, None], tip,
                         moments.mask_moments(truth['mask']).astype(np.float64)], axis=1)


def motion_targets(geometry: np.ndarray, flow_stack: int) -> np.ndarray:
  """(T, 10·L) changes of (T, 10) geometry behind each stacked flow field: column block k is
  geometry[t−k] − geometry[t−k−1] (zero before the first frame), matching `pipeline.stack_flow`."""
  step = np.diff(geometry, axis=0, prepend=geometry[:1])
  blocks = []
  for k in range(flow_stack):
    shifted = np.zeros_like(step)
    shifted[k:] = step[:len(step) - k] if k else step
    blocks.append(shifted)
  return np.concatenate(blocks, axis=1)


class Regressor(nn.Module):
  """A ResNet backbone (its variables under 'backbone', as the estimator names them) and a linear head."""

  backbone: nn.Module
  outputs: int

  @nn.compact
  def __call__(self, x, train: bool):
    return nn.Dense(self.outputs, name='head')(self.backbone(x, train=train))


def _frames(examples, raw_dir: pathlib.Path, modality: str, flow_stack: int):
  """(inputs (N, S, S, C) uint8, targets (N, K) float64, sequence id (N,)) of every frame."""
  xs, ys, ids = [], [], []
  for i, e in enumerate(examples):
    path = raw_dir / str(e['name']) / recording.TRUTH
    if not path.is_file():
      raise ConfigError(f'{path}: missing (pretraining needs simulated recordings with ground truth)')
    with np.load(path, allow_pickle=False) as f:
      truth = {k: f[k] for k in ('mask', 'tip_axis_deg', 'tip_xy_px')}
    geometry = truth_targets(truth, int(truth['mask'].shape[2]))
    if len(geometry) != int(e['length']):
      raise ConfigError(f'{raw_dir / str(e["name"])}: {len(geometry)} truth frames, {int(e["length"])} prepared')
    if modality == 'shape':
      xs.append(np.asarray(e['shape']))
      ys.append(geometry)
    else:
      xs.append(pipeline.stack_flow(np.asarray(e['flow']), flow_stack))
      ys.append(motion_targets(geometry, flow_stack))
    ids.append(np.full(len(geometry), i))
  return np.concatenate(xs), np.concatenate(ys), np.concatenate(ids)


def r2(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
  """Coefficient of determination per column."""
  ss_res = ((pred - target) ** 2).sum(0)
  ss_tot = ((target - target.mean(0)) ** 2).sum(0)
  return 1.0 - ss_res / np.maximum(ss_tot, 1e-12)


def pretrain(config, modality: str, out: pathlib.Path, *, steps: int, batch: int, seed: int = 0,
             log=print) -> dict:
  """Fits the config's `modality` backbone to the ground truth of its dataset; writes OUT. Returns
  what OUT/pretrain.json holds: 'r2_held_out' {target: R² on the held-out sequences}, the mean MSE
  (z-scored targets) of the first and last tenth of the steps, 'steps', 'seconds', frame counts."""
  config = experiment.resolve_config(config)
  data_dir = experiment.ensure_dataset(config.data)
  examples = dataset.read_all(data_dir)
  flow_stack = int(config.data.flow_stack)
  x, y, ids = _frames(examples, pathlib.Path(config.data.raw_dir), modality, flow_stack)
  names = list(SHAPE_TARGETS) if modality == 'shape' else [
      f'd{n}_{k}' for k in range(flow_stack) for n in SHAPE_TARGETS]
  held = ids % 5 == 4
  mean, std = y[~held].mean(0), y[~held].std(0) + 1e-9
  z = ((y - mean) / std).astype(np.float32)
  depth, variant, width = estimator.backbone_architecture(config.model, modality)
  backbone = resnet.ResNet(depth=depth, variant=variant, in_channels=x.shape[-1], width=width)
  model = Regressor(backbone=backbone, outputs=z.shape[1])
  norm = config.model.backbone.get(f'normalization_{modality}', 'keras_caffe' if modality == 'shape' else 'flow')
  variables = model.init(jax.random.PRNGKey(seed), jnp.zeros((1, *x.shape[1:]), jnp.float32), train=False)
  params, batch_stats = variables['params'], variables['batch_stats']
  tx = optax.adam(optax.warmup_cosine_decay_schedule(0.0, 1e-3, min(100, steps // 10), steps))
  opt_state = tx.init(params)

  @jax.jit
  def step(params, batch_stats, opt_state, xb, yb):
    def loss_fn(p):
      pred, upd = model.apply({'params': p, 'batch_stats': batch_stats}, resnet.normalize(xb, norm),
                              train=True, mutable=['batch_stats'])
      return jnp.mean((pred - yb) ** 2), upd['batch_stats']
    (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), new_stats, opt_state, loss

  @jax.jit
  def recalibrate(params, batch_stats, xb):
    _, upd = model.apply({'params': params, 'batch_stats': batch_stats}, resnet.normalize(xb, norm),
                         train=True, mutable=['batch_stats'])
    return upd['batch_stats']

  @jax.jit
  def predict(params, batch_stats, xb):
    return model.apply({'params': params, 'batch_stats': batch_stats}, resnet.normalize(xb, norm), train=False)

  rng = np.random.default_rng(seed)
  train_idx = np.flatnonzero(~held)
  t0 = time.time()
  losses = []
  for s in range(steps):
    b = rng.choice(train_idx, batch, replace=len(train_idx) < batch)
    params, batch_stats, opt_state, loss = step(params, batch_stats, opt_state, x[b], z[b])
    losses.append(float(loss))
    if (s + 1) % max(1, steps // 10) == 0:
      log(f'cforce: pretrain {modality} step {s + 1}/{steps} loss {float(loss):.4f} ({time.time() - t0:.0f} s)')
  # The running BatchNorm statistics trail the weights of the last steps; re-estimate them with the
  # final weights (what the frozen backbone computes features with) before anything is measured.
  for _ in range(RECALIBRATION_BATCHES):
    batch_stats = recalibrate(params, batch_stats, x[rng.choice(train_idx, batch, replace=len(train_idx) < batch)])
  pred = np.concatenate([np.asarray(predict(params, batch_stats, chunk))
                         for chunk in np.array_split(x[held], max(1, int(held.sum()) // 256))])
  scores = dict(zip(names, r2(pred, z[held]).tolist()))
  variables = {'params': params['backbone'], 'batch_stats': batch_stats['backbone']}
  convert.save_converted(jax.tree_util.tree_map(np.asarray, variables), out, depth=depth, variant=variant,
                         source=f'cforce sim-truth pretraining ({modality}, {len(examples)} sequences of '
                                f'{config.data.raw_dir})', overwrite=True)
  tenth = max(1, steps // 10)
  result = {'modality': modality, 'targets': names, 'r2_held_out': scores, 'steps': steps, 'batch': batch,
            'loss_first': float(np.mean(losses[:tenth])), 'loss_last': float(np.mean(losses[-tenth:])),
            'seconds': time.time() - t0, 'frames': int(len(x)), 'held_out_frames': int(held.sum()),
            'dataset': str(data_dir)}
  (out / 'pretrain.json').write_text(json.dumps(result, indent=2) + '\n')
  return result


@cli_main
def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  p = argparse.ArgumentParser(prog='pretrain_backbone', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--config', required=True, help='an experiments/*.py file: backbone, image size, flow stack')
  p.add_argument('--modality', choices=estimator.MODALITIES, default='shape')
  p.add_argument('--out', required=True, help='output folder (replaced if it exists)')
  p.add_argument('--seed', type=int, default=101, help='simulator seed of the pretraining dataset')
  p.add_argument('--num-sequences', type=int, default=64)
  p.add_argument('--steps', type=int, default=1500)
  p.add_argument('--batch', type=int, default=64)
  args, overrides = experiment.parse_tool_args(p, argv[1:])
  modality, out, seed, num, steps, batch = (args.modality, args.out, args.seed, args.num_sequences,
                                            args.steps, args.batch)
  config = experiment.config_from_file(args.config, overrides)
  d = config.data
  d.sim_seed, d.sim_num_sequences = seed, num
  tag = f'{d.sim_preset}-seed{seed}-n{num}'
  d.raw_dir = f'data/raw/pretrain-{tag}'
  d.dir = f'data/prepared/pretrain-{tag}-s{d.image_size}-L{d.flow_stack}-f{d.flow_scale:g}'
  d.features_dir = ''
  res = pretrain(config, modality, pathlib.Path(out), steps=steps, batch=batch,
                 log=lambda m: print(m, file=sys.stderr, flush=True))
  res['command'] = 'python tools/pretrain_backbone.py ' + ' '.join(shlex.quote(a) for a in argv[1:])
  (pathlib.Path(out) / 'pretrain.json').write_text(json.dumps(res, indent=2) + '\n')
  shown = ', '.join(f'{k} {v:.2f}' for k, v in res['r2_held_out'].items())
  print(f'{out}: {modality} backbone, {res["steps"]} steps in {res["seconds"]:.0f} s; held-out R²: {shown}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
