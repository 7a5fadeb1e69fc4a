"""cforce.parallel: data-parallel training on a device mesh and over several processes (JAX's
distributed runtime) trains what one device trains, and resumes."""

import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import tinydata
from cforce import checkpoint
from cforce import parallel
from cforce.errors import ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(('localhost', 0))
    return s.getsockname()[1]


def _train(data_dir, workdir, epochs=3, *extra, host_devices=4, env_extra=None):
  """Starts `cforce.train` on the tiny gru_concat, both streams and quick to compile (dropout on: its
  masks must not depend on the split either) in a process that sees `host_devices` CPU devices (0: no XLA flag)."""
  env = {**os.environ, 'JAX_PLATFORMS': 'cpu', 'XLA_FLAGS': tinydata.xla_flags(host_devices)}
  cmd = [sys.executable, '-m', 'cforce.train', '--config', str(ROOT / 'experiments' / 'tiny.py:gru_concat'),
         '--workdir', str(workdir), f'--config.data.dir={data_dir}', '--config.data.pad_multiple=40',
         f'--config.train.epochs={epochs}', '--config.model.dropout=0.1', *extra]
  return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)


def _two_processes(data_dir, workdir, epochs, *extra):
  port = _free_port()
  return [_train(data_dir, workdir, epochs, '--config.train.batch_size=4', f'--coordinator_address=localhost:{port}',
                 '--num_processes=2', f'--process_id={i}', *extra, host_devices=0) for i in range(2)]


def _wait(procs):
  outs = []
  for p in procs:
    out, err = p.communicate(timeout=500)
    assert p.returncode == 0, err[-3000:]
    outs.append((out, err))
  return outs


def _log(workdir):
  return [json.loads(l) for l in (workdir / 'metrics.jsonl').read_text().splitlines()]


def _params(workdir):
  state, step = checkpoint.Checkpoints(workdir).restore_raw('latest')
  return step, [np.asarray(x) for x in jax.tree_util.tree_leaves(state['params'])]


def _same_run(a_dir, b_dir):
  a, b = _log(a_dir), _log(b_dir)
  assert len(a) == len(b) == 2
  for key in ('train_loss', 'train_mae', 'val_mae'):
    np.testing.assert_allclose([r[key] for r in b], [r[key] for r in a], rtol=1e-5, atol=1e-7)
  (step_a, pa), (step_b, pb) = _params(a_dir), _params(b_dir)
  assert step_a == step_b and len(pa) == len(pb)
  for x, y in zip(pa, pb):
    # Float summation order differs between the splits; Adam's normalised step turns a last-digit
    # gradient difference on a near-zero gradient into ~1e-6 of a parameter (seen: 3e-6).
    np.testing.assert_allclose(y, x, rtol=1e-4, atol=2e-5)


