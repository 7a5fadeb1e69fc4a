"""Does a live estimate keep up with the camera? Per-frame latency of `cforce.stream`, stage by stage.

  .venv/bin/python tools/bench_stream.py --workdir runs/demo --recording data/raw/demo/seq_0000
      [--repeat 3] [--checkpoint best]

Streams the recording `--repeat` times through the run (the first pass compiles; only later passes
count) and prints, for each stage (ViBe, shape image, tip angle, TV-L1 flow, backbones, network step)
and end to end, the median and 95th percentile per frame, the frames per second that makes, and the
rig's camera rate (10 Hz) and the paper's reported per-frame cost (0.147 s preprocessing + 0.013 s
network, on its GPU workstation) beside them.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

from cforce import experiment
from cforce import stream
from cforce.data import recording
from cforce.errors import cli_main

CAMERA_HZ = 10.0
PAPER_S = {'preprocessing': 0.147, 'network': 0.013}


@cli_main
def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='tools/bench_stream.py')
  parser.add_argument('--workdir', required=True)
  parser.add_argument('--recording', required=True)
  parser.add_argument('--checkpoint', default='best')
  parser.add_argument('--repeat', type=int, default=3)
  args = parser.parse_args(sys.argv[1:] if argv is None else argv[1:])
  experiment.enable_compilation_cache()
  run = stream.load_run(args.workdir, args.checkpoint)
  rec = recording.load_recording(pathlib.Path(args.recording))
  per_frame: dict[str, list[float]] = {k: [] for k in stream.STAGES + ('total',)}
  for rep in range(max(2, args.repeat)):
    state = stream.init(run, rec.frames[0], rec.meta, background=rec.background, name=rec.name)
    for frame in rec.frames:
      timings: dict[str, float] = {}
      t0 = time.perf_counter()
      state, _ = stream.step(run, state, frame, timings)
      total = time.perf_counter() - t0
      if rep == 0:
        continue  # compilation
      for k in stream.STAGES:
        per_frame[k].append(timings.get(k, 0.0))
      per_frame['total'].append(total)
  cfg, p = run.config, run.params
  h, w = rec.frames.shape[1:3]
  print(f'{cfg.model.name}, ResNet{cfg.model.backbone.depth}-w{cfg.model.backbone.width} '
        f'({"frozen" if cfg.model.backbone.frozen else "end to end"}), {p["image_size"]} px, flow stack '
        f'{p["flow_stack"]}, TV-L1 at flow_scale {p["flow_scale"]} of {w}×{h}; {jax.devices()[0].device_kind}, '
        f'{len(per_frame["total"])} frames after compilation')
  print('| stage | median (ms) | p95 (ms) |\n|---|---|---|')
  for k in stream.STAGES + ('total',):
    v = np.asarray(per_frame[k]) * 1e3
    print(f'| {k} | {np.median(v):.1f} | {np.percentile(v, 95):.1f} |')
  med = float(np.median(per_frame['total']))
  pre = float(np.median(np.sum([per_frame[k] for k in ('vibe', 'shape', 'tip_angle', 'flow')], axis=0)))
  net = float(np.median(np.sum([per_frame[k] for k in ('backbone', 'network')], axis=0)))
  print(f'end to end {1 / med:.1f} frames/s against the camera\'s {CAMERA_HZ:.0f} Hz '
        f'({"keeps up" if 1 / med >= CAMERA_HZ else "does NOT keep up"}); preprocessing {pre * 1e3:.0f} ms + '
        f'network {net * 1e3:.0f} ms per frame, the paper {PAPER_S["preprocessing"] * 1e3:.0f} + '
        f'{PAPER_S["network"] * 1e3:.0f} ms')
  return 0


if __name__ == '__main__':
  sys.exit(main())
