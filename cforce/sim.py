"""`python -m cforce.sim --out DIR --num-sequences N --seed S [--preset paper|small]`.

Simulates a folder of recordings of the catheter rig (cforce.data.sim), prints the force
statistics beside the paper's Table I and writes them to DIR/stats.json.
"""

from __future__ import annotations

import argparse
import sys

from cforce.errors import cli_main


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m cforce.sim", description=__doc__.splitlines()[2])
  parser.add_argument("--out", required=True, help="destination folder of the recordings")
  parser.add_argument("--num-sequences", type=int, default=None,
                      help="number of sequences (default: the preset's, 28 for paper, 8 for small)")
  parser.add_argument("--seed", type=int, default=0, help="dataset seed (equal seeds give equal files)")
  parser.add_argument("--preset", choices=("paper", "small"), default="small",
                      help="paper: ~3848 frames over 20-250-frame sequences; small: 20-40 frames each")
  parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
  args = parser.parse_args(argv)
  if args.num_sequences is not None and args.num_sequences < 1:
    parser.error("--num-sequences must be at least 1")

  from cforce.data import sim
  stats = sim.simulate_dataset(args.out, args.num_sequences, args.seed, args.preset,
                               progress=not args.no_progress)
  print(sim.format_stats(stats, stats["num_frames"], stats["num_sequences"]))
  print(f"wrote {stats['num_sequences']} recordings and stats.json to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(cli_main(main)())
