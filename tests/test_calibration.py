"""cforce.calibration: split-conformal intervals hold their nominal coverage on exchangeable sequences
and adapt to the error's scale; the out-of-distribution score is scipy's Mahalanobis distance."""

import numpy as np
import pytest
from scipy.spatial import distance

from cforce import calibration
from cforce.errors import ConfigError


def _sequences(rng, n, length=60):
  """n sequences whose Laplace error grows with the true |force| and with a per-frame score d:
  (preds, targets, scores)."""
  preds, targets, scores = [], [], []
  for _ in range(n):
    force = np.stack([0.2 * np.sin(np.linspace(0, 3, length) + rng.uniform(0, 3)),
                      np.abs(0.3 * np.sin(np.linspace(0, 2, length)))], axis=1) * rng.uniform(0.5, 1.5)
    d = rng.uniform(0.5, 2.0, length)
    scale = 0.001 + 0.08 * np.abs(force) + 0.005 * d[:, None]
    preds.append(force)
    targets.append(force + rng.laplace(size=force.shape) * scale)
    scores.append(d)
  return preds, targets, scores


def test_conformal_quantile_is_the_rank_of_split_conformal():
  scores = np.arange(1.0, 11.0)  # n = 10
  assert calibration.conformal_quantile(scores, 0.5) == 6.0     # ceil(11 · 0.5) = 6th smallest
  assert calibration.conformal_quantile(scores, 0.9) == 10.0    # ceil(9.9) = 10th
  assert calibration.conformal_quantile(scores, 0.95) == float('inf')  # ceil(10.45) = 11 > n


@pytest.mark.parametrize('method', calibration.METHODS)
def test_nominal_coverage_on_new_sequences(method):
  rng = np.random.default_rng(0)
  model = calibration.fit_intervals(*_sequences(rng, 30), method=method)
  preds, targets, scores = _sequences(rng, 200)
  cov = calibration.coverage(model, np.concatenate(preds), np.concatenate(targets), np.concatenate(scores))
  for axis in 'xz':
    for level in calibration.LEVELS:
      assert abs(cov[axis][str(level)]['coverage'] - level) < 0.03, (method, axis, level, cov[axis][str(level)])


def test_scaled_intervals_find_the_true_scale_and_beat_every_constant_band():
  rng = np.random.default_rng(1)
  cal = _sequences(rng, 30)
  fit = calibration.fit_intervals(*cal, method='scaled', scale_fraction=1.0)
  scaled = calibration.fit_intervals(*cal, method='scaled')
  constant = calibration.fit_intervals(*cal, method='constant')
  # |Laplace(b)| has mean b: the fitted scale is the true one, 0.001 + 0.08 |F| + 0.005 d.
  np.testing.assert_allclose(fit['weights']['x'], [0.001, 0.08, 0.0, 0.005], atol=0.004)
  np.testing.assert_allclose(fit['weights']['z'], [0.001, 0.0, 0.08, 0.005], atol=0.01)  # |Fx|, |Fz| correlate
  # The shipped scale goes half-way from that fit to the constant scale, the mean |error|.
  pred, target = np.concatenate(cal[0]), np.concatenate(cal[1])
  for i, axis in enumerate('xz'):
    mean = np.abs(pred - target)[:, i].mean()
    np.testing.assert_allclose(scaled['weights'][axis], 0.5 * np.array(fit['weights'][axis]) + [0.5 * mean, 0, 0, 0],
                               rtol=1e-12)
  preds, targets, scores = (np.concatenate(x) for x in _sequences(rng, 200))
  f = calibration.coverage(fit, preds, targets, scores)['z']['0.9']
  s = calibration.coverage(scaled, preds, targets, scores)['z']['0.9']
  c = calibration.coverage(constant, preds, targets, scores)['z']['0.9']
  ideal = 2 * np.log(10) * np.mean(0.001 + 0.08 * np.abs(preds[:, 1]) + 0.005 * scores)  # true scale, 90 %
  assert f['mean_width'] < 1.03 * ideal
  # The band of least mean width for a given coverage grows slower than the error's scale: halving
  # the slopes narrows it even where the fit is exact.
  assert s['mean_width'] / s['constant_width'] < f['mean_width'] / f['constant_width'] < 0.97
  # A constant band is its own narrowest constant band of that coverage, less the slack above the
  # largest error it holds: twice that error, exactly.
  h = calibration.half_width(constant, preds, scores, 0.9)[0, 1]
  err = np.abs(preds[:, 1] - targets[:, 1])
  assert c['constant_width'] == 2 * err[err <= h].max() <= c['mean_width']
  assert c['mean_width'] == pytest.approx(c['constant_width'], rel=0.02)
  with pytest.raises(ConfigError, match=r'interval.scale_fraction: 1.5 is not in \[0, 1\]'):
    calibration.fit_intervals(*cal, scale_fraction=1.5)


