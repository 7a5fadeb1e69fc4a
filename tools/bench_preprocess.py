"""Per-frame cost of the preprocessing stages at 640×480, side by side with their C++ references.

  .venv/bin/python tools/bench_preprocess.py [--repeats 5] [--height 480 --width 640]

Each stage is one `bench_<stage>(args) -> list[Row]` function; `main` runs them in turn and prints one
table of median wall times (after compilation) and reference / ours ratios, plus each stage's accuracy
figures. Add a stage by writing its function and listing it in `STAGES`.

TV-L1 runs on two inputs: a known-flow pair (a smooth random texture warped by a smooth ~3 px
field), scored by end-point error against the truth, and two consecutive frames of the simulated
sequence the other stages use (cforce.data.sim, 640×480 only), where the two implementations are
compared with each other.
"""

from __future__ import annotations

import argparse
import sys
import dataclasses
import os
import statistics
import tempfile
import time
from typing import Callable

import cv2
import jax
import numpy as np

from cforce import cli
from cforce.preprocess import color, tvl1
from cforce.preprocess.known_flow import end_point_error, known_flow_pair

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


# --------------------------------------------------------------------------------------------------
# TV-L1 optical flow vs OpenCV's DualTVL1.


def bench_tvl1(args) -> list[Row]:
  p = TVL1_PARAMS
  frame0, frame1, truth = known_flow_pair((args.height, args.width), args.flow_px)
  inputs = [('texture', frame0, frame1)]
  if (args.height, args.width) == (480, 640):
    sim0, sim1 = np.asarray(color.rgb_to_gray(simulated_sequence(args).frames[1:3]))
    inputs.append(('sim', sim0, sim1))
  # Positional: the Python binding spells the inner-iterations keyword 'innnerIterations'.
  algo = cv2.optflow.DualTVL1OpticalFlow_create(
      p['tau'], p['lambda_'], p['theta'], p['nscales'], p['warps'], p['epsilon'],
      p['innerIterations'], p['outerIterations'], p['scaleStep'], p['gamma'], p['medianFiltering'])
  margin = int(np.ceil(np.abs(truth).max())) + 2
  rows = []
  for name, f0, f1 in inputs:
    j0, j1 = jax.device_put(f0), jax.device_put(f1)
    g0, g1 = f0 / 255.0, f1 / 255.0  # OpenCV scales float input by 255.

    def ours():
      return tvl1.tvl1_flow(j0, j1, **p).block_until_ready()

    def theirs():
      return algo.calc(g0, g1, None)

    start = time.perf_counter()
    flow_ours = np.asarray(ours())
    first_s = time.perf_counter() - start
    flow_theirs = theirs()
    # Interleaved, so load from other processes hits both alike.
    t_ours, t_theirs = [], []
    for _ in range(args.repeats):
      t_ours.append(median_time(ours, 1))
      t_theirs.append(median_time(theirs, 1))
    if name == 'texture':
      notes = (f'EPE {end_point_error(flow_ours, truth, margin):.4f} px',
               f'EPE {end_point_error(flow_theirs, truth, margin):.4f} px')
    else:
      gap = end_point_error(flow_ours, flow_theirs, 0)
      notes = (f'mean |ours - OpenCV| {gap:.4f} px', f'mean |flow| {np.linalg.norm(flow_theirs, axis=-1).mean():.3f} px')
    rows.append(Row(f'tvl1/{name}', 'cforce (JAX)', statistics.median(t_ours),
                    f'{notes[0]}; first call {first_s:.1f} s'))
    rows.append(Row(f'tvl1/{name}', 'OpenCV DualTVL1', statistics.median(t_theirs),
                    f'{notes[1]}; cv2 threads {cv2.getNumThreads()}'))
  return rows


# --------------------------------------------------------------------------------------------------
# ViBe background subtraction vs pybgs (bgslibrary's C++ ViBe).


def simulated_sequence(args):
  """One simulated recording (cforce.data.sim) at the simulator's 640x480, cached across stages."""
  if getattr(args, '_sim', None) is None:
    from cforce.data import sim
    if (args.height, args.width) != (480, 640):
      raise SystemExit('the vibe and tip_angle stages use simulated 640x480 frames')
    args._sim = sim.simulate_sequence(np.random.default_rng(args.sim_seed), args.sim_frames)
  return args._sim


