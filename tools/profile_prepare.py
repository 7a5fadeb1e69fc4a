"""Where each 640×480 frame's time goes in `cforce.prepare`, stage by stage, after compilation.

  .venv/bin/python tools/profile_prepare.py [--flow_scale 0.5] [--frames 20] [--repeats 3]
      [--image_size 224] [--sim_seed 11] [--workdir DIR]

Simulates one recording with the project's simulator (cforce.data.sim, 640×480), writes it in the
recording format (PNG frames) to a temp folder (or --workdir), and times, per frame:

  load        cforce.data.recording.load_recording (PNG decode, CSVs, meta), divided by T
  vibe        frames.vibe_step, the mask copied to the host (as the frame pipeline's vibe stage does)
  shape       shape.masked_frame (mask x frame, crop, resize to S x S), copied to the host
  tip_angle   tip_angle.tip_angle at full resolution, angle and validity read on the host
  gray        frames.flow_gray (RGB -> gray, antialiased resize to the flow grid)
  tvl1        tvl1.tvl1_flow on the flow grid, the paper's parameters
  encode      frames.crop_encode (crop, resize to S x S, uint8 codes), copied to the host

Each stage is blocked until its result is ready (`jax.block_until_ready`), so JAX's asynchronous
dispatch cannot move one stage's time into the next. The stages are called as
`prepare.compute_example` calls them, with the parameters of `prepare.make_params` (the paper's by
default). Separately, the whole `prepare.compute_example` is timed end to end, where dispatch is
asynchronous again, so it may come out below the sum of the stages. A first pass over the recording
compiles everything and is reported on its own; only later passes count.

Prints a table: stage, median ms/frame over frames x repeats, share of the stages' sum; then the
end-to-end s/frame (wall, and the process's CPU seconds: XLA runs large loops on every core, so CPU
exceeds wall on an idle machine and tracks it on a busy one). The machine may be shared: compare
medians over repeats, and old against new in the same session.
"""

from __future__ import annotations

import argparse
import sys
import os
import pathlib
import resource
import statistics
import tempfile
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from cforce import cli
from cforce import preparation as prepare
from cforce.data import recording as recording_lib
from cforce.data import sim
from cforce.preprocess import shape, tip_angle, tvl1
from cforce.preprocess import frames as frames_lib

STAGES = ('load', 'vibe', 'shape', 'tip_angle', 'gray', 'tvl1', 'encode')


def write_simulated(folder: pathlib.Path, num_frames: int, seed: int) -> pathlib.Path:
  """One simulated 640×480 recording of `num_frames` frames written to folder/seq (PNG frames)."""
  seq = sim.simulate_sequence(np.random.default_rng(seed), num_frames)
  return recording_lib.write_recording(folder / 'seq', **seq.as_kwargs())


def _cpu_s() -> float:
  """CPU seconds of this process so far, all threads."""
  r = resource.getrusage(resource.RUSAGE_SELF)
  return r.ru_utime + r.ru_stime


def _timed(fn, *args, **kwargs):
  """(fn's result with every array ready, wall seconds)."""
  start = time.perf_counter()
  out = jax.block_until_ready(fn(*args, **kwargs))
  return out, time.perf_counter() - start


def stage_times(rec: recording_lib.Recording, params) -> dict[str, list[float]]:
  """Seconds of each stage but `load` per frame (T entries; gray, tvl1, encode T - 1), called as
  compute_example calls them, each blocked until ready."""
  s = params['image_size']
  frames = rec.frames
  num_t, height, width = frames.shape[:3]
  times: dict[str, list[float]] = {k: [] for k in STAGES if k != 'load'}
  key = jax.random.fold_in(jax.random.key(params['seed']), zlib.crc32(rec.name.encode()))

  # ViBe (the vibe stage): the masks come back to the host as numpy.
  init_key, step_key = jax.random.split(key)
  state = frames_lib.vibe_init(init_key, frames[0] if rec.background is None else rec.background,
                               **params['vibe'])
  masks = []
  for frame, k in zip(frames, jax.random.split(step_key, num_t)):
    start = time.perf_counter()
    state, mask = frames_lib.vibe_step(state, frame, k)
    masks.append(np.asarray(mask))
    times['vibe'].append(time.perf_counter() - start)

  # Shape images (the shape stage).
  sp = params['shape']
  box = shape.crop_box(frames.shape[1:3], sp.get('crop', 'full'), sp.get('roi'))
  opts = {k: sp[k] for k in ('method', 'antialias') if k in sp}
  box_arr = jnp.asarray(box, jnp.float32)
  for f, m in zip(frames, masks):
    start = time.perf_counter()
    np.asarray(shape.masked_frame(f, m, box_arr, s, **opts))
    times['shape'].append(time.perf_counter() - start)

  # Tip angle (the tip_angle stage): the angle and validity are read per frame on the host.
  meta = rec.meta
  for f in frames:
    start = time.perf_counter()
    r = tip_angle.tip_angle(f, meta['tissue_angle_deg'], meta['mm_per_px'], **params['tip_angle'])
    float(r.angle_deg), bool(r.valid)
    times['tip_angle'].append(time.perf_counter() - start)

  # Flow (compute_example's loop).
  fh, fw = frames_lib.flow_grid(height, width, params['flow_scale'])
  flow_box = frames_lib.flow_window(box, height, width, (fh, fw))
  method, antialias = sp.get('method', 'linear'), bool(sp.get('antialias', True))
  prev = jax.block_until_ready(frames_lib.flow_gray(frames[0], (fh, fw)))
  for t in range(1, num_t):
    cur, dt = _timed(frames_lib.flow_gray, frames[t], (fh, fw))
    times['gray'].append(dt)
    flow, dt = _timed(tvl1.tvl1_flow, prev, cur, **params['tvl1'])
    times['tvl1'].append(dt)
    start = time.perf_counter()
    np.asarray(frames_lib.crop_encode(flow, flow_box, s, params['flow_bound'], method, antialias))
    times['encode'].append(time.perf_counter() - start)
    prev = cur
  return times


