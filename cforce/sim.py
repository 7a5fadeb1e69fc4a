"""`python -m cforce.sim --out DIR --num_sequences N --seed S [--preset paper|small]`.

Simulates a folder of recordings of the catheter rig (cforce.data.sim), prints the force
statistics beside the paper's Table I and writes them to DIR/stats.json.
"""

from __future__ import annotations

import sys

from absl import flags

from cforce import cli
from cforce.errors import ConfigError, cli_main


def _flags() -> flags.FlagValues:
  fv = flags.FlagValues()
  flags.DEFINE_string("out", None, "destination folder of the recordings", flag_values=fv)
  flags.DEFINE_integer("num_sequences", None, "number of sequences (default: the preset's, 28 for paper, "
                       "8 for small)", flag_values=fv)
  flags.DEFINE_integer("seed", 0, "dataset seed (equal seeds give equal files)", flag_values=fv)
  flags.DEFINE_enum("preset", "small", ("paper", "small"),
                    "paper: ~3848 frames over 20-250-frame sequences; small: 20-40 frames each", flag_values=fv)
  flags.DEFINE_boolean("progress", True, "show the progress bar", flag_values=fv)
  return fv


def main(argv: list[str] | None = None) -> int:
  """argv: the flags (without the program name); None reads sys.argv."""
  argv = sys.argv[1:] if argv is None else list(argv)
  fv = cli.parse(["python -m cforce.sim", *argv], _flags(),
                 "python -m cforce.sim --out DIR [--num_sequences N] [--seed S] [--preset paper|small]")
  cli.require(fv, "out")
  if fv.num_sequences is not None and fv.num_sequences < 1:
    raise ConfigError("--num_sequences: must be at least 1")

  from cforce.data import sim
  stats = sim.simulate_dataset(fv.out, fv.num_sequences, fv.seed, fv.preset, progress=fv.progress)
  print(sim.format_stats(stats, stats["num_frames"], stats["num_sequences"]))
  print(f"wrote {stats['num_sequences']} recordings and stats.json to {fv.out}")
  return 0


if __name__ == "__main__":
  sys.exit(cli_main(main)())