def _iou_after_warm_up(masks: np.ndarray, seq) -> float:
  """Mean IoU with the simulator's catheter masks once the stage has settled (see tests/test_vibe.py)."""
  t0 = seq.meta['contact_detect_time_s']
  keep = seq.frame_times >= (0.0 if t0 is None else t0 + 0.6)
  truth = seq.truth['mask'][keep]
  m = masks[keep]
  return float(((m & truth).sum((1, 2)) / np.maximum((m | truth).sum((1, 2)), 1)).mean())


def bench_vibe(args) -> list[Row]:
  from cforce.preprocess import vibe
  seq = simulated_sequence(args)
  frames = seq.frames
  step = jax.jit(vibe.step, donate_argnums=0)
  init = jax.jit(vibe.init)
  keys = jax.random.split(jax.random.key(0), len(frames))
  state = init(jax.random.key(1), seq.background)
  start = time.perf_counter()
  state, mask = step(state, frames[0], keys[0])
  mask.block_until_ready()
  compile_s = time.perf_counter() - start
  device_frames = [jax.device_put(f) for f in frames]
  rows = []
  try:
    import pybgs
  except ImportError:
    pybgs = None
  cwd = os.getcwd()
  tmp = tempfile.TemporaryDirectory(prefix='bgs_')
  if pybgs is not None:
    # bgslibrary reads and writes ./config/<Algorithm>.xml; keep it out of the checkout.
    os.makedirs(os.path.join(tmp.name, 'config'))
    os.chdir(tmp.name)
    algo = pybgs.ViBe()
  # Interleave ours and theirs frame by frame so load from other processes hits both alike.
  t_ours, t_theirs, theirs_masks = [], [], []
  try:
    for r in range(args.repeats):
      for t in range(len(frames)):
        start = time.perf_counter()
        state, mask = step(state, device_frames[t], keys[t])
        mask.block_until_ready()
        t_ours.append(time.perf_counter() - start)
        if pybgs is not None:
          start = time.perf_counter()
          out = algo.apply(frames[t])
          t_theirs.append(time.perf_counter() - start)
          if r == 0:
            theirs_masks.append(out > 0)
  finally:
    os.chdir(cwd)
    tmp.cleanup()
  iou_plate = _iou_after_warm_up(np.asarray(vibe.run(jax.random.key(0), frames, seq.background)), seq)
  iou_first = _iou_after_warm_up(np.asarray(vibe.run(jax.random.key(0), frames)), seq)
  run = jax.jit(lambda k, f, b: vibe.run(k, f, b))
  run(jax.random.key(0), frames, seq.background).block_until_ready()
  t_run = median_time(lambda: run(jax.random.key(0), frames, seq.background).block_until_ready(),
                      args.repeats) / len(frames)
  rows.append(Row('vibe', 'cforce step', statistics.median(t_ours),
                  f'IoU after warm-up: plate init {iou_plate:.3f}, first-frame init {iou_first:.3f}; '
                  f'first call incl. compile {compile_s:.1f} s'))
  rows.append(Row('vibe', 'cforce run (scan)', t_run, f'per frame, {len(frames)}-frame sequence'))
  if pybgs is not None:
    rows.append(Row('vibe', 'pybgs ViBe (C++)', statistics.median(t_theirs),
                    f'IoU after warm-up {_iou_after_warm_up(np.stack(theirs_masks), seq):.3f} (first-frame '
                    f'init, its default parameters)'))
  else:
    rows.append(Row('vibe', 'pybgs missing', float('nan'), 'pip install pybgs (needs libopencv-dev)'))
  return rows


# --------------------------------------------------------------------------------------------------
# Tip angle vs the same pipeline in OpenCV + scikit-image.