def test_four_devices_and_two_processes_train_what_one_device_trains(tmp_path):
  """Two epochs on one device, on four, and on two processes, which train the first epoch, stop, and
  both resume from their checkpoint for the second: the same run every time."""
  data_dir = tinydata.write_tiny_dataset(tmp_path / 'prepared')
  one, four, two = tmp_path / 'one', tmp_path / 'four', tmp_path / 'two'
  procs = [_train(data_dir, one, 2, '--config.train.batch_size=4', '--config.train.devices=1'),
           _train(data_dir, four, 2, '--config.train.batch_size=4', '--config.train.evaluate=False'),
           *_two_processes(data_dir, two, 1)]
  _wait(procs)
  # A batch that does not split over the devices is one line, refused before anything is written.
  uneven = _train(data_dir, tmp_path / 'uneven', 1, '--config.train.batch_size=6')
  (_, err0), _ = _wait(_two_processes(data_dir, two, 2, '--allow_changes'))
  assert 'resuming' in err0
  _, err = uneven.communicate(timeout=300)
  assert not (tmp_path / 'uneven' / 'config.json').exists()
  assert uneven.returncode == 2 and err.strip().splitlines() == [
      'cforce: error: train.batch_size: 6 sequences do not split over 4 devices (train.devices); '
      'use a multiple of 4'], err
  assert [(r['devices'], r['processes']) for r in _log(one)] == [(1, 1)] * 2
  assert [(r['devices'], r['processes']) for r in _log(four)] == [(4, 1)] * 2  # every device by default
  log = _log(two)
  assert [(r['devices'], r['processes']) for r in log] == [(2, 2)] * 2  # one log, from process 0
  assert [r['epoch'] for r in log] == [1, 2] and log[-1]['step'] > log[-2]['step']
  _same_run(one, four)
  _same_run(one, two)

  # A multi-process job leaves the test-split evaluation to one process afterwards, which reads the
  # checkpoint the two processes wrote.
  assert not (two / 'eval').exists() and (one / 'eval' / 'metrics.json').is_file()
  evaluate = subprocess.Popen([sys.executable, '-m', 'cforce.evaluate', '--workdir', str(two)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
  _wait([evaluate])
  np.testing.assert_allclose(json.loads((two / 'eval' / 'metrics.json').read_text())['mae'],
                             json.loads((one / 'eval' / 'metrics.json').read_text())['mae'], rtol=1e-5)


def test_mesh_size_and_the_distributed_flags_are_checked():
  mesh = parallel.make_mesh(1)
  parallel.check_batch_size(3, mesh)  # one device takes any batch
  assert parallel.describe(mesh)['devices'] == 1 and parallel.describe(mesh)['processes'] == 1
  with pytest.raises(ConfigError, match='train.devices: 64 asked for, 1 cpu'):
    parallel.make_mesh(64)
  assert parallel.initialize() is False  # no flags: a single-process run
  with pytest.raises(ConfigError, match='need --coordinator_address'):
    parallel.initialize(num_processes=2, process_id=0)
  with pytest.raises(ConfigError, match='need 0 <= id < number of processes'):
    parallel.initialize('localhost:1', num_processes=2, process_id=2)


def test_a_process_whose_peers_never_join_stops_with_one_line(tmp_path):
  p = _train(tmp_path / 'none', tmp_path / 'run', 1, f'--coordinator_address=localhost:{_free_port()}',
             '--num_processes=2', '--process_id=0', '--join_timeout=3', host_devices=0)
  _, err = p.communicate(timeout=120)
  assert p.returncode == 2, err[-2000:]
  lines = err.strip().splitlines()
  assert 'waiting up to 3 s for the others' in lines[0]
  assert lines[-1].startswith('cforce: error: localhost:') and 'not every process of the job joined within 3 s' in lines[-1]
  assert not any('stack trace' in l for l in lines)


_AGREE = '''
import sys
import numpy as np
from cforce import parallel
pid = int(sys.argv[2])
parallel.initialize(sys.argv[1], num_processes=2, process_id=pid)
tree = {'stats': np.full(3, 1.0 + pid * 1e-7, np.float32), 'step': np.int32(5 + pid)}
out = parallel.agree(tree)
print(repr(out['stats'].tolist()), int(out['step']))
'''


def test_every_process_starts_from_process_0s_values():
  """Values computed on each process (the input statistics, the ridge start) can differ in their last
  bits; `agree` gives every process process 0's, so that replicating them is legal."""
  port = _free_port()
  env = {**os.environ, 'JAX_PLATFORMS': 'cpu', 'XLA_FLAGS': tinydata.xla_flags()}
  procs = [subprocess.Popen([sys.executable, '-c', _AGREE, f'localhost:{port}', str(i)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT) for i in range(2)]
  outs = [out.strip().splitlines()[-1] for out, _ in _wait(procs)]  # gloo has its own lines before
  assert outs == ['[1.0, 1.0, 1.0] 5'] * 2, outs
