"""cforce.metrics against direct formulas."""

import numpy as np

from cforce import metrics


def test_error_metrics_by_hand():
  target = np.array([[0.0, -0.2], [0.1, 0.0], [0.2, 0.2], [0.3, 0.4]])
  pred = np.array([[0.1, -0.2], [0.1, 0.1], [0.0, 0.2], [0.3, 0.0]])
  m = metrics.error_metrics(pred, target)
  ex = np.array([0.1, 0.0, -0.2, 0.0])
  ez = np.array([0.0, 0.1, 0.0, -0.4])
  assert np.isclose(m['x']['mae'], 0.075) and np.isclose(m['z']['mae'], 0.125)
  assert np.isclose(m['x']['mse'], np.mean(ex ** 2)) and np.isclose(m['z']['rmse'], np.sqrt(np.mean(ez ** 2)))
  assert np.isclose(m['mae'], 0.1) and np.isclose(m['mse'], (0.01 + 0.04 + 0.01 + 0.16) / 8)
  assert np.isclose(m['x']['range'], 0.3) and np.isclose(m['x']['mae_pct_range'], 25.0)
  assert np.isclose(m['mae_pct_range'], 100 * 0.1 / 0.6)
  b = m['abs_error']
  # |errors| sorted: 0,0,0,0,.1,.1,.2,.4 -> linear-interpolated quartiles
  assert np.isclose(b['median'], 0.05) and np.isclose(b['q1'], 0.0) and np.isclose(b['q3'], 0.125)
  assert np.isclose(b['iqr'], 0.125) and np.isclose(b['max'], 0.4) and np.isclose(b['min'], 0.0)
  assert np.isclose(b['mean'], 0.1) and m['num_frames'] == 4
