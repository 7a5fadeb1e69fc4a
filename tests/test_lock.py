"""cforce.lock: one writer per run directory and dataset, the holder's pid in the refusal, and no stale
lock after a kill."""

import os
import signal
import subprocess
import sys

import pytest

from cforce import lock
from cforce import preparation as prepare
from cforce import training
from cforce.errors import ConfigError

HOLD = """
import sys, time
from cforce import lock
with lock.exclusive(sys.argv[1], 'run directory'):
  print('held', flush=True)
  time.sleep(60)
"""


def test_a_second_holder_is_refused_with_the_first_ones_pid(tmp_path):
  path = tmp_path / 'run' / lock.LOCK_NAME
  with lock.exclusive(path, 'run directory'):
    with pytest.raises(ConfigError, match=f'in use by another cforce process \\(pid {os.getpid()}\\)'):
      with lock.exclusive(path, 'run directory'):
        pass
  with lock.exclusive(path, 'run directory'):  # released
    pass


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
  path = tmp_path / lock.LOCK_NAME
  proc = subprocess.Popen([sys.executable, '-c', HOLD, str(path)], stdout=subprocess.PIPE, text=True)
  try:
    assert proc.stdout.readline().strip() == 'held'
    with pytest.raises(ConfigError, match=f'pid {proc.pid}'):
      with lock.exclusive(path, 'run directory'):
        pass
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  with lock.exclusive(path, 'run directory'):
    pass


def test_train_and_prepare_take_the_lock(tmp_path):
  run = tmp_path / 'run'
  with lock.exclusive(run / lock.LOCK_NAME, 'run directory'):
    with pytest.raises(ConfigError, match='run directory is in use'):
      training.train(None, run)  # refused before the config is even read
  assert not (run / 'config.json').exists()
  out = tmp_path / 'prepared'
  with lock.exclusive(tmp_path / f'.prepared{lock.LOCK_NAME}', 'dataset'):
    with pytest.raises(ConfigError, match='dataset is in use'):
      prepare.prepare(tmp_path / 'raw', out)
  assert not out.exists()
