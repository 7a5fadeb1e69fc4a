"""cforce.evaluate: metrics from a restored checkpoint, equal to NumPy on its own predictions CSV."""

import json
import pathlib
import sys

import numpy as np
import pytest

import tinydata
from cforce import checkpoint
from cforce import evaluate
from cforce import evaluation
from cforce import experiment
from cforce import training
from cforce.data import pipeline
from cforce.errors import CheckpointError

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
  tinydata.use_compilation_cache()
  data_dir = tinydata.write_tiny_dataset(tmp_path_factory.mktemp('tiny') / 'prepared')
  root = tmp_path_factory.mktemp('runs')
  out = {}
  for name, epochs in (('a', 2), ('b', 1)):
    c = tiny.get_config('lstm_shape')
    c.data.dir = str(data_dir)
    c.data.pad_multiple = 40
    c.train.epochs = epochs
    c.train.evaluate = name == 'a'
    out[name] = (root / name, training.train_and_evaluate(c, root / name))
  return out


def test_metrics_equal_numpy_from_saved_predictions(runs):
  workdir, res = runs['a']
  m = json.loads((workdir / 'eval' / 'metrics.json').read_text())
  assert m['step'] == res['step'] and m['split'] == 'test' and m['network'] == 'lstm_shape'
  pred, target = evaluation.read_predictions(workdir / 'eval' / 'predictions.csv')
  assert len(pred) == m['num_frames']
  with open(workdir / 'eval' / 'predictions.csv') as f:
    names = {line.split(',')[0] for line in f.read().splitlines()[1:]}
  assert names == set(m['sequences'])
  err = pred - target
  np.testing.assert_allclose(m['mae'], np.abs(err).mean(), rtol=1e-6)
  np.testing.assert_allclose(m['mse'], (err ** 2).mean(), rtol=1e-6)
  np.testing.assert_allclose(m['rmse'], np.sqrt((err ** 2).mean()), rtol=1e-6)
  for i, axis in enumerate('xz'):
    np.testing.assert_allclose(m[axis]['mae'], np.abs(err[:, i]).mean(), rtol=1e-6)
    np.testing.assert_allclose(m[axis]['rmse'], np.sqrt((err[:, i] ** 2).mean()), rtol=1e-6)
    rng = target[:, i].max() - target[:, i].min()
    np.testing.assert_allclose(m[axis]['mae_pct_range'], 100 * np.abs(err[:, i]).mean() / rng, rtol=1e-5)
  a = np.abs(err).ravel()
  q1, med, q3 = np.percentile(a, [25, 50, 75])
  b = m['abs_error']
  np.testing.assert_allclose([b['q1'], b['median'], b['q3'], b['iqr'], b['min'], b['max']],
                             [q1, med, q3, q3 - q1, a.min(), a.max()], rtol=1e-6, atol=1e-12)
  for f in ('force_longest.png', 'force_shortest.png', 'error_histogram.png', 'calibration.png'):
    assert (workdir / 'eval' / f).stat().st_size > 1000
  # The interval columns give the coverage and width metrics.json reports at the nominal 90 %.
  lo, _ = evaluation.read_predictions(workdir / 'eval' / 'predictions.csv', 'lo')
  hi, _ = evaluation.read_predictions(workdir / 'eval' / 'predictions.csv', 'hi')
  iv = m['interval']
  assert iv['level'] == 0.9 and iv['method'] == 'neighbours' and iv['calibration_sequences']
  assert not set(iv['calibration_sequences']) & set(m['sequences'])
  for i, axis in enumerate('xz'):
    got = iv['coverage'][axis]['0.9']
    np.testing.assert_allclose(got['coverage'], np.mean((lo[:, i] <= target[:, i]) & (target[:, i] <= hi[:, i])))
    np.testing.assert_allclose(got['mean_width'], np.mean(hi[:, i] - lo[:, i]), rtol=1e-6)
    assert np.all(lo[:, i] < pred[:, i]) and np.all(pred[:, i] < hi[:, i])
  cal = json.loads((workdir / 'calibration.json').read_text())
  assert cal['checkpoint_step'] == m['step'] and cal['intervals']['method'] == 'neighbours'
  # The test split is the longest and the shortest sequence (tiny: 1 + 1).
  assert len(m['sequences']) == 2
  assert res['test']['mae'] == pytest.approx(m['mae'])


