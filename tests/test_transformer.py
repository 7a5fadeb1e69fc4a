"""Transformer decoder against a NumPy decoder layer, causality, padding invariance, positional encoding."""

import math

import jax
import numpy as np
import pytest

from cforce.models import transformer

D = 7   # odd on purpose: the shape stream's model dimension is 2048 + 1 (the tip angle)


def _jit(fn, **kwargs):
  """jax.jit without LLVM optimisation: these tiny networks run a few times, so compiling dominates."""
  return jax.jit(fn, compiler_options={'xla_backend_optimization_level': 0}, **kwargs)


def _random_params(variables, seed):
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(lambda a: (0.5 * rng.normal(size=a.shape)).astype(np.float32), variables)


def _layer_norm(x, scale, bias, eps=1e-5):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * scale + bias


def _np_decoder(x, p, n):
  """One sequence (T, D) of which the first n are real; single head, causal, post-norm."""
  t = x.shape[0]
  pe = np.array([[math.sin(pos / 10000 ** (k / D)) if k % 2 == 0 else math.cos(pos / 10000 ** ((k - 1) / D))
                  for k in range(D)] for pos in range(t)])
  x = x + pe
  a = p['attention']
  q = x @ a['query']['kernel'][:, 0] + a['query']['bias'][0]
  k = x @ a['key']['kernel'][:, 0] + a['key']['bias'][0]
  v = x @ a['value']['kernel'][:, 0] + a['value']['bias'][0]
  out = np.zeros_like(x)
  for i in range(n):
    logits = q[i] @ k[:i + 1].T / math.sqrt(D)
    w = np.exp(logits - logits.max())
    w /= w.sum()
    out[i] = (w @ v[:i + 1]) @ a['out']['kernel'][0] + a['out']['bias']
  y = _layer_norm(x + out, p['attention_norm']['scale'], p['attention_norm']['bias'])
  f = np.maximum(y @ p['mlp_hidden']['kernel'] + p['mlp_hidden']['bias'], 0) @ p['mlp_out']['kernel']
  y = _layer_norm(y + f + p['mlp_out']['bias'], p['mlp_norm']['scale'], p['mlp_norm']['bias'])
  y[n:] = 0.0
  return y


@pytest.fixture(scope='module')
def setup():
  rng = np.random.default_rng(0)
  lengths = np.array([6, 4, 1])
  x = rng.normal(size=(3, 6, D)).astype(np.float32)
  mask = np.arange(6)[None] < lengths[:, None]
  model = transformer.TransformerDecoder(num_layers=1, num_heads=1, mlp_dim=2)
  variables = _random_params(jax.eval_shape(model.init, jax.random.key(0), x, mask), 1)
  return model, variables, x, mask, lengths, _jit(model.apply)


def test_matches_numpy_decoder(setup):
  model, variables, x, mask, lengths, apply = setup
  y = apply(variables, x, mask)
  assert y.shape == x.shape
  p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), variables['params']['layer_0'])
  assert p['mlp_hidden']['kernel'].shape == (D, 2)
  for b, n in enumerate(lengths):
    np.testing.assert_allclose(y[b], _np_decoder(x[b].astype(np.float64), p, n), atol=1e-4)


def test_causal_and_padding_invariant(setup):
  model, variables, x, mask, lengths, apply = setup
  y = apply(variables, x, mask)
  # Changing a later real frame leaves earlier outputs alone (causal).
  x2 = x.copy()
  x2[0, 4:] += 3.0
  y2 = apply(variables, x2, mask)
  np.testing.assert_allclose(y2[0, :4], y[0, :4], atol=1e-6)
  assert np.abs(y2[0, 4:] - y[0, 4:]).max() > 1e-3
  # Appending padded frames full of garbage changes nothing at real frames.
  garbage = np.random.default_rng(2).normal(size=(3, 5, D)).astype(np.float32) * 10
  x_long = np.concatenate([x, garbage], axis=1)
  mask_long = np.concatenate([mask, np.zeros((3, 5), bool)], axis=1)
  y_long = apply(variables, x_long, mask_long)
  np.testing.assert_allclose(y_long[:, :6], y, atol=1e-5)
  np.testing.assert_array_equal(y_long[:, 6:], 0.0)
  # Garbage inside the padding of the batch's shorter sequences does not leak either.
  x3 = x.copy()
  x3[~mask] = 100.0
  np.testing.assert_allclose(apply(variables, x3, mask), y, atol=1e-5)


def test_non_causal_sees_the_future(setup):
  _, variables, x, mask, _, _ = setup
  model = transformer.TransformerDecoder(causal=False)
  x2 = x.copy()
  x2[0, 5] += 3.0
  apply = _jit(model.apply)
  y, y2 = apply(variables, x, mask), apply(variables, x2, mask)
  assert np.abs(y2[0, 0] - y[0, 0]).max() > 1e-4
  # …but still not padded frames.
  x3 = x.copy()
  x3[1, 4:] = 50.0
  np.testing.assert_allclose(apply(variables, x3, mask)[1], y[1], atol=1e-5)


def test_sinusoidal_encoding_values():
  pe = transformer.sinusoidal_encoding(50, 6)
  assert pe.shape == (50, 6) and pe.dtype == np.float32
  np.testing.assert_allclose(pe[0], [0, 1, 0, 1, 0, 1], atol=1e-7)
  np.testing.assert_allclose(pe[3, :2], [math.sin(3), math.cos(3)], atol=1e-6)
  np.testing.assert_allclose(pe[7, 4:], [math.sin(7 / 10000 ** (4 / 6)), math.cos(7 / 10000 ** (4 / 6))], atol=1e-6)
  odd = transformer.sinusoidal_encoding(5, 5)
  np.testing.assert_allclose(odd[2, 4], math.sin(2 / 10000 ** (4 / 5)), atol=1e-6)


def test_dropout_needs_rng_and_changes_output(setup):
  _, _, x, mask, _, _ = setup
  model = transformer.TransformerDecoder(dropout=0.5)
  variables = _random_params(jax.eval_shape(model.init, jax.random.key(0), x, mask), 3)
  apply = _jit(model.apply, static_argnames='train')
  y_eval = apply(variables, x, mask, train=False)
  y_a = apply(variables, x, mask, train=True, rngs={'dropout': jax.random.key(1)})
  y_b = apply(variables, x, mask, train=True, rngs={'dropout': jax.random.key(2)})
  assert np.abs(y_a - y_b).max() > 1e-3 and np.abs(y_a - y_eval).max() > 1e-3
