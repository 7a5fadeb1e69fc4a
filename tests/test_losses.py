"""cforce.losses against hand computation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce import losses


def test_mae_msle_matches_hand_computation():
  # One sequence of 3 steps, the last one padded: only the first two count (2 steps x 2 axes).
  pred = jnp.array([[[0.1, -0.2], [0.0, 0.3], [9.0, 9.0]]])
  target = jnp.array([[[0.0, -0.1], [0.2, 0.1], [0.0, 0.0]]])
  mask = jnp.array([[True, True, False]])
  pairs = [(0.1, 0.0), (-0.2, -0.1), (0.0, 0.2), (0.3, 0.1)]
  mae = sum(abs(p - t) for p, t in pairs) / 4
  msle = sum((math.log(t + 2.75) - math.log(p + 2.75)) ** 2 for p, t in pairs) / 4
  got = losses.force_loss(pred, target, mask, kind='mae', alpha=10.0, beta=2.75)
  np.testing.assert_allclose(float(got), mae + 10.0 * msle, rtol=1e-6)
  mse = sum((p - t) ** 2 for p, t in pairs) / 4
  got = losses.force_loss(pred, target, mask, kind='mse', alpha=0.5, beta=1.5)
  msle15 = sum((math.log(t + 1.5) - math.log(p + 1.5)) ** 2 for p, t in pairs) / 4
  np.testing.assert_allclose(float(got), mse + 0.5 * msle15, rtol=1e-6)


def test_alpha_zero_is_plain_mae_and_padding_is_ignored():
  rng = np.random.default_rng(0)
  pred = rng.normal(size=(2, 5, 2)).astype(np.float32) * 0.1
  target = rng.normal(size=(2, 5, 2)).astype(np.float32) * 0.1
  mask = np.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], bool)
  want = np.abs(pred - target)[mask].mean()
  np.testing.assert_allclose(float(losses.force_loss(pred, target, mask, alpha=0.0)), want, rtol=1e-6)
  pred2 = pred.copy()
  pred2[0, 3:] = 1e6  # garbage at padded steps changes nothing
  assert float(losses.force_loss(pred2, target, mask)) == pytest.approx(
      float(losses.force_loss(pred, target, mask)), rel=1e-6)


def test_log_domain_is_guarded():
  # A prediction far below -beta would make log(pred + beta) undefined: the clamp keeps the loss and
  # its gradient finite, and the MAE term still pulls the prediction up.
  pred = jnp.array([[[-5.0, 0.0]]])
  target = jnp.array([[[0.0, 0.0]]])
  mask = jnp.array([[True]])
  val, grad = jax.value_and_grad(lambda p: losses.force_loss(p, target, mask, beta=1.5))(pred)
  want = 2.5 + 10.0 * (math.log(1.5) - math.log(losses.LOG_FLOOR)) ** 2 / 2
  np.testing.assert_allclose(float(val), want, rtol=1e-5)
  assert np.all(np.isfinite(grad)) and float(grad[0, 0, 0]) < 0


def test_traced_alpha_beta_vmap():
  pred = jnp.full((1, 2, 2), 0.1)
  target = jnp.zeros((1, 2, 2))
  mask = jnp.ones((1, 2), bool)
  alphas, betas = jnp.array([0.0, 1.0]), jnp.array([2.75, 5.0])
  got = jax.vmap(lambda a, b: losses.force_loss(pred, target, mask, alpha=a, beta=b))(alphas, betas)
  want = [0.1, 0.1 + (math.log(5.0) - math.log(5.1)) ** 2]
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
