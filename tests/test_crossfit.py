"""interval.calibration=crossfit: the interval calibrated on every training sequence's estimate by a
sub-model that never trained on it (cforce.crossfit)."""

import dataclasses
import json
import pathlib
import sys

import jax
import numpy as np
import pytest

import tinydata
from cforce import calibration
from cforce import checkpoint
from cforce import crossfit
from cforce import evaluation
from cforce import experiment
from cforce import training
from cforce.data import pipeline

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position


@pytest.fixture(scope='module')
def run(tmp_path_factory):
  tinydata.use_compilation_cache()
  data_dir = tinydata.write_tiny_dataset(tmp_path_factory.mktemp('tiny') / 'prepared')
  c = tiny.get_config('lstm_shape')
  c.data.dir = str(data_dir)
  c.data.pad_multiple = 40
  c.train.epochs = 2
  c.interval.calibration, c.interval.crossfit_folds = 'crossfit', 3
  workdir = tmp_path_factory.mktemp('run') / 'run'
  res = training.train_and_evaluate(c, workdir)
  return workdir, res


def test_every_training_sequence_is_estimated_by_a_sub_model_that_did_not_train_on_it(run):
  workdir, res = run
  config = checkpoint.load_config(workdir)
  data = experiment.load_data(config)
  folds = crossfit.folds(data, 3, config.seed)
  names = lambda idx: [data.examples[i]['name'] for i in idx]
  # The folds partition the training split, and nothing else.
  assert sorted(i for f in folds for i in f) == list(data.split.train) and len(folds) == 3
  cal = json.loads((workdir / 'calibration.json').read_text())
  assert cal['calibration'] == 'crossfit' and cal['calibration_sequences'] == names([i for f in folds for i in f])
  assert res['test']['interval']['calibration'] == 'crossfit'
  with np.load(workdir / 'crossfit' / 'predictions.npz') as z:
    saved = {k: z[k] for k in z.files}
  model = experiment.build_model(config)
  predict = jax.jit(experiment.make_predict(model, config))
  main_vars, _ = experiment.restore_variables(workdir, config, model,
                                              next(experiment.batches_of(data, folds[0][:1], config)[1]), 'best')
  for k, fold in enumerate(folds):
    sub_dir = workdir / 'crossfit' / f'fold{k}'
    # Sub-model k's own training log: it trained on the other folds' sequences, as many steps as the run.
    log = [json.loads(l) for l in (sub_dir / 'metrics.jsonl').read_text().splitlines()]
    steps_per_epoch = training.duration(config, len(data.split.train) - len(fold))[1]
    assert log[-1]['step'] == 2 * steps_per_epoch
    sub_vars, _ = experiment.restore_variables(sub_dir, config, model,
                                               next(experiment.batches_of(data, fold[:1], config)[1]), 'best')
    fresh = experiment.predict_sequences(predict, sub_vars, data, fold, config)
    full = experiment.predict_sequences(predict, main_vars, data, fold, config)
    for i, p, q in zip(fold, fresh, full):
      np.testing.assert_allclose(saved[data.examples[i]['name']], p, atol=1e-6)
      assert np.abs(p - q).max() > 1e-4  # not the run's own estimate
  # The multiplier is conformal on those estimates: the interval covers at least `level` of them.
  ood = calibration.held_out_scores([calibration.ood_features(data.examples[i]) for i in data.split.train],
                                    [[list(data.split.train).index(i) for i in f] for f in folds])
  idx = [i for f in folds for i in f]
  pred = np.concatenate([saved[data.examples[i]['name']] for i in idx])
  target = np.concatenate([data.examples[i]['force'] for i in idx])
  cov = calibration.coverage(cal['intervals'], pred, target, np.concatenate(ood), [0.5, 0.9])
  for axis in 'xz':
    assert 0.9 <= cov[axis]['0.9']['coverage'] < 0.97 and 0.5 <= cov[axis]['0.5']['coverage'] < 0.6


def test_a_second_evaluation_reads_the_sub_models_estimates(run, monkeypatch):
  workdir, _ = run
  before = json.loads((workdir / 'calibration.json').read_text())

  def no_training(*args, **kwargs):
    raise AssertionError('a sub-model was trained again')

  monkeypatch.setattr(training, 'train', no_training)
  evaluation.evaluate(workdir)
  after = json.loads((workdir / 'calibration.json').read_text())
  assert after['intervals'] == before['intervals']


def test_fewer_than_two_training_sequences_have_no_folds(run):
  workdir, _ = run
  config = checkpoint.load_config(workdir)
  data = experiment.load_data(config)
  one = dataclasses.replace(data, split=pipeline.Split(data.split.train[:1], data.split.val, data.split.test))
  assert crossfit.folds(one, 4, 0) == []
  two = dataclasses.replace(data, split=pipeline.Split(data.split.train[:2], data.split.val, data.split.test))
  assert sorted(crossfit.folds(two, 4, 0)) == [(i,) for i in two.split.train]  # one fold per sequence
