"""One flag style for every `python -m cforce.*` command: absl flags, multiword names spelled with
underscores (`--image_size 32`, `--allow_changes`), booleans as `--flag` / `--noflag`, parsed into a
fresh `absl.flags.FlagValues` per call so that a command's `main(argv)` can run many times in one
process (the tests do).

The dashed spellings of earlier releases (`--image-size`, `--no-progress`) still work, with a note on
stderr; they go in the next release.
"""

from __future__ import annotations

import sys
from typing import Sequence

from absl import flags

from cforce.errors import ConfigError, print_help_if_asked


def _respelled(arg: str, fv: flags.FlagValues) -> str | None:
  """The absl spelling of an earlier release's dashed flag, or None when `arg` is not one."""
  if not arg.startswith('--') or arg.startswith('--config'):
    return None
  name, eq, value = arg[2:].partition('=')
  if '-' not in name:
    return None
  under = name.replace('-', '_')
  if under in fv:
    return f'--{under}{eq}{value}'
  if under.startswith('no_') and under[3:] in fv:  # --no-progress -> --noprogress
    return f'--no{under[3:]}{eq}{value}'
  return None


def parse(argv: Sequence[str], fv: flags.FlagValues, usage: str) -> flags.FlagValues:
  """Parses `argv` (program name first) into `fv`; returns it.

  `-h`/`--help` prints `usage` and the flags and exits 0; an unknown flag or a bad value is one
  `ConfigError` line; an old dashed spelling is rewritten, with a note.
  """
  argv = list(argv)
  print_help_if_asked(argv, fv, usage)
  fixed = argv[:1]
  for a in argv[1:]:
    new = _respelled(a, fv)
    if new is not None:
      old = a.split('=', 1)[0]
      print(f'cforce: note: {old} is spelled {new.split("=", 1)[0]} now; the old spelling goes in the next '
            'release', file=sys.stderr)
      a = new
    fixed.append(a)
  try:
    fv(fixed)
  except flags.Error as e:
    raise ConfigError(str(e).splitlines()[0]) from None
  return fv


def require(fv: flags.FlagValues, *names: str) -> None:
  """One line for the first of `names` that was not given."""
  for n in names:
    if fv[n].value is None:
      raise ConfigError(f'--{n}: required')


def underscore_spellings(parser) -> list[str]:
  """Gives every multiword option of an argparse `parser` (a tool's) the underscore spelling of the
  commands (`--num_sequences`), keeping the dashed one as its earlier spelling; returns those."""
  dashed = []
  for action in list(parser._actions):  # pylint: disable=protected-access
    for opt in list(action.option_strings):
      if opt.startswith('--') and '-' in opt[2:]:
        under = '--' + opt[2:].replace('-', '_')
        if under not in parser._option_string_actions:  # pylint: disable=protected-access
          action.option_strings.insert(0, under)
          parser._option_string_actions[under] = action  # pylint: disable=protected-access
        dashed.append(opt)
  return dashed


def note_dashed(argv: Sequence[str], dashed: Sequence[str]) -> None:
  """The note for each earlier, dashed spelling that `argv` uses."""
  for opt in sorted({a.split('=', 1)[0] for a in argv} & set(dashed)):
    print(f'cforce: note: {opt} is spelled --{opt[2:].replace("-", "_")} now; the old spelling goes in the '
          'next release', file=sys.stderr)


def parse_args(parser, argv: Sequence[str]):
  """A tool's argparse flags, with the commands' underscore spellings (`underscore_spellings`)."""
  dashed = underscore_spellings(parser)
  args = parser.parse_args(list(argv))
  note_dashed(argv, dashed)
  return args