def _one_sided_sequences(rng, n, length=60):
  """n sequences whose error is large only where the X force is positive (dragging one way), a scale
  no non-negative combination of |ŷ_x|, |ŷ_z| can follow: (preds, targets, scores)."""
  preds, targets, scores = [], [], []
  for _ in range(n):
    t = np.linspace(0, 4, length) + rng.uniform(0, 6)
    force = np.stack([0.2 * np.sin(t), -np.abs(0.3 * np.cos(0.5 * t))], axis=1)
    scale = np.where(force[:, :1] > 0, 0.02, 0.002) * np.ones((1, 2))
    preds.append(force)
    targets.append(force + rng.laplace(size=force.shape) * scale)
    scores.append(np.ones(length))
  return preds, targets, scores


def test_neighbour_scale_follows_what_a_linear_one_cannot():
  rng = np.random.default_rng(4)
  cal = _one_sided_sequences(rng, 30)
  models = {m: calibration.fit_intervals(*cal, method=m) for m in calibration.METHODS}
  preds, targets, scores = (np.concatenate(x) for x in _one_sided_sequences(rng, 200))
  cov = {m: calibration.coverage(models[m], preds, targets, scores)['x']['0.9'] for m in models}
  for m, c in cov.items():
    assert abs(c['coverage'] - 0.9) < 0.03, (m, c)
  assert cov['neighbours']['mean_width'] < 0.8 * cov['constant']['mean_width']
  assert cov['neighbours']['mean_width'] < 0.8 * cov['scaled']['mean_width']
  # The looked-up error is the k nearest calibration frames' mean |error| (scikit-learn's k-NN
  # regression in the same units), one frame at a time as in a batch.
  from sklearn.neighbors import KNeighborsRegressor  # pylint: disable=g-import-not-at-top
  table = models['neighbours']['neighbours']
  spread, k = np.asarray(table['spread']), table['k']
  assert k == round(calibration.NEIGHBOUR_FRACTION * len(table['estimate']))
  ref = KNeighborsRegressor(n_neighbors=k).fit(np.asarray(table['estimate']) / spread,
                                               np.stack([table['error']['x'], table['error']['z']], 1))
  got = calibration.neighbour_error(table, preds[:300])
  np.testing.assert_allclose(got, ref.predict(preds[:300] / spread), rtol=1e-9)
  one = np.concatenate([calibration.neighbour_error(table, p[None]) for p in preds[:20]])
  np.testing.assert_array_equal(one, got[:20])
  # A calibration frame's own sequence is left out of its look-up.
  groups = np.concatenate([np.full(len(p), i) for i, p in enumerate(cal[0])])
  loo = calibration.neighbour_error(table, np.asarray(table['estimate'])[:60], exclude=groups[:60], groups=groups)
  keep = groups != 0
  ref = KNeighborsRegressor(n_neighbors=k).fit(np.asarray(table['estimate'])[keep] / spread,
                                               np.asarray(table['error']['x'])[keep])
  np.testing.assert_allclose(loo[:, 0], ref.predict(np.asarray(table['estimate'])[:60] / spread), rtol=1e-9)