def profile(rec_dir: pathlib.Path, params, repeats: int) -> dict:
  """Runs the passes; returns {'stages': {stage: median s/frame}, 'end_to_end': [(wall, cpu) s/frame
  per repeat], 'compile_s': the first (compiling) pass's seconds, 'frames': T}."""
  start = time.perf_counter()
  rec = recording_lib.load_recording(rec_dir)
  num_t = rec.num_frames
  stage_times(rec, params)  # compiles every stage
  prepare.compute_example(rec, params)  # and anything compute_example adds
  compile_s = time.perf_counter() - start
  per_stage: dict[str, list[float]] = {k: [] for k in STAGES}
  end_to_end = []
  for _ in range(repeats):
    start = time.perf_counter()
    rec = recording_lib.load_recording(rec_dir)
    per_stage['load'].append((time.perf_counter() - start) / num_t)
    for k, v in stage_times(rec, params).items():
      per_stage[k] += v
    start, cpu = time.perf_counter(), _cpu_s()
    example, _ = prepare.compute_example(rec, params)
    jax.block_until_ready(example)
    end_to_end.append(((time.perf_counter() - start) / num_t, (_cpu_s() - cpu) / num_t))
  return {'stages': {k: statistics.median(v) for k, v in per_stage.items()},
          'end_to_end': end_to_end, 'compile_s': compile_s, 'frames': num_t}


def print_table(result: dict, header: str) -> None:
  medians = result['stages']
  total = sum(medians.values())
  print(header)
  print(f"| {'stage':<10} | {'median ms/frame':>15} | {'share':>6} |")
  print(f"|{'-' * 12}|{'-' * 17}|{'-' * 8}|")
  for k in STAGES:
    print(f'| {k:<10} | {1e3 * medians[k]:15.1f} | {100 * medians[k] / total:5.1f}% |')
  print(f"| {'sum':<10} | {1e3 * total:15.1f} | {100.0:5.1f}% |")
  walls = [w for w, _ in result['end_to_end']]
  wall = statistics.median(walls)
  cpu = statistics.median(c for _, c in result['end_to_end'])
  print(f'compute_example end to end (warm, load excluded): {wall:.3f} s/frame wall, median of '
        f'{len(walls)} repeats ({", ".join(f"{v:.3f}" for v in walls)}); {cpu:.3f} CPU s/frame; '
        f'with load {wall + medians["load"]:.3f} s/frame')
  print(f'first pass (compiles every stage, then compute_example once): {result["compile_s"]:.1f} s')


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--flow-scale', type=float, default=0.5,
                      help='TV-L1 resolution factor (%(default)s; 1.0 = full resolution)')
  parser.add_argument('--image-size', type=int, default=224, help='S of the S x S images (224)')
  parser.add_argument('--frames', type=int, default=20, help='frames of the recording (20)')
  parser.add_argument('--repeats', type=int, default=3, help='timed passes over the recording (3)')
  parser.add_argument('--sim-seed', type=int, default=11, help='seed of the simulated recording')
  parser.add_argument('--workdir', help='folder for the recording (default: a temp folder, removed)')
  args = cli.parse_args(parser, sys.argv[1:] if argv is None else argv)
  params = prepare.make_params(image_size=args.image_size, flow_scale=args.flow_scale)
  with tempfile.TemporaryDirectory(prefix='profile_prepare_') as tmp:
    rec_dir = write_simulated(pathlib.Path(args.workdir or tmp), args.frames, args.sim_seed)
    result = profile(rec_dir, params, args.repeats)
  fh, fw = frames_lib.flow_grid(480, 640, args.flow_scale)
  print_table(result, f'640x480, T={result["frames"]} frames x {args.repeats} repeats, '
                      f'S={args.image_size}, flow_scale {args.flow_scale} (TV-L1 on {fw}x{fh}), '
                      f'jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs')


if __name__ == '__main__':
  main()