def test_baselines_fitted_on_the_training_split(runs):
  """metrics.json's baseline rows equal NumPy on the CSV's baseline columns; the median baseline is
  the training split's median force, and the ratios are network MAE / baseline MAE."""
  workdir, _ = runs['a']
  m = json.loads((workdir / 'eval' / 'metrics.json').read_text())
  config = checkpoint.load_config(workdir)
  data = experiment.load_data(config)
  train_force = np.concatenate([data.examples[i]['force'] for i in data.split.train])
  for b in ('median', 'ridge'):
    pred, target = evaluation.read_predictions(workdir / 'eval' / 'predictions.csv', b)
    np.testing.assert_allclose(m['baselines'][b]['mae'], np.abs(pred - target).mean(), rtol=1e-6)
    np.testing.assert_allclose(m['ratio'][b], m['mae'] / m['baselines'][b]['mae'], rtol=1e-9)
  pred, _ = evaluation.read_predictions(workdir / 'eval' / 'predictions.csv', 'median')
  np.testing.assert_allclose(pred, np.broadcast_to(np.median(train_force, 0), pred.shape), rtol=1e-6)


def test_predictions_match_a_fresh_forward_pass(runs):
  """The CSV holds the restored best checkpoint's predictions, frame by frame."""
  workdir, _ = runs['a']
  config = checkpoint.load_config(workdir)
  data = experiment.load_data(config)
  model = experiment.build_model(config)
  ckpts = checkpoint.Checkpoints(workdir)
  raw, _ = ckpts.restore_raw('best')
  ckpts.close()
  i = data.split.test[0]
  batch = pipeline.collate([data.items[i]], 1, 1)
  pred = np.asarray(model.apply({'params': raw['params'], **raw['model_state']},
                                experiment.model_inputs(batch, config.model), batch['mask']))[0]
  csv_pred, csv_target = evaluation.read_predictions(workdir / 'eval' / 'predictions.csv')
  n = data.lengths[i]
  np.testing.assert_allclose(csv_pred[:n], pred, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(csv_target[:n], data.examples[i]['force'], rtol=1e-6)


def test_cli_latest_and_compare(runs, capsys):
  wa, wb = runs['a'][0], runs['b'][0]
  assert evaluate.main(['cforce.evaluate', '--workdir', str(wb), '--checkpoint', 'latest']) == 0
  out = capsys.readouterr().out
  assert 'MAE' in out and str(wb / 'eval' / 'metrics.json') in out
  assert json.loads((wb / 'eval' / 'metrics.json').read_text())['step'] == runs['b'][1]['step']
  outdir = wa.parent / 'cmp'
  assert evaluate.main(['cforce.evaluate', '--compare', str(wa), str(wb), '--out', str(outdir)]) == 0
  table = capsys.readouterr().out
  rows = [l for l in table.splitlines() if l.startswith('| a ') or l.startswith('| b ')]
  assert len(rows) == 2 and '| LSTMs | - | Shape |' in rows[0]
  assert 'interval covers X / Z' in table.splitlines()[0] and ' % / ' in rows[0]
  ma = json.loads((wa / 'eval' / 'metrics.json').read_text())
  assert f'{ma["mae"]:.4f}' in rows[0]
  assert f'{ma["ratio"]["median"]:.2f}×' in rows[0] and f'{ma["ratio"]["ridge"]:.2f}×' in rows[0]
  # Both runs share a split: one row per baseline, with the MAE evaluate wrote for it.
  base = {b: [l for l in table.splitlines() if l.startswith(f'| {b} baseline ')] for b in ('median', 'ridge')}
  for b, found in base.items():
    assert len(found) == 1 and f'{ma["baselines"][b]["mae"]:.4f}' in found[0]
  assert (outdir / 'boxplot.png').stat().st_size > 1000 and (outdir / 'table.md').is_file()


def test_missing_step_and_other_model(runs, tmp_path):
  wa, _ = runs['a']
  with pytest.raises(CheckpointError, match='no checkpoint at step 99999'):
    evaluation.evaluate(wa, checkpoint=99999)
  # A config claiming another network than the checkpoint's: one clear error.
  other = tmp_path / 'other'
  other.mkdir()
  import shutil
  shutil.copytree(wa / 'checkpoints', other / 'checkpoints')
  c = checkpoint.load_config(wa)
  c.model.head = (12, 8)
  checkpoint.save_config(other, c)
  with pytest.raises(CheckpointError, match='another model'):
    evaluation.evaluate(other)
