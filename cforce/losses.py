"""The training loss of the paper (§III-G): MAE (or MSE) plus α times the mean squared log error.

  l(y, ŷ) = mean |y − ŷ|  (or mean (y − ŷ)²)  +  α · mean (log(y + β) − log(ŷ + β))²

over every valid frame and both force axes (X, Z). Forces are in newtons; the measured forces of the rig
go down to about −0.25 N, so β = 2.75 keeps y + β well above zero. A prediction, however, can be anything
(and a sweep may use a smaller β), so both arguments of the log are clamped at `log_floor` (1e-3 N):
the term stays finite, and below the floor its gradient is zero while the MAE/MSE term keeps pulling the
prediction back.

Padded steps (mask False) contribute nothing; the mean is over valid frames × 2 axes.
"""

from __future__ import annotations

import jax.numpy as jnp

LOG_FLOOR = 1e-3
KINDS = ('mae', 'mse')


def masked_mean(x: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
  """Mean of x (B, T, C) over steps where mask (B, T) bool is True (and all C); 0 when nothing is valid."""
  w = mask.astype(x.dtype)[..., None]
  count = jnp.sum(w) * x.shape[-1]
  return jnp.sum(x * w) / jnp.maximum(count, 1.0)


def force_loss(pred: jnp.ndarray,
               target: jnp.ndarray,
               mask: jnp.ndarray,
               *,
               kind: str = 'mae',
               alpha: float | jnp.ndarray = 10.0,
               beta: float | jnp.ndarray = 2.75,
               log_floor: float = LOG_FLOOR) -> jnp.ndarray:
  """The paper's MAE+MSLE (or MSE+MSLE) loss.

  Args:
    pred: (B, T, 2) float32 predicted force, N.
    target: (B, T, 2) float32 measured force, N.
    mask: (B, T) bool, True at real (not padded) steps.
    kind: 'mae' or 'mse' — the base term.
    alpha: weight of the squared-log term (0 turns it off); a Python float or a traced scalar (sweeps
      vmap over it).
    beta: shift inside the logs, N; float or traced scalar.
    log_floor: lower clamp of y + β and ŷ + β, N.

  Returns:
    Scalar float32 loss.
  """
  if kind not in KINDS:
    raise ValueError(f'loss kind {kind!r} is not one of {KINDS}')
  diff = pred - target
  base = jnp.abs(diff) if kind == 'mae' else jnp.square(diff)
  log_y = jnp.log(jnp.maximum(target + beta, log_floor))
  log_p = jnp.log(jnp.maximum(pred + beta, log_floor))
  msle = jnp.square(log_y - log_p)
  return masked_mean(base, mask) + alpha * masked_mean(msle, mask)
