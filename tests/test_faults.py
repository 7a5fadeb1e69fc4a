"""Faults a run meets from outside: a full or read-only disk mid-run, and kill -9 of `cforce.train`
and `cforce.prepare`. Each ends in one line (or a kill), and the rerun of the same command ends
exactly where an uninterrupted run does, with no log line, checkpoint or dataset lost or doubled."""

import errno
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import tinydata
from cforce import checkpoint
from cforce import experiment
from cforce import training
from cforce.data import dataset
from cforce.errors import cli_main

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position

EPOCHS = 4


@pytest.fixture(scope='module')
def data_dir(tmp_path_factory):
  tinydata.use_compilation_cache()
  return tinydata.write_tiny_dataset(tmp_path_factory.mktemp('tiny') / 'prepared')


def _config(data_dir, epochs=EPOCHS):
  c = tiny.get_config('lstm_shape')
  c.data.dir = str(data_dir)
  c.data.pad_multiple = 40
  c.train.epochs = epochs
  c.train.evaluate = False
  return experiment.resolve_config(c)


def _log(run):
  """metrics.jsonl without the wall times, which differ between runs."""
  return [{k: v for k, v in json.loads(l).items() if k not in training.WALL_CLOCK_FIELDS}
          for l in (run / 'metrics.jsonl').read_text().splitlines()]


def _params(run):
  ckpts = checkpoint.Checkpoints(run)
  state, _ = ckpts.restore_raw('latest')
  ckpts.close()
  return [np.asarray(x) for x in jax.tree_util.tree_leaves(state['params'])]


@pytest.fixture(scope='module')
def straight(data_dir, tmp_path_factory):
  run = tmp_path_factory.mktemp('straight') / 'run'
  training.train(_config(data_dir), run)
  return run


@pytest.mark.parametrize('error', [errno.ENOSPC, errno.EROFS])
def test_a_full_or_read_only_disk_is_one_line_and_the_rerun_loses_nothing(
    data_dir, straight, tmp_path, monkeypatch, capsys, error):
  run = tmp_path / 'run'
  real, calls = training._log, []  # pylint: disable=protected-access

  def failing(workdir, writer, record):
    calls.append(record['epoch'])
    if record['epoch'] == 2:
      raise OSError(error, os.strerror(error), str(workdir / 'metrics.jsonl'))
    real(workdir, writer, record)

  monkeypatch.setattr(training, '_log', failing)
  capsys.readouterr()
  rc = cli_main(lambda: training.train(_config(data_dir), run))()
  err = [l for l in capsys.readouterr().err.splitlines() if l.startswith('cforce: error:')]
  assert rc == 2 and err == [f'cforce: error: {run / "metrics.jsonl"}: {os.strerror(error)}']
  # The epoch whose line could not be written has no checkpoint either: the rerun repeats it.
  assert [r['epoch'] for r in _log(run)] == [1]
  assert checkpoint.Checkpoints(run).latest_step() == _log(run)[0]['step']
  monkeypatch.undo()
  training.train(_config(data_dir), run)
  assert _log(run) == _log(straight)
  for a, b in zip(_params(run), _params(straight)):
    np.testing.assert_array_equal(a, b)


def _train_cmd(data_dir, run):
  return [sys.executable, '-m', 'cforce.train', '--config', str(ROOT / 'experiments' / 'tiny.py:lstm_shape'),
          '--workdir', str(run), f'--config.data.dir={data_dir}', '--config.data.pad_multiple=40',
          f'--config.train.epochs={EPOCHS}', '--config.train.evaluate=False']


def _kill_when(proc, ready, timeout=240):
  """SIGKILL `proc` as soon as `ready()` holds; False if it ended first."""
  deadline = time.time() + timeout
  while time.time() < deadline and proc.poll() is None:
    if ready():
      proc.send_signal(signal.SIGKILL)
      proc.wait()
      return True
    time.sleep(0.02)
  return False


def test_kill_9_during_training_then_the_same_command_ends_as_an_uninterrupted_run(
    data_dir, straight, tmp_path):
  run = tmp_path / 'run'
  log = run / 'metrics.jsonl'
  proc = subprocess.Popen(_train_cmd(data_dir, run), stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, cwd=ROOT)  # the session's compilation cache (conftest)
  # Killed as soon as the first epoch's line is on disk: before, during or after its checkpoint.
  assert _kill_when(proc, lambda: log.exists() and log.read_text().count('\n') >= 1), \
      proc.stderr.read().decode()[-2000:]
  proc.stderr.close()
  done = subprocess.run(_train_cmd(data_dir, run), capture_output=True, text=True, cwd=ROOT,
                        timeout=300)
  assert done.returncode == 0, done.stderr[-2000:]
  assert _log(run) == _log(straight)
  for a, b in zip(_params(run), _params(straight)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  assert not list((run / 'checkpoints').rglob('*.damaged'))


def test_kill_9_during_prepare_then_the_same_command_builds_the_same_dataset(tmp_path):
  from test_prepare import _synthetic  # pylint: disable=g-import-not-at-top
  from cforce.data.recording import write_recording  # pylint: disable=g-import-not-at-top
  from cforce import preparation as prepare  # pylint: disable=g-import-not-at-top
  raw = tmp_path / 'raw'
  for i in range(4):
    write_recording(raw / f'seq_{i}', **_synthetic(5, i))
  tvl1 = {'nscales': 1, 'warps': 1, 'innerIterations': 10, 'medianFiltering': 1}
  tinydata.use_compilation_cache()
  # test_prepare's synthetic shaft is lighter than its plate: its tip is read the paper's way.
  prepare.prepare(raw, tmp_path / 'straight', image_size=32, tvl1_params=tvl1, progress=False,
                  tip_angle_params={'method': 'paper'})
  cmd = [sys.executable, '-m', 'cforce.prepare', '--raw', str(raw), '--image_size', '32',
         '--noprogress', *[a for k, v in tvl1.items() for a in ('--tvl1', f'{k}={v}')], '--tip_angle', 'method=paper']
  out = tmp_path / 'killed'
  # The subprocesses find this process's compilations in the session's cache (conftest).
  proc = subprocess.Popen([*cmd, '--out', str(out)], stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL, cwd=ROOT)
  # Killed once two recordings are done: during the third, or while the dataset is written.
  assert _kill_when(proc, lambda: len(list((out / 'cache').glob('seq_*.npz'))) >= 2)
  assert not dataset.is_complete(out)
  again = subprocess.run([*cmd, '--out', str(out)], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
  assert again.returncode == 0, again.stderr[-2000:]
  assert dataset.dataset_info(out) == dataset.dataset_info(tmp_path / 'straight')
  for a, b in zip(dataset.read_all(out), dataset.read_all(tmp_path / 'straight')):
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert not list(out.glob('.incomplete-*'))
