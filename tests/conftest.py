"""Fixtures shared across test files, and one persistent compilation cache for the whole session."""

import os
import shutil

import pytest

import tinydata

# Every test process, and every command a test starts (they inherit the environment), reads and fills
# one cache of compiled XLA programs: the tiny networks, ViBe and TV-L1 are then compiled once per
# machine rather than once per process, and no test writes into the user's ~/.cache.
os.environ['XLA_FLAGS'] = tinydata.xla_flags()
_CACHE = tinydata.use_compilation_cache()
os.environ.update({'CFORCE_JAX_CACHE': _CACHE, 'JAX_COMPILATION_CACHE_DIR': _CACHE,
                   'JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS': '0.5'})


# The files that take longest (minutes with nothing compiled yet) go to the workers first, so no worker
# is left with one of them at the end while the other idles.
SLOW_FIRST = ('test_parallel.py', 'test_stream.py', 'test_report.py', 'test_learning.py', 'test_train.py',
              'test_pretrain.py', 'test_faults.py', 'test_convert.py', 'test_evaluate.py', 'test_sweep.py',
              'test_references.py', 'test_prepare.py')


def pytest_collection_modifyitems(items):
  rank = {name: k for k, name in enumerate(SLOW_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))  # stable: file order kept


@pytest.fixture(scope='session')
def simulated_small(tmp_path_factory):
  """5 simulated 'small' recordings (seed 4) in ROOT/raw, with truth, prepared at 16 px (flow stack 2,
  TV-L1 at 1/8 resolution) into ROOT/prepared; returns ROOT. Simulating and preparing take half a
  minute, so the tests that only read them share one copy: one per session, whichever worker process
  asks first making it while the others wait."""
  if not os.environ.get('PYTEST_XDIST_WORKER'):
    root = tmp_path_factory.mktemp('simulated_small')
    tinydata.simulate_and_prepare(root, 5, seed=4)
    return root
  import fcntl  # pylint: disable=g-import-not-at-top
  root = tmp_path_factory.getbasetemp().parent / 'simulated_small'  # the session's, above every worker's
  with open(root.parent / 'simulated_small.lock', 'w') as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    if not (root / '.complete').is_file():
      shutil.rmtree(root, ignore_errors=True)
      tinydata.simulate_and_prepare(root, 5, seed=4)
      (root / '.complete').touch()
  return root
