"""`python -m cforce.sim --out DIR --num_sequences N --seed S [--preset paper|small] [--world prb|rod] [--rig NAME | --randomize]`.

Simulates a folder of recordings of the catheter rig (cforce.data.sim), prints the force
statistics beside the paper's Table I and writes them to DIR/stats.json. `--rig` films every
sequence on a named rig (cforce.data.sim.rig: the nominal one, a render shift such as `lighting`
or `camera`, or a mechanics shift such as `stiff`); `--randomize` draws a rig per sequence.
`--world rod` simulates the second world instead (cforce.data.rod: a Cosserat-rod catheter on
PyElastica filmed by Mitsuba 3; `pip install -e '.[rod]'`), whose rigs `--randomize` draws too.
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
  from cforce.data.sim import rig
  flags.DEFINE_enum("rig", "nominal", tuple(rig.NAMED),
                    "the rig every sequence is filmed on: nominal; render shifts "
                    f"{', '.join(rig.RENDER_SHIFTS)}; mechanics shifts {', '.join(rig.MECHANICS_SHIFTS)}",
                    flag_values=fv)
  flags.DEFINE_boolean("randomize", False, "draw a rig per sequence from wide ranges of camera, lighting, "
                       "card, optics, noise and catheter look (domain randomisation)", flag_values=fv)
  flags.DEFINE_enum("world", "prb", ("prb", "rod"),
                    "prb: the pseudo-rigid-body catheter and cforce's renderer (cforce.data.sim); rod: a "
                    "Cosserat rod (PyElastica) filmed by Mitsuba 3 (cforce.data.rod)", flag_values=fv)
  flags.DEFINE_boolean("progress", True, "show the progress bar", flag_values=fv)
  return fv


def main(argv: list[str] | None = None) -> int:
  """argv: the flags (without the program name); None reads sys.argv."""
  argv = sys.argv[1:] if argv is None else list(argv)
  fv = cli.parse(["python -m cforce.sim", *argv], _flags(),
                 "python -m cforce.sim --out DIR [--num_sequences N] [--seed S] [--preset paper|small] "
                 "[--world prb|rod] [--rig NAME | --randomize]")
  cli.require(fv, "out")
  if fv.num_sequences is not None and fv.num_sequences < 1:
    raise ConfigError("--num_sequences: must be at least 1")
  if fv.randomize and fv.rig != "nominal":
    raise ConfigError(f"--randomize draws every sequence's rig; drop --rig={fv.rig}")

  if fv.world != "prb" and fv.rig != "nominal":
    raise ConfigError(f"--rig: the {fv.world} world draws its own rigs (--randomize); drop --rig={fv.rig}")

  from cforce.data import sim, worlds
  stats = worlds.simulate_dataset(fv.out, fv.num_sequences, fv.seed, fv.preset, progress=fv.progress,
                                  rig=fv.rig, randomize=fv.randomize, world=fv.world)
  print(sim.format_stats(stats, stats["num_frames"], stats["num_sequences"]))
  print(f"wrote {stats['num_sequences']} recordings ({stats.get('world', 'prb')} world, {stats['rig']} rig) and "
        f"stats.json to {fv.out}")
  return 0


if __name__ == "__main__":
  sys.exit(cli_main(main)())
