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
    for x, y in zip(jax.tree_util.tree_leaves(a['params']), jax.tree_util.tree_leaves(b['params'])):
      np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
  # α changes the training: those points' parameters differ.
  diff = max(float(np.abs(x - y).max()) for x, y in zip(jax.tree_util.tree_leaves(vm[0]['params']),
                                                       jax.tree_util.tree_leaves(vm[2]['params'])))
  assert diff > 1e-4
  # With α = 0 the loss is plain MAE whatever β: identical results.
  assert vm[0]['val_mae'] == vm[1]['val_mae']

  # The command's library entry writes the table (same grid: the compiled step is reused).
  out = sweep.run_sweep(c, tmp_path / 'sweep', alphas=[0.0, 100.0], betas=[1.5, 2.75], mode='vmapped')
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


def test_the_default_mode_trains_sequentially_on_a_cpu_and_vmapped_on_an_accelerator():
  assert sweep.auto_mode('cpu') == 'sequential'
  assert sweep.auto_mode('gpu') == sweep.auto_mode('tpu') == 'vmapped'
  assert sweep.auto_mode() == 'sequential'  # this machine's JAX runs on its CPU
  from cforce.errors import ConfigError  # pylint: disable=g-import-not-at-top
  with pytest.raises(ConfigError, match="sweep mode: one of 'auto'"):
    sweep.run_sweep(None, '/nonexistent', mode='fast')
