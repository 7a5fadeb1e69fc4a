"""The references beside every simulated result: the true-configuration oracle and the sensor's noise
floor (cforce.baselines), read from the simulator's ground truth by cforce.evaluation."""

import pathlib

import numpy as np

from cforce import baselines
from cforce import evaluation
from cforce import experiment
from cforce.data import dataset
from cforce.data import pipeline
from cforce.data import recording
from cforce.preprocess import history


def _sequence(rng, t, w):
  q = np.cumsum(rng.normal(0, 0.02, (t, 4)), axis=0)
  tissue = rng.uniform(-37, -10)
  x = history.causal_history(np.concatenate([q, np.full((t, 1), np.deg2rad(tissue))], 1))
  force = (x @ w).astype(np.float32)
  return {'force': force, 'tissue_angle_deg': np.float32(tissue)}, {'q': q, 'force_true': force.astype(np.float64)}


def test_oracle_recovers_a_force_linear_in_the_configuration_history():
  """Where the force is a linear function of the configuration's causal history, the oracle is
  exact on unseen sequences (it is that linear model), far below the median."""
  rng = np.random.default_rng(0)
  w = rng.normal(0, 1, (35, 2))
  seqs = [_sequence(rng, int(rng.integers(20, 40)), w) for _ in range(12)]
  oracle = baselines.Oracle.fit([e for e, _ in seqs[:8]], [t for _, t in seqs[:8]])
  err = np.concatenate([oracle.predict(e, t) - e['force'] for e, t in seqs[8:]])
  spread = np.concatenate([e['force'] for e, _ in seqs[8:]])
  assert np.abs(err).mean() < 0.01 * np.abs(spread - np.median(spread, 0)).mean()


def test_read_truth_without_ground_truth_is_none(tmp_path):
  assert recording.read_truth(tmp_path, baselines.TRUTH_KEYS) is None


def test_references_on_simulated_recordings(simulated_small):
  """On the simulator's recordings: the noise floor is the noise-free force against the label (the
  100 Hz log's noise, 3–4 mN per axis, interpolated to the frames), and the oracle is fitted on the
  training sequences only and beats the median there."""
  root = pathlib.Path(simulated_small)
  examples = dataset.read_all(root / 'prepared')
  info = dataset.dataset_info(root / 'prepared')
  split = pipeline.Split(train=(0, 1, 2), val=(), test=(3, 4))
  data = experiment.Data(examples, split, examples, None, info)
  truth = evaluation.ground_truth(data)
  assert truth is not None and all(len(t['q']) == len(e['force']) for t, e in zip(truth, examples))
  preds = evaluation.baseline_predictions(data, list(split.test))
  for p, i in zip(preds, split.test):
    assert set(p) == {'median', 'ridge', 'ridge_links', 'oracle', 'noise_floor'}  # the default pipeline reads the links
    np.testing.assert_array_equal(p['noise_floor'], truth[i]['force_true'])
  target = np.concatenate([examples[i]['force'] for i in split.test])
  floor = np.abs(np.concatenate([p['noise_floor'] for p in preds]) - target).mean()
  assert 0.0008 < floor < 0.005
  oracle = baselines.Oracle.fit([examples[i] for i in split.train], [truth[i] for i in split.train])
  np.testing.assert_allclose(np.concatenate([p['oracle'] for p in preds]),
                             np.concatenate([oracle.predict(examples[i], truth[i]) for i in split.test]))
  # A dataset whose recordings lack the ground truth has no references.
  data_elsewhere = experiment.Data(examples, split, examples, None, {**info, 'raw_dir': str(root / 'nowhere')})
  assert evaluation.ground_truth(data_elsewhere) is None
  assert set(evaluation.baseline_predictions(data_elsewhere, [3])[0]) == {'median', 'ridge', 'ridge_links'}
