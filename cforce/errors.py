"""The package's own exception type and the one-line failure path every CLI shares."""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import sys
from typing import Callable, Iterator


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


@contextlib.contextmanager
def quiet_loggers(*names: str) -> Iterator[None]:
  """Raises these loggers to CRITICAL for the duration: libraries that log their internals (Beam's
  runner, Orbax's background threads) around a failure that cforce reports in one line itself."""
  loggers = [logging.getLogger(n) for n in names]
  levels = [lg.level for lg in loggers]
  for lg in loggers:
    lg.setLevel(logging.CRITICAL)
  try:
    yield
  finally:
    for lg, level in zip(loggers, levels):
      lg.setLevel(level)


_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")
_LOCAL_FILE = re.compile(r'(?:local file|Failed writing:) "([^"]+)"')


def os_error_of(e: BaseException, where: str) -> OSError | None:
  """The OSError inside a TensorStore status error (Orbax raises those as ValueError, e.g.
  "RESOURCE_EXHAUSTED: ... No space left on device [os_error_code='28']"), naming the file it gives
  or `where`; None when `e` carries no OS error code."""
  text = str(e)
  code = _OS_ERROR_CODE.search(text)
  if not code:
    return None
  path = _LOCAL_FILE.findall(text)
  errno_ = int(code.group(1))
  return OSError(errno_, os.strerror(errno_), path[-1] if path else where)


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
