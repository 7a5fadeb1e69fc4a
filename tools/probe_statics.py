"""Is the linear true-configuration oracle the limit? The catheter's statics, inverted, on a simulated seed.

  python tools/probe_statics.py --raw data/raw/S --prepared data/prepared/S [--folds 4] [--out statics.json]

RAW: simulated recordings (with truth.npz); PREPARED: their prepared dataset with the links stage
(`cforce.prepare`). The oracle of every evaluation is a *linear* model of the true configuration. The
simulator's catheter is a pseudo-rigid-body chain in quasi-static balance (cforce.data.sim.mechanics):
each joint i holds k_i θ_i + c θ̇_i = T r + τ_i(F), the same tendon moment T r on every joint and τ_i
the moment of the tip force F about joint i. Subtracting the distal joint's balance from the other two
removes the unknown tension and leaves two linear equations for F's two components, whose
coefficients are the lever arms from the joints to the distal joint:

  k1 θ1 − k3 θ3 + c (θ̇1 − θ̇3) = (J3 − J1) × F,     k2 θ2 − k3 θ3 + c (θ̇2 − θ̇3) = (J3 − J2) × F.

Solving them per frame is the force a perfect reading of the shape gives when the catheter's
stiffness is known; it is nonlinear in the configuration, so it can go below the linear oracle. This
tool prints, against the logged labels (test MAE, N, sequence-grouped CV where a model is fitted):

  statics from the truth           the inversion on the true joint angles (no fit)
  statics from the links reading   the same on `cforce.preprocess.links`' reading: θ3 = bend_0,
                                   θ2 = bend_1, θ1 from the last link's attitude and the frame-0
                                   balance of the unloaded catheter (k1 θ1 = k3 θ3 there)
  oracle / oracle + statics(truth) the linear oracle, alone and with the inversion as an input
  ridge_links / + statics(reading) the evaluations' ridge on image geometry + links, alone and with
                                   the reading's inversion as an input
  the noise floor;
and the inversion's sensitivity: the median |change| of its force (N) over frames when one true joint
angle is off by 0.05°, about the links reading's median error (where the two long links are nearly
parallel the inversion is singular, and the reading's errors there are what ruins it).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cforce import baselines  # pylint: disable=wrong-import-position
from cforce.data import dataset  # pylint: disable=wrong-import-position
from cforce.data import recording  # pylint: disable=wrong-import-position
from cforce.data.sim import mechanics  # pylint: disable=wrong-import-position
from cforce.errors import ConfigError, cli_main  # pylint: disable=wrong-import-position
from cforce.io import atomic_write_text, to_json  # pylint: disable=wrong-import-position

PERTURB_DEG = 0.05


def invert(psi1: np.ndarray, theta: np.ndarray, t: np.ndarray, cath: mechanics.Catheter) -> np.ndarray:
  """The tip force on the phantom in the phantom frame, (T, 2) N, of a quasi-static 3R chain.

  psi1: (T,) rad, link 1's direction (proximal to distal) against the tissue line; theta: (T, 3) rad,
  the joint angles; t: (T,) s, the frame times (the damping term's backward difference)."""
  _, l1, l2, _ = cath.links
  k, c = np.asarray(cath.joint_stiffness), cath.joint_damping
  psi2 = psi1 + theta[:, 1]
  u1 = np.stack([np.cos(psi1), np.sin(psi1)], -1)
  u2 = np.stack([np.cos(psi2), np.sin(psi2)], -1)
  d1, d2 = l1 * u1 + l2 * u2, l2 * u2           # J3 − J1 and J3 − J2 in the tissue frame
  cross = lambda d: np.stack([-d[:, 1], d[:, 0]], -1)   # d × F = cross(d) · F
  a = np.stack([cross(d1), cross(d2)], 1)
  rate = np.zeros_like(theta)
  rate[1:] = np.diff(theta, axis=0) / np.maximum(np.diff(t), 1e-6)[:, None]
  m = k * theta + c * rate
  b = np.stack([m[:, 0] - m[:, 2], m[:, 1] - m[:, 2]], 1)
  # The force on the catheter solves a F = b; the sensor reports the force on the phantom.
  return -np.linalg.solve(a, b[..., None])[..., 0]


def truth_inputs(truth, meta) -> tuple[np.ndarray, np.ndarray]:
  """(psi1, theta) from the simulator's joint chain: the sheath's direction from its first two points."""
  q = np.asarray(truth['q'], np.float64)
  j = np.asarray(truth['joints_px'], np.float64)
  v = j[0, 1] - j[0, 0]
  shaft = np.arctan2(-v[1], v[0])                       # image y points down
  return shaft + q[:, 0] - np.deg2rad(float(meta['tissue_angle_deg'])), q[:, :3]


def reading_inputs(links: np.ndarray, cath: mechanics.Catheter) -> tuple[np.ndarray, np.ndarray]:
  """(psi1, theta) from the links reading (bend_0, bend_1, link_1 attitude folded into (−π/2, π/2],
  tissue); the section points away from the sheath, so the attitude unfolds by π."""
  k = np.asarray(cath.joint_stiffness)
  links = np.asarray(links, np.float64)
  theta3, theta2 = links[:, 0], links[:, 1]
  psi1 = links[:, 2] + np.pi
  theta1 = psi1 - psi1[0] + k[2] * theta3[0] / k[0]     # unloaded at frame 0: k1 θ1 = k3 θ3
  return psi1, np.stack([theta1, theta2, theta3], 1)


@cli_main
def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog='probe_statics', description=__doc__.split('\n\n')[0])
  p.add_argument('--raw', required=True)
  p.add_argument('--prepared', required=True)
  p.add_argument('--folds', type=int, default=4)
  p.add_argument('--out', default='')
  args = p.parse_args(argv)
  cath = mechanics.Catheter()
  examples = dataset.read_all(args.prepared)
  if not examples or 'links' not in examples[0]:
    raise ConfigError(f'{args.prepared}: a prepared dataset with the links stage is needed')
  rows = {k: [] for k in ('force', 'true', 'statics_truth', 'statics_reading', 'oracle', 'links')}
  sens = []
  for e in examples:
    folder = pathlib.Path(args.raw) / str(e['name'])
    truth = recording.read_truth(folder, ('q', 'joints_px', 'force_true'))
    if truth is None:
      raise ConfigError(f'{folder}: no truth.npz (a simulated recording is needed)')
    meta = json.loads((folder / recording.META).read_text())
    t = np.asarray(e['frame_times'], np.float64)
    psi1, theta = truth_inputs(truth, meta)
    exact = invert(psi1, theta, t, cath)
    rows['force'].append(np.asarray(e['force'], np.float64))
    rows['true'].append(np.asarray(truth['force_true'], np.float64))
    rows['statics_truth'].append(exact)
    rows['statics_reading'].append(np.clip(invert(*reading_inputs(e['links'], cath), t, cath), -1.0, 1.0))
    rows['oracle'].append(baselines.configuration_design(truth, e['tissue_angle_deg']))
    rows['links'].append(baselines.sequence_design(e, links=True))
    per_joint = []
    for j in range(3):
      off = theta.copy()
      off[:, j] += np.deg2rad(PERTURB_DEG)
      moved_psi1 = psi1 + (np.deg2rad(PERTURB_DEG) if j == 0 else 0.0)
      per_joint.append(np.abs(invert(moved_psi1, off, t, cath) - exact))
    sens.append(per_joint)
  y = rows['force']
  mae = lambda preds: float(np.abs(np.concatenate(preds) - np.concatenate(y)).mean())
  with_input = lambda a, b: [np.concatenate([u, v], 1) for u, v in zip(rows[a], rows[b])]
  result = {
      'statics from the truth': mae(rows['statics_truth']),
      'statics from the links reading': mae(rows['statics_reading']),
      'oracle': baselines.cross_validated_mae(rows['oracle'], y, args.folds),
      'oracle + statics(truth)': baselines.cross_validated_mae(with_input('oracle', 'statics_truth'), y, args.folds),
      'ridge_links': baselines.cross_validated_mae(rows['links'], y, args.folds),
      'ridge_links + statics(reading)': baselines.cross_validated_mae(with_input('links', 'statics_reading'), y, args.folds),
      'noise floor': mae(rows['true']),
  }
  # The median over frames: where the two long links are nearly parallel the inversion is singular.
  s = np.stack([np.median(np.concatenate([per[j] for per in sens]), axis=0) for j in range(3)])  # (3, 2)
  result['sensitivity_n_per_0.05deg'] = {f'theta{j + 1}': {'x': float(s[j, 0]), 'z': float(s[j, 1])} for j in range(3)}
  print(f'{len(examples)} sequences, {sum(len(f) for f in y)} frames; test MAE (N) against the labels:')
  for name, v in result.items():
    if isinstance(v, float):
      print(f'  {name:32s} {v:.4f}')
  print(f'force change when one true joint angle is off by {PERTURB_DEG}° (median |dF| over frames, N):')
  for j in range(3):
    print(f'  theta{j + 1}: X {s[j, 0]:.4f}  Z {s[j, 1]:.4f}')
  if args.out:
    atomic_write_text(pathlib.Path(args.out), to_json(result) + '\n')
  return 0


if __name__ == '__main__':
  sys.exit(main())