def test_interval_is_centred_on_the_estimate_and_orders_its_levels():
  rng = np.random.default_rng(2)
  model = calibration.fit_intervals(*_sequences(rng, 10))
  pred, score = np.array([[0.1, 0.2], [-0.3, 0.0]]), np.array([1.0, 3.0])
  lo, hi = calibration.interval(model, pred, score, 0.9)
  np.testing.assert_allclose((lo + hi) / 2, pred, atol=1e-15)
  widths = [calibration.half_width(model, pred, score, lv) for lv in calibration.LEVELS]
  assert all(np.all(a < b) for a, b in zip(widths, widths[1:]))
  with pytest.raises(ConfigError, match='not calibrated'):
    calibration.interval(model, pred, score, 0.42)
  with pytest.raises(ConfigError, match='not one of'):
    calibration.fit_intervals(*_sequences(rng, 2), method='quantile')


def test_ood_score_is_mahalanobis_and_separates_shifted_frames():
  rng = np.random.default_rng(3)
  mix = rng.normal(size=(11, 11))
  train = [rng.normal(size=(50, 11)) @ mix for _ in range(20)]
  model = calibration.fit_ood(train, train[:5])
  x = rng.normal(size=(400, 11)) @ mix
  vi = np.asarray(model['precision']) / np.outer(model['scale'], model['scale'])
  ref = [distance.mahalanobis(r, model['mean'], vi) / np.sqrt(11) for r in x]
  np.testing.assert_allclose(calibration.ood_score(model, x), ref, rtol=1e-9)
  normal = calibration.ood_score(model, x)
  assert 0.7 < np.median(normal) < 1.3
  shifted = calibration.ood_score(model, x + 3 * np.asarray(model['scale']))
  assert np.min(shifted) > np.max(normal) and np.mean(normal > model["threshold"]) < 0.04


def test_ood_features_of_a_prepared_example():
  shape = np.zeros((3, 8, 8, 3), np.uint8)
  shape[:, 2:4, 1:7] = 200
  f = calibration.ood_features({'shape': shape, 'angle': np.array([1.0, 2.0, 3.0], np.float32),
                                'links': np.ones((3, 4), np.float32)})
  assert f.shape == (3, 11) and f.dtype == np.float64
  np.testing.assert_allclose(f[:, 6], [1.0, 2.0, 3.0])
  np.testing.assert_allclose(f[0, 0], 12 / 64)  # the area fraction of the moments
  assert calibration.ood_features({'shape': shape, 'angle': np.zeros(3)}).shape == (3, 7)


def test_a_calibration_file_that_is_not_whole_is_one_line(tmp_path):
  rng = np.random.default_rng(5)
  model = calibration.fit_intervals(*_sequences(rng, 4))
  calibration.save(tmp_path, {'intervals': model, 'level': 0.9})
  assert calibration.load(tmp_path)['intervals'] == model
  del model['neighbours']
  calibration.save(tmp_path, {'intervals': model, 'level': 0.9})
  with pytest.raises(ConfigError, match='calibration.json: its interval model is incomplete'):
    calibration.load(tmp_path)
  (tmp_path / calibration.FILE).write_text('{"intervals": ')
  with pytest.raises(ConfigError, match='not valid JSON'):
    calibration.load(tmp_path)


@pytest.mark.parametrize('calibrated_on, in_sample, warned', [
    ('validation', False, True), ('crossfit', False, False), ('validation', True, False)])
def test_summary_warns_when_the_validation_sequences_calibrate(calibrated_on, in_sample, warned):
  band = {'coverage': 0.8, 'mean_width': 0.05, 'width_over_mae': 4.0, 'constant_width': 0.06}
  m = {'interval': {'level': 0.9, 'method': 'neighbours', 'calibration': calibrated_on, 'in_sample': in_sample,
                    'calibration_sequences': [0, 1, 2], 'coverage': {a: {'0.9': band} for a in 'xz'}}}
  text = calibration.summary(m)
  assert 'covers X 80.0 %, Z 80.0 %' in text
  assert ('WARNING' in text) == warned
  assert (' validation sequences' in text.splitlines()[0]) == (calibrated_on == 'validation')
