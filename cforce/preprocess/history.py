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



def initial_state(batch: int, num_features: int) -> dict[str, jax.Array]:
  """The state of `step` before a sequence's first frame, for (batch, num_features) signals."""
  zeros = jax.numpy.zeros((batch, num_features), jax.numpy.float32)
  return {'first': zeros, 'past': jax.numpy.zeros((batch, len(LAGS), num_features), jax.numpy.float32),
          'max': zeros, 'min': zeros, 'seen': jax.numpy.zeros((batch,), jax.numpy.bool_)}


def step(state: dict[str, jax.Array], x: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
  """One frame of `causal_history`: (state, x (B, F)) -> (new state, (B, 7F)), equal to row t of
  `causal_history` of the whole sequence when fed its frames 0…t in order (state from `initial_state`).
  """
  jnp = jax.numpy
  seen = state['seen'][:, None]
  first = jnp.where(seen, state['first'], x)
  past = jnp.where(seen[..., None], state['past'], x[:, None, :])  # the first frame stands in
  running_max = jnp.where(seen, jnp.maximum(state['max'], x), x)
  running_min = jnp.where(seen, jnp.minimum(state['min'], x), x)
  cols = [x] + [x - past[:, k] for k in range(len(LAGS))] + [x - running_max, x - running_min, x - first]
  new_past = jnp.concatenate([x[:, None, :], past[:, :-1]], axis=1)
  new = {'first': first, 'past': new_past, 'max': running_max, 'min': running_min,
         'seen': jnp.ones_like(state['seen'])}
  return new, jnp.concatenate(cols, axis=-1)
