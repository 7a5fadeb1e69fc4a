"""One writer per run directory or dataset: an exclusive advisory lock (`fcntl.flock`).

  with lock.exclusive(path, 'run directory'):
    ...   # nobody else holds `path` meanwhile

The lock is a file `.cforce.lock` in (or, for a path that a command replaces, beside) the folder; it holds
the pid of its holder, named in the error a second writer gets. The kernel drops a flock when its
process exits, however it exits, so a killed run never leaves a stale lock behind. Where `fcntl` does not
exist (Windows), locking is skipped.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
from typing import Iterator

from cforce.errors import ConfigError

try:
  import fcntl
except ImportError:  # pragma: no cover - not on POSIX
  fcntl = None

LOCK_NAME = '.cforce.lock'


@contextlib.contextmanager
def exclusive(lock_file: str | os.PathLike, what: str) -> Iterator[None]:
  """Holds the lock `lock_file` (created with its folder if missing) for the `with` block.

  Raises ConfigError naming `what`, the path and the holder's pid when another process holds it.
  """
  path = pathlib.Path(lock_file)
  if fcntl is None:
    yield
    return
  try:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  except OSError as e:
    raise ConfigError(f'{path.parent}: cannot lock the {what} ({e.strerror})') from None
  try:
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      holder = os.pread(fd, 32, 0).decode(errors='replace').strip() or 'unknown'
      raise ConfigError(f'{path.parent}: the {what} is in use by another cforce process (pid {holder}); '
                        'wait for it or use another path') from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f'{os.getpid()}\n'.encode(), 0)
    yield
  finally:
    os.close(fd)  # releases the flock
