"""Per-frame cost of the preprocessing stages at 640×480, side by side with their C++ references.

  .venv/bin/python tools/bench_preprocess.py [--repeats 5] [--height 480 --width 640]

Each stage is one `bench_<stage>(args) -> list[Row]` function; `main` runs them in turn and prints one
table of median wall times (after compilation) and reference / ours ratios, plus each stage's accuracy
figures. Add a stage by writing its function and listing it in `STAGES`.

Frames: a known-flow pair (a smooth random texture warped by a smooth ~3 px field), so both TV-L1
implementations can be scored by end-point error against the truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from typing import Callable

import cv2
import jax
import numpy as np
from scipy import ndimage

from cforce.preprocess import tvl1

# Paper Table II (τ, nscales, warps, ε); OpenCV's defaults otherwise, scale step 0.5.
TVL1_PARAMS = dict(tau=0.125, lambda_=0.15, theta=0.3, nscales=15, warps=9, epsilon=0.04,
                   innerIterations=30, outerIterations=10, scaleStep=0.5, gamma=0.0, medianFiltering=5)


@dataclasses.dataclass
class Row:
  stage: str
  impl: str
  median_s: float
  notes: str = ''


def median_time(fn: Callable[[], object], repeats: int) -> float:
  """Median wall time of `fn()` in seconds; `fn` must block until its result is ready."""
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return statistics.median(times)


def known_flow_pair(shape: tuple[int, int], magnitude: float, seed: int = 0):
  """(frame0, frame1, flow): frame1 a smooth random texture in [20, 235], frame0(p) = frame1(p + flow(p))."""
  h, w = shape
  rng = np.random.default_rng(seed)
  img = np.zeros(shape)
  for sigma, amp in [(1.0, 0.4), (2.5, 1.0), (6.0, 1.0)]:
    n = ndimage.gaussian_filter(rng.standard_normal(shape), sigma)
    img += amp * n / n.std()
  frame1 = (20 + 215 * (img - img.min()) / (img.max() - img.min())).astype(np.float32)
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
  flow = np.zeros((h, w, 2))
  for c in range(2):
    a = rng.uniform(-1, 1, 4)
    flow[..., c] = 0.6 + 0.2 * a[0] + 0.3 * np.sin(2 * np.pi * (xx / w * a[1] + yy / h * a[2]) + 3 * a[3])
  flow = (magnitude * flow).astype(np.float32)
  frame0 = ndimage.map_coordinates(frame1.astype(np.float64), [yy + flow[..., 1], xx + flow[..., 0]],
                                   order=3, mode='reflect').astype(np.float32)
  return frame0, frame1, flow


def end_point_error(flow: np.ndarray, truth: np.ndarray, margin: int) -> float:
  err = np.linalg.norm(flow - truth, axis=-1)
  h, w = err.shape
  return float(err[margin:h - margin, margin:w - margin].mean())


# --------------------------------------------------------------------------------------------------
# TV-L1 optical flow vs OpenCV's DualTVL1.


def bench_tvl1(args) -> list[Row]:
  frame0, frame1, truth = known_flow_pair((args.height, args.width), args.flow_px)
  p = TVL1_PARAMS
  f0, f1 = jax.device_put(frame0), jax.device_put(frame1)

  def ours():
    return tvl1.tvl1_flow(f0, f1, **p).block_until_ready()

  # Positional: the Python binding spells the inner-iterations keyword 'innnerIterations'.
  algo = cv2.optflow.DualTVL1OpticalFlow_create(
      p['tau'], p['lambda_'], p['theta'], p['nscales'], p['warps'], p['epsilon'],
      p['innerIterations'], p['outerIterations'], p['scaleStep'], p['gamma'], p['medianFiltering'])
  g0, g1 = frame0 / 255.0, frame1 / 255.0  # OpenCV scales float input by 255.

  def theirs():
    return algo.calc(g0, g1, None)

  start = time.perf_counter()
  flow_ours = np.asarray(ours())
  compile_s = time.perf_counter() - start
  flow_theirs = theirs()
  # Interleave the two so load from other processes hits both alike.
  t_ours, t_theirs = [], []
  for _ in range(args.repeats):
    t_ours.append(median_time(ours, 1))
    t_theirs.append(median_time(theirs, 1))
  margin = int(np.ceil(np.abs(truth).max())) + 2
  e_ours = end_point_error(flow_ours, truth, margin)
  e_theirs = end_point_error(flow_theirs, truth, margin)
  return [
      Row('tvl1', 'cforce (JAX)', statistics.median(t_ours),
          f'EPE {e_ours:.4f} px; first call incl. compile {compile_s:.1f} s'),
      Row('tvl1', 'OpenCV DualTVL1', statistics.median(t_theirs),
          f'EPE {e_theirs:.4f} px; cv2 threads {cv2.getNumThreads()}'),
  ]


# --------------------------------------------------------------------------------------------------
# ViBe background subtraction vs pybgs (bgslibrary) — section to be added with cforce.preprocess.vibe.

# --------------------------------------------------------------------------------------------------
# Tip angle — section to be added with cforce.preprocess.tip_angle.

STAGES: dict[str, Callable] = {
    'tvl1': bench_tvl1,
}


def print_table(rows: list[Row]) -> None:
  print(f"{'stage':<10} {'implementation':<18} {'median ms':>10} {'ref/ours':>9}  notes")
  by_stage: dict[str, list[Row]] = {}
  for row in rows:
    by_stage.setdefault(row.stage, []).append(row)
  for stage_rows in by_stage.values():
    ours = stage_rows[0].median_s
    for row in stage_rows:
      ratio = f'{row.median_s / ours:9.2f}'
      print(f'{row.stage:<10} {row.impl:<18} {1e3 * row.median_s:10.1f} {ratio}  {row.notes}')


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--height', type=int, default=480)
  parser.add_argument('--width', type=int, default=640)
  parser.add_argument('--repeats', type=int, default=5)
  parser.add_argument('--flow-px', type=float, default=3.0, help='scale of the known flow, px')
  parser.add_argument('--stages', default=','.join(STAGES), help='comma-separated subset of ' + ','.join(STAGES))
  args = parser.parse_args(argv)
  print(f'{args.width}x{args.height}, {args.repeats} repeats, jax {jax.__version__} on '
        f'{jax.devices()[0].platform}, {os.cpu_count()} CPUs, cv2 {cv2.__version__}')
  rows = []
  for name in args.stages.split(','):
    rows += STAGES[name](args)
  print_table(rows)


if __name__ == '__main__':
  main()
