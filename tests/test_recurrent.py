"""Recurrent stacks against a hand-unrolled NumPy loop of each cell, against Keras, and under padding."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.models import recurrent

SIZES = (5, 3)
D = 4


def _jit(fn, **kwargs):
  """jax.jit without LLVM optimisation: these tiny networks run a few times, so compiling dominates."""
  return jax.jit(fn, compiler_options={'xla_backend_optimization_level': 0}, **kwargs)


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


def _np_lstm(x, kernel, recurrent_kernel, bias):
  """One sequence (T, D) -> (h (T, H), final (c, h)); gates i, f, g, o."""
  n_h = recurrent_kernel.shape[0]
  c = np.zeros(n_h)
  h = np.zeros(n_h)
  hs = []
  for x_t in x:
    z = x_t @ kernel + h @ recurrent_kernel + bias
    i, f, g, o = z[:n_h], z[n_h:2 * n_h], z[2 * n_h:3 * n_h], z[3 * n_h:]
    c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
    h = _sigmoid(o) * np.tanh(c)
    hs.append(h)
  return np.array(hs).reshape(len(x), n_h), (c, h)


def _np_gru(x, kernel, bias, recurrent_kernel, recurrent_bias):
  """One sequence (T, D) -> (h (T, H), final h); gates z, r, n, reset applied after the matmul."""
  n_h = recurrent_kernel.shape[0]
  h = np.zeros(n_h)
  hs = []
  for x_t in x:
    a = x_t @ kernel + bias
    b = h @ recurrent_kernel + recurrent_bias
    z = _sigmoid(a[:n_h] + b[:n_h])
    r = _sigmoid(a[n_h:2 * n_h] + b[n_h:2 * n_h])
    n = np.tanh(a[2 * n_h:] + r * b[2 * n_h:])
    h = z * h + (1 - z) * n
    hs.append(h)
  return np.array(hs).reshape(len(x), n_h), h


def _random_params(variables, seed):
  """Every parameter (biases included) drawn at random so each term of the cell matters."""
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(lambda a: (0.5 * rng.normal(size=a.shape)).astype(np.float32), variables)


def _init(module, x, mask, seed):
  return _random_params(jax.eval_shape(module.init, jax.random.key(0), x, mask), seed)


def _np_stack(kind, params, x):
  """Hand-unrolled stack on one unpadded sequence: (outputs (T, H_last), final carry per layer)."""
  carries = []
  for i in range(len(SIZES)):
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params[f'layer_{i}'])
    if kind == 'lstm':
      x, carry = _np_lstm(x, p['input']['kernel'], p['recurrence']['recurrent_kernel'], p['input']['bias'])
    else:
      x, carry = _np_gru(x, p['input']['kernel'], p['input']['bias'], p['recurrence']['recurrent_kernel'],
                         p['recurrence']['recurrent_bias'])
    carries.append(carry)
  return x, carries


@pytest.fixture(scope='module')
def batch():
  rng = np.random.default_rng(0)
  lengths = np.array([6, 3, 1, 0])
  t = 6
  x = rng.normal(size=(len(lengths), t, D)).astype(np.float32)
  mask = np.arange(t)[None, :] < lengths[:, None]
  return x, mask, lengths


@pytest.mark.parametrize('kind', recurrent.KINDS)
def test_stack_matches_hand_unrolled_cells(kind, batch):
  x, mask, lengths = batch
  stack = recurrent.RecurrentStack(kind, SIZES)
  variables = _init(stack, x, mask, 1)
  y, carries = _jit(stack.apply)(variables, x, mask)
  assert y.shape == (len(lengths), x.shape[1], SIZES[-1])
  assert len(carries) == len(SIZES)
  for b, n in enumerate(lengths):
    want_y, want_carries = _np_stack(kind, variables['params'], x[b, :n].astype(np.float64))
    np.testing.assert_allclose(y[b, :n], want_y, atol=2e-5)
    np.testing.assert_array_equal(y[b, n:], 0.0)
    for layer, (got, want) in enumerate(zip(carries, want_carries)):
      if kind == 'lstm':
        for g, w in zip(got, want):   # (c, h)
          np.testing.assert_allclose(g[b], w, atol=2e-5, err_msg=f'layer {layer}')
      else:
        np.testing.assert_allclose(got[b], want, atol=2e-5, err_msg=f'layer {layer}')


@pytest.mark.parametrize('kind', recurrent.KINDS)
def test_padding_invariance(kind, batch):
  x, mask, _ = batch
  stack = recurrent.RecurrentStack(kind, SIZES)
  variables = _init(stack, x, mask, 2)
  apply = _jit(stack.apply)
  y, carries = apply(variables, x, mask)
  # Appended steps hold garbage, not zeros: only the mask may keep them out.
  extra = np.random.default_rng(1).normal(size=(x.shape[0], 4, D)).astype(np.float32) * 10
  x_long = np.concatenate([x, extra], axis=1)
  mask_long = np.concatenate([mask, np.zeros((x.shape[0], 4), bool)], axis=1)
  y_long, carries_long = apply(variables, x_long, mask_long)
  np.testing.assert_allclose(y_long[:, :x.shape[1]], y, atol=1e-6)
  np.testing.assert_array_equal(y_long[:, x.shape[1]:], 0.0)
  for a, b in zip(jax.tree_util.tree_leaves(carries), jax.tree_util.tree_leaves(carries_long)):
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_parameter_names_and_shapes():
  x = np.zeros((2, 3, D), np.float32)
  mask = np.ones((2, 3), bool)
  lstm = jax.tree_util.tree_map(jnp.shape, jax.eval_shape(recurrent.RecurrentStack('lstm', (5, 3)).init,
                                                           jax.random.key(0), x, mask)['params'])
  assert lstm == {
      'layer_0': {'input': {'kernel': (D, 20), 'bias': (20,)}, 'recurrence': {'recurrent_kernel': (5, 20)}},
      'layer_1': {'input': {'kernel': (5, 12), 'bias': (12,)}, 'recurrence': {'recurrent_kernel': (3, 12)}},
  }
  # Keras' unit_forget_bias: the forget-gate quarter of the bias starts at 1.
  bias = _jit(recurrent.LSTMLayer(5).init)(jax.random.key(0), x, mask)['params']['input']['bias']
  np.testing.assert_array_equal(bias, np.repeat([0.0, 1.0, 0.0, 0.0], 5))
  gru = jax.eval_shape(recurrent.RecurrentStack('gru', (5,)).init, jax.random.key(0), x, mask)['params']
  assert jax.tree_util.tree_map(jnp.shape, gru) == {
      'layer_0': {'input': {'kernel': (D, 15), 'bias': (15,)},
                  'recurrence': {'recurrent_kernel': (5, 15), 'recurrent_bias': (15,)}}}


def test_unknown_kind_raises():
  with pytest.raises(ValueError, match='kind'):
    recurrent.RecurrentStack('rnn', (3,)).init(jax.random.key(0), np.zeros((1, 2, D)), np.ones((1, 2), bool))


@pytest.mark.filterwarnings('ignore:Layer .* does not support masking')
@pytest.mark.parametrize('kind', recurrent.KINDS)
def test_matches_keras_layer(kind, batch):
  """Keras LSTM / GRU (reset_after) with the same weights and mask: an independent implementation."""
  os.environ.setdefault('KERAS_BACKEND', 'jax')
  keras = pytest.importorskip('keras')
  if keras.backend.backend() != 'jax':
    pytest.skip('needs the Keras JAX backend')
  x, mask, lengths = batch
  layer = recurrent.LSTMLayer(SIZES[0]) if kind == 'lstm' else recurrent.GRULayer(SIZES[0])
  variables = _init(layer, x, mask, 3)
  p = variables['params']
  carry, y = _jit(layer.apply)(variables, x, mask)
  if kind == 'lstm':
    ref = keras.layers.LSTM(SIZES[0], return_sequences=True, return_state=True)
    ref.build((None, None, D))
    ref.set_weights([np.asarray(p['input']['kernel']), np.asarray(p['recurrence']['recurrent_kernel']),
                     np.asarray(p['input']['bias'])])
    want_y, want_h, want_c = ref(x, mask=mask)
    got_c, got_h = carry
    np.testing.assert_allclose(got_c, want_c, atol=2e-5)
  else:
    ref = keras.layers.GRU(SIZES[0], return_sequences=True, return_state=True, reset_after=True)
    ref.build((None, None, D))
    ref.set_weights([np.asarray(p['input']['kernel']), np.asarray(p['recurrence']['recurrent_kernel']),
                     np.stack([np.asarray(p['input']['bias']), np.asarray(p['recurrence']['recurrent_bias'])])])
    want_y, want_h = ref(x, mask=mask)
    got_h = carry
  np.testing.assert_allclose(got_h, want_h, atol=2e-5)
  for b, n in enumerate(lengths):
    np.testing.assert_allclose(y[b, :n], np.asarray(want_y)[b, :n], atol=2e-5)
