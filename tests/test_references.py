"""The references beside every simulated result: the true-configuration oracle and the sensor's noise
floor (cforce.baselines), read from the simulator's ground truth by cforce.evaluation."""

import json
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
  preds, kind = evaluation.baseline_predictions(data, list(split.test))
  assert kind == 'configuration'  # the pseudo-rigid-body world has its joint coordinates
  # Its joint chain is a centerline too, in mm with y up: the tip is the chain's last point.
  meta = json.loads((pathlib.Path(info['raw_dir']) / examples[3]['name'] / recording.META).read_text())
  np.testing.assert_allclose(truth[3]['centerline_mm'][:, -1, 0] / meta['mm_per_px'],
                             recording.read_truth(pathlib.Path(info['raw_dir']) / examples[3]['name'],
                                                  ('tip_xy_px',))['tip_xy_px'][:, 0], atol=1e-3)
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
  assert set(evaluation.baseline_predictions(data_elsewhere, [3])[0][0]) == {'median', 'ridge', 'ridge_links'}
  # Without the joint coordinates (another world, or a run tested across worlds) the oracle is the
  # centerline's, fitted on the same training sequences (its accuracy: the synthetic tests below;
  # three training sequences are too few for its 105 inputs to say more here).
  no_q = [{k: v for k, v in t.items() if k != 'q'} for t in truth]
  assert baselines.oracle_kind(no_q) == 'centerline' and baselines.oracle_kind([{}]) is None
  centre = baselines.Oracle.fit([examples[i] for i in split.train], [no_q[i] for i in split.train], 'centerline')
  got = np.concatenate([centre.predict(examples[i], no_q[i]) for i in split.test])
  assert got.shape == target.shape and np.isfinite(got).all()


def _arc(theta0, kappa, length, n=60):
  """(n, 2) points of a circular arc from the origin: initial direction theta0 (rad), curvature kappa."""
  s = np.linspace(0, length, n)
  th = theta0 + kappa * s
  if abs(kappa) < 1e-12:
    return np.stack([s * np.cos(theta0), s * np.sin(theta0)], 1)
  return np.stack([(np.sin(th) - np.sin(theta0)) / kappa, -(np.cos(th) - np.cos(theta0)) / kappa], 1)


def test_centerline_features_read_the_tangents_of_an_arc():
  """On a circular arc the tangent at arc length s from the tip is known in closed form: the
  features hold its bend from the base's direction at every station, the base's and the tip's
  attitudes to the tissue line, and the tip's position in the tissue frame."""
  length, kappa, theta0, tissue = 50.0, 0.03, np.pi * 0.9, -20.0
  c = _arc(theta0, kappa, length, n=4000)[None]
  f = baselines.centerline_features(c, tissue)
  s = np.asarray(baselines.CENTERLINE_STATIONS_MM)
  n = len(s)
  # A chord from s − 1 to s + 1 mm has the direction of the arc's tangent at s (at 0.5 mm at the tip).
  mid = np.maximum(s, 0.5)
  np.testing.assert_allclose(f[0, :n], kappa * (length - mid), atol=1e-3)
  phi = np.deg2rad(tissue)
  np.testing.assert_allclose(f[0, n:n + 4], [np.cos(theta0 - phi), np.sin(theta0 - phi),
                                             np.cos(theta0 + kappa * (length - 0.5) - phi),
                                             np.sin(theta0 + kappa * (length - 0.5) - phi)], atol=1e-3)
  tip = c[0, -1] - c[0, 0]
  np.testing.assert_allclose(f[0, n + 4:n + 6], [tip @ [np.cos(phi), np.sin(phi)], tip @ [-np.sin(phi), np.cos(phi)]])
  assert f[0, -1] == phi
  # A bend through the ±180° line stays continuous over time.
  frames = np.stack([_arc(np.pi, k, length, n=4000) for k in np.linspace(0.05, 0.09, 5)])
  bend = baselines.centerline_features(frames, tissue)[:, 0]
  np.testing.assert_allclose(bend, np.linspace(0.05, 0.09, 5) * (length - 0.5), atol=1e-3)


def test_centerline_oracle_recovers_a_force_linear_in_the_tip_attitude():
  """A force linear in the tip's attitude and bend history is read exactly off the centerline."""
  rng = np.random.default_rng(1)
  seqs = []
  for _ in range(12):
    t = int(rng.integers(20, 40))
    kappa = 0.01 + np.abs(np.cumsum(rng.normal(0, 0.002, t)))
    tissue = rng.uniform(-37, -10)
    c = np.stack([_arc(np.pi, k, 50.0) for k in kappa])
    force = np.stack([0.5 * kappa, -2.0 * kappa], 1).astype(np.float32)
    seqs.append(({'force': force, 'tissue_angle_deg': np.float32(tissue)}, {'centerline_mm': c}))
  oracle = baselines.Oracle.fit([e for e, _ in seqs[:8]], [t for _, t in seqs[:8]], 'centerline')
  err = np.concatenate([oracle.predict(e, t) - e['force'] for e, t in seqs[8:]])
  spread = np.concatenate([e['force'] for e, _ in seqs[8:]])
  assert np.abs(err).mean() < 0.05 * np.abs(spread - np.median(spread, 0)).mean()