def _tip_angle_opencv(frame: np.ndarray, mm_per_px: float) -> float:
  """Reference pipeline: OpenCV threshold/morphology/moments, scikit-image border clearing; the
  moments of the binary region (cforce's `edge_ramp=None`)."""
  from skimage.segmentation import clear_border
  from cforce.preprocess import tip_angle
  closing_px, probe_px = tip_angle.sizes_px(mm_per_px)
  gray = frame.astype(np.float32) @ np.float32([0.299, 0.587, 0.114])
  binary = clear_border(gray > 0.6 * 255).astype(np.uint8)
  closed = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, np.ones((closing_px, closing_px), np.uint8))
  probed = cv2.morphologyEx(closed, cv2.MORPH_OPEN, np.ones((probe_px, probe_px), np.uint8))
  n, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
  keep = np.zeros(n, bool)
  keep[np.unique(labels[probed > 0])] = True
  keep[0] = False
  if not keep.any():
    return float('nan')
  best = np.argmax(np.where(keep, stats[:, cv2.CC_STAT_AREA], -1))
  m = cv2.moments((labels == best).astype(np.uint8), binaryImage=True)
  a = 0.5 * np.arctan2(2 * m['mu11'], m['mu20'] - m['mu02'])
  return float(np.degrees(-a))


def bench_tip_angle(args) -> list[Row]:
  from cforce.preprocess import tip_angle
  seq = simulated_sequence(args)
  frames, phi, scale = seq.frames, seq.meta['tissue_angle_deg'], seq.meta['mm_per_px']
  device_frames = [jax.device_put(f) for f in frames]
  # As the 'tip_angle' stage reads it: against the recording's background plate.
  plate = jax.device_put(seq.background)
  start = time.perf_counter()
  tip_angle.tip_angle(device_frames[0], phi, scale, plate).angle_deg.block_until_ready()
  compile_s = time.perf_counter() - start
  ours = [float(tip_angle.tip_angle(f, phi, scale, plate).angle_deg) for f in device_frames]
  theirs = [float(tip_angle.fold_deg(_tip_angle_opencv(f, scale) - phi)) for f in frames]
  t_ours, t_theirs = [], []
  for _ in range(args.repeats):
    for f, g in zip(device_frames[:10], frames[:10]):
      t_ours.append(median_time(lambda: tip_angle.tip_angle(f, phi, scale, plate).angle_deg.block_until_ready(), 1))
      t_theirs.append(median_time(lambda: _tip_angle_opencv(g, scale), 1))

  def score(angles):
    err = np.abs(np.asarray(tip_angle.fold_deg(np.asarray(angles) - seq.truth['tip_angle_deg'])))
    return f'{100 * np.mean(err <= 1):.1f} % within 1 deg, median error {np.median(err):.3f} deg'

  return [
      Row('tip_angle', 'cforce (JAX)', statistics.median(t_ours),
          f'{score(ours)} (coverage moments); first call incl. compile {compile_s:.1f} s'),
      Row('tip_angle', 'OpenCV + skimage', statistics.median(t_theirs), f'{score(theirs)} (binary moments)'),
  ]


STAGES: dict[str, Callable] = {
    'tvl1': bench_tvl1,
    'vibe': bench_vibe,
    'tip_angle': bench_tip_angle,
}


def print_table(rows: list[Row]) -> None:
  print(f"{'stage':<13} {'implementation':<18} {'median ms':>10} {'ref/ours':>9}  notes")
  by_stage: dict[str, list[Row]] = {}
  for row in rows:
    by_stage.setdefault(row.stage, []).append(row)
  for stage_rows in by_stage.values():
    ours = stage_rows[0].median_s
    for row in stage_rows:
      ratio = f'{row.median_s / ours:9.2f}'
      print(f'{row.stage:<13} {row.impl:<18} {1e3 * row.median_s:10.1f} {ratio}  {row.notes}')


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--height', type=int, default=480)
  parser.add_argument('--width', type=int, default=640)
  parser.add_argument('--repeats', type=int, default=5)
  parser.add_argument('--flow-px', type=float, default=3.0, help='scale of the known flow, px')
  parser.add_argument('--sim-frames', type=int, default=30, help='frames of the simulated sequence (vibe, tip_angle)')
  parser.add_argument('--sim-seed', type=int, default=11, help='seed of the simulated sequence')
  parser.add_argument('--stages', default=','.join(STAGES), help='comma-separated subset of ' + ','.join(STAGES))
  args = cli.parse_args(parser, sys.argv[1:] if argv is None else argv)
  print(f'{args.width}x{args.height}, {args.repeats} repeats, jax {jax.__version__} on '
        f'{jax.devices()[0].platform}, {os.cpu_count()} CPUs, cv2 {cv2.__version__}')
  rows = []
  for name in args.stages.split(','):
    rows += STAGES[name](args)
  print_table(rows)


if __name__ == '__main__':
  main()
