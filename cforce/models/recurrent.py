"""Mask-aware LSTM and GRU stacks for right-padded variable-length sequences.

Each layer projects its whole input sequence once (one large matmul over B·T, far cheaper than T small
ones), then `nn.scan` runs only the recurrent part step by step. Where the mask is False (past a
sequence's end) the carry is not updated and the output is zero, so padded steps can never change what
the network computes at real steps, nor the final carry.

Weight layout and gate order follow Keras (`kernel` (D, G·H), `recurrent_kernel` (H, G·H), LSTM gates
i, f, g, o; GRU gates z, r, n with `reset_after=True` and a (2, 3H) bias), so Keras weights can be
loaded by a plain copy and Keras is an independent reference in the tests. Initialisers also follow
Keras: Glorot-uniform input kernel, orthogonal recurrent kernel, zero bias with the LSTM forget-gate
bias at 1.

Streaming (`streaming=True`, for `cforce.stream`): each layer starts from the carry held in the
`carry` variable collection (zeros after `init`) and, when applied with `mutable=['carry']`, leaves
its final carry there, so a sequence fed one step at a time computes exactly what the whole sequence
fed at once computes.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array
# LSTM carry is (c, h); GRU carry is h.
Carry = Any

KINDS = ('lstm', 'gru')


def _lstm_bias_init(key, shape, dtype=jnp.float32):
  """Zero bias except the forget gate (second quarter) at 1, as Keras' `unit_forget_bias`."""
  del key
  h = shape[0] // 4
  return jnp.zeros(shape, dtype).at[h:2 * h].set(1.0)


def _where(mask: Array, new: Array, old: Array) -> Array:
  """Selects `new` where mask (B,) is True, else `old`; arrays are (B, H)."""
  return jnp.where(mask[:, None], new, old)


class _LSTMStep(nn.Module):
  """One LSTM step on a pre-projected input; scanned over time by `LSTMLayer`."""

  features: int

  @nn.compact
  def __call__(self, carry: tuple[Array, Array], inputs: tuple[Array, Array]):
    """carry (c, h) each (B, H); inputs (x·W + b (B, 4H), mask (B,) bool).

    Returns the new carry and the per-step output (h (B, H), c (B, H)), both zero where masked.
    """
    zx, m = inputs
    c, h = carry
    kernel = self.param('recurrent_kernel', nn.initializers.orthogonal(), (self.features, 4 * self.features))
    z = zx + h @ kernel
    i, f, g, o = jnp.split(z, 4, axis=-1)
    new_c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    new_h = jax.nn.sigmoid(o) * jnp.tanh(new_c)
    c, h = _where(m, new_c, c), _where(m, new_h, h)
    zero = jnp.zeros_like(h)
    return (c, h), (_where(m, h, zero), _where(m, c, zero))


class _GRUStep(nn.Module):
  """One GRU step (Keras `reset_after=True`) on a pre-projected input; scanned by `GRULayer`."""

  features: int

  @nn.compact
  def __call__(self, h: Array, inputs: tuple[Array, Array]):
    """h (B, H); inputs (x·W + b_input (B, 3H), mask (B,) bool). Returns (new h, output h zero where masked)."""
    zx, m = inputs
    n_h = self.features
    kernel = self.param('recurrent_kernel', nn.initializers.orthogonal(), (n_h, 3 * n_h))
    bias = self.param('recurrent_bias', nn.initializers.zeros_init(), (3 * n_h,))
    zh = h @ kernel + bias
    xz, xr, xn = jnp.split(zx, 3, axis=-1)
    hz, hr, hn = jnp.split(zh, 3, axis=-1)
    z = jax.nn.sigmoid(xz + hz)
    r = jax.nn.sigmoid(xr + hr)
    n = jnp.tanh(xn + r * hn)
    new_h = z * h + (1.0 - z) * n
    h = _where(m, new_h, h)
    return h, _where(m, h, jnp.zeros_like(h))


