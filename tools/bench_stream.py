"""Does a live estimate keep up with the camera? Per-frame latency of `cforce.stream`, stage by stage.

  .venv/bin/python tools/bench_stream.py --workdir runs/demo --recording data/raw/demo/seq_0000
      [--repeat 3] [--checkpoint best]

Streams the recording `--repeat` times through the run (the first pass compiles; only later passes
count) and prints, for each stage (ViBe, shape image, tip angle, TV-L1 flow, backbones, network step)
and end to end, the median and 95th percentile per frame, the frames per second that makes, and the
rig's camera rate (10 Hz) and the paper's reported per-frame cost (0.147 s preprocessing + 0.013 s
network, on its GPU workstation) beside them.

What computing the flow at the network's resolution costs in accuracy: on a known-flow pair at the
recording's frame size (a smooth texture warped by a ~3 px field, cforce.preprocess.known_flow), the
end-point error of the flow the network reads (cropped and resized to the run's S x S, in px of that
image) with TV-L1 at the run's `flow_scale` and at full resolution, against the true field resized the
same way.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

from cforce import cli
from cforce import experiment
from cforce import streaming
from cforce.data import recording
from cforce.errors import cli_main
from cforce.preprocess import flow_encoding, known_flow, tvl1
from cforce.preprocess import frames as frames_lib

CAMERA_HZ = 10.0
PAPER_S = {'preprocessing': 0.147, 'network': 0.013}


def network_resolution_epe(params, height: int, width: int) -> dict[float, float]:
  """{flow_scale: EPE (px of the S x S image)} at the run's flow_scale and at 1.0, and 'magnitude': the
  true field's mean length in those px (see module doc)."""
  s = int(params['image_size'])
  frame0, frame1, truth = known_flow.known_flow_pair((height, width), 3.0, seed=0)
  box = (0.0, 0.0, float(height), float(width))
  want = np.asarray(flow_encoding.crop_resize(truth, box, (s, s)))
  out = {}
  for scale in sorted({float(params['flow_scale']), 1.0}):
    grid = frames_lib.flow_grid(height, width, scale)
    rgb = [np.repeat(np.clip(f, 0, 255).astype(np.uint8)[..., None], 3, -1) for f in (frame0, frame1)]
    g0, g1 = (frames_lib.flow_gray(f, grid) for f in rgb)
    field = tvl1.tvl1_flow(g0, g1, **params['tvl1'])
    got = np.asarray(flow_encoding.crop_resize(field, frames_lib.flow_window(box, height, width, grid), (s, s)))
    out[scale] = known_flow.end_point_error(got, want, margin=1)
  out['magnitude'] = float(np.linalg.norm(want, axis=-1)[1:-1, 1:-1].mean())
  return out


@cli_main
def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog='tools/bench_stream.py')
  parser.add_argument('--workdir', required=True)
  parser.add_argument('--recording', required=True)
  parser.add_argument('--checkpoint', default='best')
  parser.add_argument('--repeat', type=int, default=3)
  args = cli.parse_args(parser, sys.argv[1:] if argv is None else argv[1:])
  experiment.enable_compilation_cache()
  run = streaming.load_run(args.workdir, args.checkpoint)
  rec = recording.load_recording(pathlib.Path(args.recording))
  per_frame: dict[str, list[float]] = {k: [] for k in streaming.STAGES + ('total',)}
  for rep in range(max(2, args.repeat)):
    state = streaming.init(run, rec.frames[0], rec.meta, background=rec.background, name=rec.name)
    for frame in rec.frames:
      timings: dict[str, float] = {}
      t0 = time.perf_counter()
      state, _ = streaming.step(run, state, frame, timings)
      total = time.perf_counter() - t0
      if rep == 0:
        continue  # compilation
      for k in streaming.STAGES:
        per_frame[k].append(timings.get(k, 0.0))
      per_frame['total'].append(total)
  cfg, p = run.config, run.params
  h, w = rec.frames.shape[1:3]
  print(f'{cfg.model.name}, ResNet{cfg.model.backbone.depth}-w{cfg.model.backbone.width} '
        f'({"frozen" if cfg.model.backbone.frozen else "end to end"}), {p["image_size"]} px, flow stack '
        f'{p["flow_stack"]}, TV-L1 at flow_scale {p["flow_scale"]} of {w}×{h}; {jax.devices()[0].device_kind}, '
        f'{len(per_frame["total"])} frames after compilation')
  print('| stage | median (ms) | p95 (ms) |\n|---|---|---|')
  for k in streaming.STAGES + ('total',):
    v = np.asarray(per_frame[k]) * 1e3
    print(f'| {k} | {np.median(v):.1f} | {np.percentile(v, 95):.1f} |')
  med = float(np.median(per_frame['total']))
  pre = float(np.median(np.sum([per_frame[k] for k in ('vibe', 'shape', 'tip_angle', 'flow')], axis=0)))
  net = float(np.median(np.sum([per_frame[k] for k in ('backbone', 'network')], axis=0)))
  print(f'end to end {1 / med:.1f} frames/s against the camera\'s {CAMERA_HZ:.0f} Hz '
        f'({"keeps up" if 1 / med >= CAMERA_HZ else "does NOT keep up"}); preprocessing {pre * 1e3:.0f} ms + '
        f'network {net * 1e3:.0f} ms per frame, the paper {PAPER_S["preprocessing"] * 1e3:.0f} + '
        f'{PAPER_S["network"] * 1e3:.0f} ms')
  epe = network_resolution_epe(p, h, w)
  mag = epe.pop('magnitude')
  print(f'flow the network reads ({p["image_size"]} px), EPE on a known-flow pair (mean |flow| {mag:.3f} px): ' +
        ', '.join(f'TV-L1 at flow_scale {k}: {v:.4f} px ({100 * v / mag:.1f} %)' for k, v in sorted(epe.items())))
  return 0


if __name__ == '__main__':
  sys.exit(main())
