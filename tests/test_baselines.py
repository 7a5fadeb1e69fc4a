"""cforce.baselines and cforce.preprocess.moments: moments equal OpenCV's, and the ridge baseline
recovers a force that is linear in the geometry's history where the median cannot."""

import cv2
import numpy as np

from cforce import baselines
from cforce.preprocess import moments


def _images(rng, t=5, s=24):
  img = np.zeros((t, s, s, 3), np.uint8)
  for k in range(t):
    y0, x0 = rng.integers(2, s // 2, size=2)
    img[k, y0:y0 + rng.integers(3, 10), x0:x0 + rng.integers(2, 12), rng.integers(0, 3)] = rng.integers(1, 255)
    img[k, rng.integers(0, s), rng.integers(0, s), :] = 7  # a stray pixel, counted as catheter
  return img


def test_shape_moments_equal_opencv():
  rng = np.random.default_rng(0)
  img = _images(rng)
  s = img.shape[1]
  got = moments.shape_moments(img)
  for k in range(len(img)):
    m = cv2.moments((img[k].max(-1) > 0).astype(np.uint8), binaryImage=True)
    want = [m['m00'] / s**2, m['m10'] / m['m00'] / s, m['m01'] / m['m00'] / s,
            m['mu20'] / m['m00'] / s**2, m['mu11'] / m['m00'] / s**2, m['mu02'] / m['m00'] / s**2]
    np.testing.assert_allclose(got[k], want, rtol=1e-5, atol=1e-7)
  assert np.all(moments.shape_moments(np.zeros((2, 8, 8, 3), np.uint8)) == 0)


def test_ridge_recovers_a_force_of_the_deflection():
  """Force = k · (centroid x now − at the first frame): the ridge baseline finds it on held-out
  sequences, the median does not."""
  rng = np.random.default_rng(2)

  def sequence():
    t, s = 20, 32
    img = np.zeros((t, s, s, 3), np.uint8)
    x0 = rng.integers(4, 10)
    shift = np.cumsum(rng.integers(-1, 2, size=t)).clip(-3, 12)
    for k in range(t):
      img[k, 10:20, x0 + 3 + shift[k]:x0 + 8 + shift[k]] = 200
    cx = moments.shape_moments(img)[:, 1]
    fx = 2.0 * (cx - cx[0])
    return {'shape': img, 'angle': np.zeros(t, np.float32),
            'force': np.stack([fx, -0.5 * fx], 1).astype(np.float32)}

  train = [sequence() for _ in range(12)]
  test = [sequence() for _ in range(4)]
  fitted = baselines.Baselines.fit(train)
  y = np.concatenate([e['force'] for e in test])
  ridge = np.concatenate([fitted.predict(e)['ridge'] for e in test])
  median = np.concatenate([fitted.predict(e)['median'] for e in test])
  np.testing.assert_allclose(fitted.median, np.median(np.concatenate([e['force'] for e in train]), 0))
  mae_ridge, mae_median = np.abs(ridge - y).mean(), np.abs(median - y).mean()
  assert mae_ridge < 0.1 * mae_median


def test_ridge_links_reads_the_links_and_only_where_they_are():
  """Force = k · (a links entry now − at the first frame), the shape standing still: ridge_links
  finds it on held-out sequences and the plain ridge cannot; without 'links' there is no ridge_links."""
  rng = np.random.default_rng(3)

  def sequence(with_links=True):
    t = 25
    bend = np.cumsum(rng.normal(0, 0.01, size=t))
    reading = np.stack([bend, rng.normal(0, 0.01, t), np.full(t, 0.2), np.full(t, -0.3)], 1).astype(np.float32)
    fx = 3.0 * (bend - bend[0])
    e = {'shape': np.full((t, 16, 16, 3), 90, np.uint8), 'angle': np.zeros(t, np.float32),
         'force': np.stack([fx, -0.5 * fx], 1).astype(np.float32)}
    if with_links:
      e['links'] = reading
    return e

  train, test = [sequence() for _ in range(12)], [sequence() for _ in range(4)]
  fitted = baselines.Baselines.fit(train)
  y = np.concatenate([e['force'] for e in test])
  preds = [fitted.predict(e) for e in test]
  mae = {k: np.abs(np.concatenate([p[k] for p in preds]) - y).mean() for k in ('ridge', 'ridge_links')}
  assert mae['ridge_links'] < 0.1 * mae['ridge']
  plain = baselines.Baselines.fit([sequence(False) for _ in range(6)])
  assert set(plain.predict(sequence(False))) == {'median', 'ridge'}


def test_cross_validated_mae_finds_a_linear_force_and_not_noise():
  rng = np.random.default_rng(0)
  xs = [rng.normal(size=(30, 3)) for _ in range(8)]
  linear = [x @ np.array([[0.1, 0.0], [0.0, -0.2], [0.05, 0.05]]) for x in xs]
  noise = [rng.normal(scale=0.1, size=(30, 2)) for _ in xs]
  assert baselines.cross_validated_mae(xs, linear, 4) < 0.002
  assert baselines.cross_validated_mae(xs, noise, 4) > 0.06   # |N(0, 0.1)| has a mean of 0.08


def test_a_tip_angle_not_read_enters_at_the_training_mean():
  """Frames whose tip angle was not read (NaN) get finite baseline estimates: the angle enters at the
  training frames' mean, so a sequence with a failed frame predicts as if that frame read the mean."""
  rng = np.random.default_rng(5)
  examples = []
  for _ in range(6):
    t = 12
    angle = rng.uniform(-30, 30, t).astype(np.float32)
    examples.append({'shape': _images(rng, t), 'angle': angle, 'force': rng.normal(0, 0.05, (t, 2)).astype(np.float32)})
  fitted = baselines.Baselines.fit(examples)
  mean = float(np.mean(np.concatenate([e['angle'] for e in examples]).astype(np.float64)))
  assert abs(fitted.angle_fill_deg - mean) < 1e-9
  probe = dict(examples[0])
  probe['angle'] = probe['angle'].copy()
  probe['angle'][3] = np.nan
  filled = dict(examples[0])
  filled['angle'] = np.where(np.isnan(probe['angle']), mean, probe['angle'])
  got = fitted.predict(probe)
  assert np.isfinite(got['ridge']).all()
  np.testing.assert_allclose(got['ridge'], fitted.predict(filled)['ridge'], rtol=1e-6, atol=1e-9)
