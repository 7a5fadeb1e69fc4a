"""Networks learn: on a small simulated dataset the real trainer fits the training sequences far below
the median predictor, and a network with the geometry's causal history beats the median on
sequences it never saw, so a network that learns nothing cannot land silently.

The fuller held-out check (k-fold CV against the median and ridge baselines on a seed the configs
were not tuned on) takes minutes and lives in tools/check_learning.py.
"""

import json
import pathlib
import sys

import numpy as np
import pytest

import tinydata
from cforce import evaluation
from cforce import experiment
from cforce import training

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position


@pytest.fixture(scope='module')
def simulated(tmp_path_factory):
  tinydata.use_compilation_cache()
  return tinydata.simulate_and_prepare(tmp_path_factory.mktemp('learn'), 12, seed=3)


def test_small_network_fits_simulated_sequences_far_below_the_median(simulated, tmp_path):
  c = tiny.get_config('lstm_shape')
  c.data.dir = str(simulated)
  c.data.pad_multiple = 40
  c.data.val_fraction = 0.0
  c.model.use_geometry = True
  c.model.shape_layers = (16,)
  c.optim.schedule, c.optim.learning_rate, c.optim.warmup_steps = 'warmup_cosine', 1e-2, 20
  c.train.steps, c.train.batch_size, c.train.eval_every = 300, 4, 50
  c.train.evaluate = False
  config = experiment.resolve_config(c)
  training.train(config, tmp_path / 'run')
  log = [json.loads(l) for l in (tmp_path / 'run' / 'metrics.jsonl').read_text().splitlines()]
  data = experiment.load_data(config)
  force = np.concatenate([data.examples[i]['force'] for i in data.split.train])
  median_mae = float(np.abs(force - np.median(force, 0)).mean())
  assert log[-1]['step'] >= 300
  assert log[-1]['train_mae'] < 0.3 * median_mae, (log[-1]['train_mae'], median_mae)
  assert log[-1]['train_mae'] < log[0]['train_mae']  # a learning curve, not a lucky init


def test_network_with_geometry_history_beats_the_median_on_held_out_sequences(simulated, tmp_path):
  """8 training sequences, 4 held out (one CV fold): the evaluation's own baseline lines."""
  c = tiny.get_config('lstm_shape')
  c.data.dir = str(simulated)
  c.data.pad_multiple = 40
  c.data.split, c.data.num_folds, c.data.fold, c.data.val_fraction = 'kfold', 3, 0, 0.0
  c.model.use_geometry = c.model.geometry_history = c.model.geometry_skip = True
  c.model.shape_layers = (16,)
  c.model.dropout = 0.2
  c.optim.schedule, c.optim.learning_rate, c.optim.warmup_steps = 'warmup_cosine', 3e-3, 20
  c.optim.weight_decay, c.optim.clip_norm = 0.1, 1.0
  c.train.steps, c.train.batch_size, c.train.eval_every = 300, 4, 1000
  c.train.evaluate = False
  config = experiment.resolve_config(c)
  training.train(config, tmp_path / 'run')
  m = evaluation.evaluate(tmp_path / 'run', checkpoint='latest', split='test')
  assert m['ratio']['median'] < 0.7, (m['mae'], m['baselines'])
