"""Error metrics of the paper's evaluation (§IV, Tables IV–V), on NumPy arrays of per-frame forces.

Every function takes the valid frames only, flattened over sequences: `pred` and `target` are (N, 2)
float arrays of (Fx, Fz) in newtons. Axis names follow the rig: X tangential, Z normal.
"""

from __future__ import annotations

import numpy as np

AXES = ('x', 'z')


def box_stats(values: np.ndarray) -> dict[str, float]:
  """Box-plot statistics (Table V): mean, Q1, median, Q3, min, max, IQR of a 1-D array.

  Quartiles use NumPy's default linear interpolation (the same as matplotlib's boxplot).
  """
  v = np.asarray(values, np.float64).ravel()
  q1, med, q3 = np.percentile(v, [25.0, 50.0, 75.0])
  return {
      'mean': float(v.mean()), 'q1': float(q1), 'median': float(med), 'q3': float(q3),
      'min': float(v.min()), 'max': float(v.max()), 'iqr': float(q3 - q1),
  }


def error_metrics(pred: np.ndarray, target: np.ndarray) -> dict:
  """MAE (N), MSE (N²), RMSE (N) overall and per axis; MAE as % of the force range; |error| box stats.

  Args:
    pred: (N, 2) predicted force, N.
    target: (N, 2) measured force, N.

  Returns:
    {'mae', 'mse', 'rmse', 'mae_pct_range', 'num_frames', 'x': {...}, 'z': {...}, 'abs_error': box stats
    over both axes}; each axis dict holds mae, mse, rmse, range (max − min of the measured force, N),
    mae_pct_range (100 · MAE / range) and box stats of that axis' |error|. The overall
    `mae_pct_range` divides by the range over both axes together.
  """
  pred = np.asarray(pred, np.float64)
  target = np.asarray(target, np.float64)
  if pred.shape != target.shape or pred.ndim != 2 or pred.shape[1] != 2 or not len(pred):
    raise ValueError(f'need matching non-empty (N, 2) arrays, got {pred.shape} and {target.shape}')
  err = pred - target
  out: dict = {}
  for i, axis in enumerate(AXES):
    e = err[:, i]
    rng = float(target[:, i].max() - target[:, i].min())
    mae = float(np.mean(np.abs(e)))
    out[axis] = {
        'mae': mae, 'mse': float(np.mean(e ** 2)), 'rmse': float(np.sqrt(np.mean(e ** 2))),
        'range': rng, 'mae_pct_range': 100.0 * mae / rng if rng > 0 else float('nan'),
        'abs_error': box_stats(np.abs(e)),
    }
  mae = float(np.mean(np.abs(err)))
  mse = float(np.mean(err ** 2))
  rng = float(target.max() - target.min())
  out.update({
      'mae': mae, 'mse': mse, 'rmse': float(np.sqrt(mse)),
      'mae_pct_range': 100.0 * mae / rng if rng > 0 else float('nan'),
      'num_frames': int(len(err)), 'abs_error': box_stats(np.abs(err)),
  })
  return out


def mae(pred: np.ndarray, target: np.ndarray) -> float:
  """Mean absolute error over all frames and both axes, N."""
  return float(np.mean(np.abs(np.asarray(pred, np.float64) - np.asarray(target, np.float64))))
