"""Causal history of per-frame signals: how each one has changed within its sequence so far.

The catheter's deflection under load shows as the change of its shape relative to earlier in the
sequence (its unloaded shape at the start, its extremes so far), not in one frame's shape: per-frame
geometry alone explains almost none of Fx. So the classical baseline (`cforce.baselines`) and, with
`model.geometry_history`, the networks read each per-frame signal together with

  value    the signal itself,
  d1–d3    its differences to the frames 1, 2 and 3 steps back (the first frame stands in before the
           start),
  d_max    its difference to its running maximum,
  d_min    its difference to its running minimum,
  d_first  its difference to the sequence's first frame.

Frame t reads frames ≤ t only, so a streaming estimator can keep these with a few frames of state.
The same function runs on NumPy (float64, the baseline) and on JAX arrays (inside the jitted model).
"""

from __future__ import annotations

import jax
import numpy as np

NAMES = ('value', 'd1', 'd2', 'd3', 'd_max', 'd_min', 'd_first')
LAGS = (1, 2, 3)


def causal_history(x, xp=np):
  """(..., T, F) per-frame signals -> (..., T, 7F): [value, d1, d2, d3, d_max, d_min, d_first], each
  block F wide in the order of `NAMES`.

  Args:
    x: per-frame signals, time on axis -2 (leading axes, e.g. a batch, are kept).
    xp: `numpy` or `jax.numpy`, the array module to compute with (`jnp` inside jit).
  """
  x = xp.asarray(x)
  t = x.shape[-2]
  time_axis = x.ndim - 2
  first = x[..., :1, :]
  cols = [x]
  for lag in LAGS:
    past = xp.concatenate([xp.repeat(first, min(lag, t), axis=-2), x[..., :max(t - lag, 0), :]], axis=-2)
    cols.append(x - past)
  if xp is np:
    running_max = np.maximum.accumulate(x, axis=time_axis)
    running_min = np.minimum.accumulate(x, axis=time_axis)
  else:
    running_max = jax.lax.cummax(x, axis=time_axis)
    running_min = jax.lax.cummin(x, axis=time_axis)
  cols += [x - running_max, x - running_min, x - first]
  return xp.concatenate(cols, axis=-1)

