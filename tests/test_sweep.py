"""cforce.sweep: the vmapped α/β grid trains exactly what sequential training of each point does."""

import json
import pathlib
import sys

import jax
import numpy as np
import pytest

import tinydata
from cforce import experiment
from cforce import sweep

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position


def test_vmapped_equals_sequential(tmp_path):
  tinydata.use_compilation_cache()
  c = tiny.get_config('lstm_shape')
  c.data.dir = str(tinydata.write_tiny_dataset(tmp_path / 'prepared'))
  c.data.pad_multiple = 40
  c.train.epochs = 2
  config = experiment.resolve_config(c)
  data = experiment.load_data(config)
  points = sweep.grid_points([0.0, 100.0], [1.5, 2.75])
  vm, _ = sweep.fit_grid(config, data, points, vmapped=True, progress=False)
  seq, _ = sweep.fit_grid(config, data, points, vmapped=False, progress=False)
  for a, b in zip(vm, seq):
    assert a['best_epoch'] == b['best_epoch']
    np.testing.assert_allclose(a['val_mae'], b['val_mae'], rtol=1e-5)
    np.testing.assert_allclose(a['test_mae'], b['test_mae'], rtol=1e-5)
    # float32 parameters after two epochs: vmapped and sequential programs fuse differently (a few
    # 1e-6 apart); the differences between grid points below are a hundred times that.
    for x, y in zip(jax.tree_util.tree_leaves(a['params']), jax.tree_util.tree_leaves(b['params'])):
      np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
  # α changes the training: those points' parameters differ.
  diff = max(float(np.abs(x - y).max()) for x, y in zip(jax.tree_util.tree_leaves(vm[0]['params']),
                                                       jax.tree_util.tree_leaves(vm[2]['params'])))
  assert diff > 1e-4
  # With α = 0 the loss is plain MAE whatever β: identical results.
  assert vm[0]['val_mae'] == vm[1]['val_mae']

  # The command's library entry writes the table (same grid: the compiled step is reused).
  # By default on this CPU the faster way is chosen by measurement; either trains the same grid.
  out = sweep.run_sweep(c, tmp_path / 'sweep', alphas=[0.0, 100.0], betas=[1.5, 2.75])
  measured = out['measured']
  assert out['mode'] == measured['chosen'] == min(
      ('sequential', 'vmapped'), key=lambda m: measured[m]['predicted_s'])
  assert all(measured[m]['step_s'] > 0 for m in ('sequential', 'vmapped'))
  rows = out['rows']
  assert [(r['alpha'], r['beta']) for r in rows] == [(0, 1.5), (0, 2.75), (100, 1.5), (100, 2.75)]
  saved = json.loads((tmp_path / 'sweep' / 'results.json').read_text())
  assert saved['rows'] == json.loads(json.dumps(rows))
  assert (tmp_path / 'sweep' / 'results.md').read_text().count('\n') == 2 + 4
  np.testing.assert_allclose(rows[2]['val_mae'], vm[2]['val_mae'], rtol=1e-5)


def test_grid_values_out_of_range_are_refused():
  from cforce.errors import ConfigError  # pylint: disable=g-import-not-at-top
  with pytest.raises(ConfigError, match='--alpha.*≥ 0, got -1'):
    sweep.grid_points([-1.0], [2.75])
  with pytest.raises(ConfigError, match='--beta.*> 0 N'):
    sweep.grid_points([0.0], [0.0])


def test_the_default_mode_measures_on_one_cpu_device_and_stacks_elsewhere():
  assert sweep.auto_mode('cpu', 1) == 'measure'
  assert sweep.auto_mode('gpu', 1) == sweep.auto_mode('tpu', 8) == 'vmapped'
  assert sweep.auto_mode() == 'measure'  # this machine's JAX runs on one CPU device
  assert sweep.auto_mode('cpu', 4) == 'vmapped'  # several devices: the points are spread over them
  from cforce.errors import ConfigError  # pylint: disable=g-import-not-at-top
  with pytest.raises(ConfigError, match="sweep mode: one of 'auto'"):
    sweep.run_sweep(None, '/nonexistent', mode='fast')


_SPREAD_SCRIPT = '''
import json, sys
sys.path.insert(0, {tests!r}); sys.path.insert(0, {experiments!r})
import jax, numpy as np
import tiny, tinydata
from cforce import experiment, sweep
tinydata.use_compilation_cache()
c = tiny.get_config('lstm_shape')
c.data.dir = {data!r}
c.data.pad_multiple = 40
c.train.epochs = 2
config = experiment.resolve_config(c)
data = experiment.load_data(config)
points = sweep.grid_points([0.0, 100.0], [1.5, 2.75])[:3]  # 3 points on 2 devices: one pad
vm, _ = sweep.fit_grid(config, data, points, vmapped=True, progress=False)
seq, _ = sweep.fit_grid(config, data, points, vmapped=False, progress=False)
out = {{'devices': len(jax.devices()), 'auto': sweep.auto_mode(),
        'rows': [[(r['alpha'], r['beta'], r['best_epoch'], r['val_mae'], r['test_mae']) for r in rows]
                 for rows in (vm, seq)],
        'max_param_diff': max(float(np.abs(x - y).max()) for a, b in zip(vm, seq)
                              for x, y in zip(jax.tree_util.tree_leaves(a['params']),
                                              jax.tree_util.tree_leaves(b['params'])))}}
print(json.dumps(out))
'''


def test_vmapped_grid_spread_over_two_devices_equals_sequential(tmp_path):
  """K = 3 points on 2 CPU devices (the K axis sharded, padded to 4) train what one device trains
  point by point; with several devices the default is the spread vmapped grid."""
  import os, subprocess  # pylint: disable=g-import-not-at-top,multiple-imports
  data = tinydata.write_tiny_dataset(tmp_path / 'prepared')
  script = _SPREAD_SCRIPT.format(tests=str(ROOT / 'tests'), experiments=str(ROOT / 'experiments'),
                                 data=str(data))
  env = {**os.environ, 'XLA_FLAGS': tinydata.xla_flags(host_devices=2)}
  res = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=300)
  assert res.returncode == 0, res.stderr[-3000:]
  out = json.loads(res.stdout.strip().splitlines()[-1])
  assert out['devices'] == 2 and out['auto'] == 'vmapped'
  vm, seq = out['rows']
  assert len(vm) == len(seq) == 3
  for a, b in zip(vm, seq):
    assert a[:3] == b[:3]  # alpha, beta, best epoch
    np.testing.assert_allclose(a[3:], b[3:], rtol=1e-5)
  assert out['max_param_diff'] < 1e-4
