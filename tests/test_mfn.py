"""Memory Fusion Network against a step-by-step NumPy implementation of its equations, and under padding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.models import mfn

LAYERS = ((4, 3), (2,))   # stream 0: a lower LSTM layer under the fused one; stream 1: the fused one only
DIMS = (5, 6)
T = 5


def _jit(fn, **kwargs):
  """jax.jit without LLVM optimisation: these tiny networks run a few times, so compiling dominates."""
  return jax.jit(fn, compiler_options={'xla_backend_optimization_level': 0}, **kwargs)


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


def _relu(x):
  return np.maximum(x, 0.0)


def _softmax(x):
  e = np.exp(x - x.max())
  return e / e.sum()


def _lstm_step(p, x, h, c):
  """Keras-layout LSTM cell, gates i, f, g, o."""
  n = h.shape[0]
  z = x @ p['input']['kernel'] + p['input']['bias'] + h @ p['recurrence']['recurrent_kernel']
  c = _sigmoid(z[n:2 * n]) * c + _sigmoid(z[:n]) * np.tanh(z[2 * n:3 * n])
  return _sigmoid(z[3 * n:]) * np.tanh(c), c


def _mlp(p, x):
  return _relu(x @ p['hidden']['kernel'] + p['hidden']['bias']) @ p['out']['kernel'] + p['out']['bias']


def _np_mfn(params, xs, gates_see_memory):
  """One unpadded sequence: xs[i] (T_i, D_i). Walks the MFN a step at a time as its reference code does.

  Returns (per-step [h of every stream, u] (T, ·), final [h, u]).
  """
  n_t = xs[0].shape[0]
  # state[i][l] = (h, c) of layer l of stream i.
  state = [[(np.zeros(n), np.zeros(n)) for n in sizes] for sizes in LAYERS]
  u = np.zeros(params['proposal']['out']['bias'].shape[0])
  outs = []
  for t in range(n_t):
    c_prev = np.concatenate([s[-1][1] for s in state])
    for i, sizes in enumerate(LAYERS):
      inp = xs[i][t]
      for l in range(len(sizes)):
        p = params[f'lstm_{i}'] if l == len(sizes) - 1 else params[f'lower_{i}'][f'layer_{l}']
        h, c = _lstm_step(p, inp, *state[i][l])
        state[i][l] = (h, c)
        inp = h
    c_new = np.concatenate([s[-1][1] for s in state])
    c_star = np.concatenate([c_prev, c_new])
    a = _softmax(_mlp(params['dman'], c_star))
    c_hat = a * c_star
    u_tilde = np.tanh(_mlp(params['proposal'], c_hat))
    gate_in = np.concatenate([c_hat, u]) if gates_see_memory else c_hat
    g1 = _sigmoid(_mlp(params['memory']['gamma1'], gate_in))
    g2 = _sigmoid(_mlp(params['memory']['gamma2'], gate_in))
    u = g1 * u + g2 * u_tilde
    outs.append(np.concatenate([s[-1][0] for s in state] + [u]))
  final = np.concatenate([s[-1][0] for s in state] + [u])
  return np.array(outs).reshape(n_t, -1), final


def _batch():
  rng = np.random.default_rng(0)
  lengths = np.array([T, 3, 1])
  xs = [rng.normal(size=(3, T, d)).astype(np.float32) for d in DIMS]
  mask = np.arange(T)[None] < lengths[:, None]
  return xs, mask, lengths


def _init(model, xs, mask, seed):
  variables = jax.eval_shape(model.init, jax.random.key(0), xs, mask)
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(lambda a: (0.5 * rng.normal(size=a.shape)).astype(np.float32), variables)


@pytest.mark.parametrize('gates_see_memory', [True, False])
def test_matches_numpy_equations(gates_see_memory):
  xs, mask, lengths = _batch()
  model = mfn.MFN(LAYERS, d_attention=7, d_mem=4, hidden=5, gates_see_memory=gates_see_memory)
  variables = _init(model, xs, mask, seed=1)
  per_step, final = _jit(model.apply)(variables, xs, mask)
  width = sum(s[-1] for s in LAYERS) + 4
  assert per_step.shape == (3, T, width) and final.shape == (3, width)
  p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), variables['params'])
  for b, n in enumerate(lengths):
    want_steps, want_final = _np_mfn(p, [x[b, :n].astype(np.float64) for x in xs], gates_see_memory)
    np.testing.assert_allclose(per_step[b, :n], want_steps, atol=2e-5)
    np.testing.assert_array_equal(per_step[b, n:], 0.0)
    np.testing.assert_allclose(final[b], want_final, atol=2e-5)
  # The memory moved away from its zero start, so the gates' u_{t-1} term was exercised.
  assert np.abs(per_step[0, 1:, -4:]).min() > 1e-4


def test_parameter_tree():
  xs, mask, _ = _batch()
  shapes = jax.tree_util.tree_map(jnp.shape, jax.eval_shape(mfn.MFN(LAYERS).init, jax.random.key(0), xs, mask))
  p = shapes['params']
  assert set(p) == {'lower_0', 'lstm_0', 'lstm_1', 'dman', 'proposal', 'memory'}
  c_star = 2 * (3 + 2)
  assert p['lower_0']['layer_0']['input']['kernel'] == (DIMS[0], 16)
  assert p['lstm_0']['input']['kernel'] == (4, 12) and p['lstm_1']['input']['kernel'] == (DIMS[1], 8)
  assert p['dman']['hidden']['kernel'] == (c_star, 128) and p['dman']['out']['kernel'] == (128, c_star)
  assert p['proposal']['hidden']['kernel'] == (c_star, 32) and p['proposal']['out']['kernel'] == (32, 32)
  for gate in ('gamma1', 'gamma2'):
    assert p['memory'][gate]['hidden']['kernel'] == (c_star + 32, 32)
    assert p['memory'][gate]['out']['kernel'] == (32, 32)
  no_mem = jax.eval_shape(mfn.MFN(LAYERS, gates_see_memory=False).init, jax.random.key(0), xs, mask)
  assert no_mem['params']['memory']['gamma1']['hidden']['kernel'].shape == (c_star, 32)


def test_padding_invariance_and_dropout():
  xs, mask, _ = _batch()
  model = mfn.MFN(LAYERS, dropout=0.3)
  variables = _init(model, xs, mask, seed=2)
  apply = _jit(model.apply, static_argnames='train')
  per_step, final = apply(variables, xs, mask)
  rng = np.random.default_rng(3)
  xs_long = [np.concatenate([x, 10 * rng.normal(size=(3, 4, x.shape[-1])).astype(np.float32)], axis=1) for x in xs]
  mask_long = np.concatenate([mask, np.zeros((3, 4), bool)], axis=1)
  per_step_long, final_long = apply(variables, xs_long, mask_long)
  np.testing.assert_allclose(per_step_long[:, :T], per_step, atol=1e-5)
  np.testing.assert_array_equal(per_step_long[:, T:], 0.0)
  np.testing.assert_allclose(final_long, final, atol=1e-5)
  # Dropout acts only in training and only with an rng.
  train_a, _ = apply(variables, xs, mask, train=True, rngs={'dropout': jax.random.key(0)})
  train_b, _ = apply(variables, xs, mask, train=True, rngs={'dropout': jax.random.key(1)})
  assert np.abs(train_a - train_b).max() > 1e-4
  np.testing.assert_array_equal(np.asarray(train_a)[~mask], 0.0)


def test_stream_count_checked():
  xs, mask, _ = _batch()
  with pytest.raises(ValueError, match='streams'):
    jax.eval_shape(mfn.MFN(LAYERS).init, jax.random.key(0), xs[:1], mask)
