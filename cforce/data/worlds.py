"""The simulated worlds, by name: where a dataset of recordings comes from.

  prb  cforce.data.sim: a pseudo-rigid-body catheter (three rigid links) and cforce's own renderer;
       named rigs and randomized rigs (cforce.data.sim.rig).
  rod  cforce.data.rod: a Cosserat-rod catheter on PyElastica filmed by Mitsuba 3; its rigs are
       randomized with `randomize` (needs the `rod` extra: pip install -e '.[rod]').

Both write the same recording format (cforce.data.recording) with the simulator's ground truth; the
per-sequence generators and lengths of a seed are the same in both.
"""

from __future__ import annotations

import functools

from cforce.data import sim
from cforce.errors import ConfigError

WORLDS = ('prb', 'rod')
SOURCES = {'prb': sim.SOURCE, 'rod': 'cforce.data.rod'}


def rod_world():
  """The rod world's package, or a ConfigError saying how to install its engines."""
  try:
    from cforce.data import rod  # pylint: disable=g-import-not-at-top  (an optional extra)
  except ImportError as e:
    raise ConfigError(f"the rod world needs its engines ({e.name or e}): pip install -e '.[rod]'") from None
  return rod


def version(world: str) -> int:
  """The simulator version a world writes into meta.json now."""
  return sim.VERSION if world == 'prb' else rod_world().VERSION


def simulate_dataset(out, num_sequences: int | None, seed: int, preset: str = 'small', progress: bool = True,
                     rig: str = 'nominal', randomize: bool = False, world: str = 'prb') -> dict:
  """`cforce.data.sim.simulate_dataset` in the named world (module doc); returns its statistics."""
  if world not in WORLDS:
    raise ConfigError(f'unknown world {world!r}; choose from {", ".join(WORLDS)}')
  if world == 'prb':
    return sim.simulate_dataset(out, num_sequences, seed, preset, progress=progress, rig=rig, randomize=randomize)
  if rig != 'nominal':
    raise ConfigError(f'the rod world draws its own rigs (randomize); drop the rig {rig!r}')
  sequence = functools.partial(rod_world().simulate_sequence, randomize=randomize)
  return sim.simulate_dataset(out, num_sequences, seed, preset, progress=progress, randomize=randomize,
                              sequence=sequence, world=world)
