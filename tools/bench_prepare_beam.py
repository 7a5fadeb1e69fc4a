"""Frames per second of `cforce.prepare`: in one process, and as a Beam pipeline with 1 and 2 workers.

  .venv/bin/python tools/bench_prepare_beam.py [--sequences 6] [--flow_scale 0.5] [--workers 1,2]

Simulates 640×480 recordings (the `small` preset, --seed), then builds the same dataset three ways,
each into a fresh folder with no cache: `prepare(...)` in this process (the peer), and
`prepare(..., beam="direct_num_workers=N")` on Beam's DirectRunner in multi-process mode for each N.
Every Beam dataset is checked to hold the same examples and metadata as the local one. Each figure is
wall time from the call to a finished dataset, so it includes starting the workers and compiling
the preprocessing once in each of them; the ratio column is local time / that run's time.
"""

from __future__ import annotations

import argparse
import sys
import pathlib
import shutil
import tempfile
import time

import numpy as np

from cforce import cli
from cforce import preparation as prep
from cforce.data import dataset, sim


def _same(a: pathlib.Path, b: pathlib.Path) -> bool:
  """Same examples (decoded) and the same metadata."""
  if dataset.dataset_info(a) != dataset.dataset_info(b):
    return False
  xs, ys = dataset.read_all(a), dataset.read_all(b)
  return len(xs) == len(ys) and all(
      x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(xs, ys))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--sequences", type=int, default=6, help="simulated recordings (6)")
  parser.add_argument("--seed", type=int, default=5, help="simulator seed (5)")
  parser.add_argument("--flow-scale", type=float, default=0.5, help="TV-L1 resolution factor (0.5)")
  parser.add_argument("--image-size", type=int, default=224, help="S (224)")
  parser.add_argument("--workers", default="1,2", help="Beam worker counts, comma-separated (1,2)")
  parser.add_argument("--workdir", help="keep the data here (default: a temp folder, removed)")
  args = cli.parse_args(parser, sys.argv[1:])

  root = pathlib.Path(args.workdir or tempfile.mkdtemp(prefix="cforce-bench-beam-"))
  try:
    raw = root / "raw"
    sim.simulate_dataset(raw, args.sequences, args.seed, progress=False)
    opts = dict(image_size=args.image_size, flow_scale=args.flow_scale, progress=False)

    runs = [("local (one process)", None)] + [
        (f"beam, {n} worker{'s' * (n > 1)}", f"direct_num_workers={n}")
        for n in map(int, args.workers.split(","))]
    rows, frames = [], None
    for label, beam in runs:
      out = root / f"ds-{len(rows)}"
      shutil.rmtree(out, ignore_errors=True)
      start = time.perf_counter()
      prep.prepare(raw, out, beam=beam, **opts)
      seconds = time.perf_counter() - start
      frames = dataset.dataset_info(out)["num_frames"]
      same = "peer" if beam is None else ("yes" if _same(root / "ds-0", out) else "NO")
      rows.append((label, seconds, same))

    print(f"{args.sequences} recordings, {frames} frames at 640x480, flow_scale {args.flow_scale}, "
          f"S={args.image_size}")
    print(f"{'run':<22} {'wall s':>8} {'frames/s':>9} {'vs local':>9}  same dataset")
    for label, seconds, same in rows:
      print(f"{label:<22} {seconds:8.1f} {frames / seconds:9.2f} {rows[0][1] / seconds:8.2f}x  {same}")
  finally:
    if not args.workdir:
      shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
  main()
