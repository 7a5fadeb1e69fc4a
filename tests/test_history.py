"""cforce.preprocess.history: causal, the documented columns, and the same on NumPy and in jitted JAX."""

import jax
import jax.numpy as jnp
import numpy as np

from cforce.preprocess import history


def test_history_reads_only_the_past_and_has_the_documented_columns():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(12, 3))
  h = history.causal_history(x)
  assert h.shape == (12, 21)
  y = x.copy()
  y[7:] += 100.0  # change the future of frame 6
  np.testing.assert_array_equal(history.causal_history(y)[:7], h[:7])
  np.testing.assert_array_equal(h[:, 0:3], x)                    # value
  np.testing.assert_allclose(h[5, 3:6], x[5] - x[4])              # d1
  np.testing.assert_allclose(h[5, 9:12], x[5] - x[2])             # d3
  np.testing.assert_allclose(h[1, 9:12], x[1] - x[0])             # d3 before the start: the first frame
  np.testing.assert_allclose(h[5, 12:15], x[5] - x[:6].max(0))    # d_max
  np.testing.assert_allclose(h[5, 15:18], x[5] - x[:6].min(0))    # d_min
  np.testing.assert_allclose(h[5, 18:21], x[5] - x[0])            # d_first
  assert history.causal_history(x[:2]).shape == (2, 21)           # shorter than the longest lag


def test_jax_batched_equals_numpy_per_sequence():
  rng = np.random.default_rng(2)
  x = rng.normal(size=(3, 9, 4)).astype(np.float32)
  got = np.asarray(jax.jit(lambda a: history.causal_history(a, jnp))(x))
  want = np.stack([history.causal_history(s) for s in x])
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_step_by_step_equals_the_whole_sequence():
  rng = np.random.default_rng(3)
  x = rng.normal(size=(2, 8, 3)).astype(np.float32)
  want = history.causal_history(x.astype(np.float64))
  state = history.initial_state(2, 3)
  step = jax.jit(history.step)
  for t in range(8):
    state, row = step(state, jnp.asarray(x[:, t]))
    np.testing.assert_allclose(np.asarray(row), want[:, t], rtol=1e-5, atol=1e-6)
