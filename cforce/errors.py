"""The package's own exception type and the one-line failure path every CLI shares."""

from __future__ import annotations

import functools
import sys
from typing import Callable


class CforceError(Exception):
  """A user-facing failure: bad input file, bad config, bad checkpoint.

  The message is one line that names the file (or field) and the problem. CLIs turn it into that line
  on stderr and exit status 2, never a traceback.
  """

  exit_code = 2


class RecordingError(CforceError):
  """A recording folder that is missing, unreadable or inconsistent."""

  def __init__(self, path, problem: str):
    self.path = str(path)
    self.problem = problem
    super().__init__(f"{self.path}: {problem}")


class ConfigError(CforceError):
  """An unknown or invalid configuration field."""


class CheckpointError(CforceError):
  """A checkpoint that is missing or belongs to another model."""


def os_error_line(e: OSError) -> str:
  """One line for a failed file operation: the path(s) and the system's reason."""
  where = ": ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
  reason = e.strerror or e.__class__.__name__
  return f"{where}: {reason}" if where else reason


def cli_main(fn: Callable[..., int | None]) -> Callable[..., int]:
  """Wraps a CLI entry point: CforceError becomes one line on stderr and exit code 2; a failed file
  operation (a read-only or full disk, a file where a folder should be) one line naming the path and
  exit code 2 as well; a closed stdout (`... | head`) ends the command quietly."""

  @functools.wraps(fn)
  def wrapper(*args, **kwargs) -> int:
    try:
      return int(fn(*args, **kwargs) or 0)
    except CforceError as e:
      print(f"cforce: error: {e}", file=sys.stderr)
      return e.exit_code
    except BrokenPipeError:
      # The reader went away: nothing to report. Point stdout at devnull so the interpreter's
      # final flush does not raise again.
      import os  # pylint: disable=g-import-not-at-top
      os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
      return 141
    except OSError as e:
      print(f"cforce: error: {os_error_line(e)}", file=sys.stderr)
      return 2
    except KeyboardInterrupt:
      print("cforce: interrupted", file=sys.stderr)
      return 130

  return wrapper


def print_help_if_asked(argv, flag_values, usage: str) -> None:
  """`-h` / `--help` on an absl-flags CLI: prints the usage and its flags, then exits 0."""
  if any(a in ("-h", "--help", "--helpshort", "--helpfull") for a in list(argv)[1:]):
    print(usage.strip() + "\n\nflags:\n" + flag_values.main_module_help())
    raise SystemExit(0)