def _carried(module: nn.Module, names: Sequence[str], initial: tuple[Array, ...]):
  """The streaming carry variables `names` of `module` (initialised to `initial`)."""
  return tuple(module.variable('carry', n, lambda v=v: v) for n, v in zip(names, initial))


def _scan(step_cls: type[nn.Module]):
  return nn.scan(step_cls, variable_broadcast='params', split_rngs={'params': False}, in_axes=1, out_axes=1)


class LSTMLayer(nn.Module):
  """One LSTM layer over a batch of right-padded sequences.

  Attributes:
    features: hidden size H.
    return_cells: also return the per-step cell state c_t (the Memory Fusion Network reads it).
  """

  features: int
  return_cells: bool = False
  streaming: bool = False

  @nn.compact
  def __call__(self, x: Array, mask: Array):
    """x (B, T, D) float32, mask (B, T) bool (True at real steps).

    Returns (final carry (c, h) each (B, H), h (B, T, H)) or, with `return_cells`,
    (final carry, h (B, T, H), c (B, T, H)). Outputs are zero at padded steps; the final carry is the
    state at each sequence's last real step (zero for an empty sequence).
    """
    zx = nn.Dense(4 * self.features, kernel_init=nn.initializers.glorot_uniform(), bias_init=_lstm_bias_init,
                  name='input')(x)
    zeros = jnp.zeros(x.shape[:1] + (self.features,), zx.dtype)
    initial = (zeros, zeros)
    if self.streaming:
      held = _carried(self, ('c', 'h'), initial)
      initial = tuple(v.value for v in held)
    carry, (h, c) = _scan(_LSTMStep)(self.features, name='recurrence')(initial, (zx, mask))
    if self.streaming and not self.is_initializing():
      for v, value in zip(held, carry):
        v.value = value
    if self.return_cells:
      return carry, h, c
    return carry, h


class GRULayer(nn.Module):
  """One GRU layer over a batch of right-padded sequences.

  Attributes:
    features: hidden size H.
  """

  features: int
  streaming: bool = False

  @nn.compact
  def __call__(self, x: Array, mask: Array):
    """x (B, T, D) float32, mask (B, T) bool. Returns (final h (B, H), h (B, T, H) zero at padded steps)."""
    zx = nn.Dense(3 * self.features, kernel_init=nn.initializers.glorot_uniform(), name='input')(x)
    initial = jnp.zeros(x.shape[:1] + (self.features,), zx.dtype)
    if self.streaming:
      (held,) = _carried(self, ('h',), (initial,))
      initial = held.value
    final, h = _scan(_GRUStep)(self.features, name='recurrence')(initial, (zx, mask))
    if self.streaming and not self.is_initializing():
      held.value = final
    return final, h


class RecurrentStack(nn.Module):
  """A stack of LSTM or GRU layers, `layer_0` … `layer_{L-1}`, each feeding the next.

  Attributes:
    kind: 'lstm' or 'gru'.
    features: hidden size of each layer, bottom first, e.g. (512, 256, 64).
  """

  kind: str
  features: Sequence[int]
  streaming: bool = False

  @nn.compact
  def __call__(self, x: Array, mask: Array) -> tuple[Array, tuple[Carry, ...]]:
    """x (B, T, D) float32, mask (B, T) bool.

    Returns (outputs (B, T, H_last) zero at padded steps, final carry of every layer, bottom first:
    (c, h) per LSTM layer, h per GRU layer).
    """
    if self.kind not in KINDS:
      raise ValueError(f'kind must be one of {KINDS}, got {self.kind!r}')
    layer_cls = LSTMLayer if self.kind == 'lstm' else GRULayer
    carries = []
    for i, n_h in enumerate(self.features):
      carry, x = layer_cls(n_h, streaming=self.streaming, name=f'layer_{i}')(x, mask)
      carries.append(carry)
    return x, tuple(carries)
