"""Memory Fusion Network (Zadeh et al., AAAI 2018) for N modalities over right-padded sequences.

Each modality has its own LSTM stack, fed only its own stream. The paper's streams are stacks (shape
512-256-64, flow 256-64, Table III); the MFN sits on the last layer of each stack: lower layers are plain
`RecurrentStack`s, and the cell states c_t of the last LSTM layer of every stream feed the delta-memory
attention network (DMAN). With zero initial states, at every real step t:

  c*  = [c_{t-1} of all streams, c_t of all streams]             (2·ΣH,)
  a   = softmax(W2·drop(relu(W1·c*)))       over the features    W1: 2ΣH -> d_attention, W2: -> 2ΣH
  ĉ   = a ⊙ c*
  ũ   = tanh(V2·drop(relu(V1·ĉ)))                                V1: -> hidden, V2: -> d_mem
  γ1  = σ(G12·drop(relu(G11·[ĉ, u_{t-1}])))                     retain gate, G11: -> hidden, G12: -> d_mem
  γ2  = σ(G22·drop(relu(G21·[ĉ, u_{t-1}])))                     update gate
  u_t = γ1 ⊙ u_{t-1} + γ2 ⊙ ũ

(`gates_see_memory=False` feeds the gates ĉ alone, as the MFN paper's equations; its reference code feeds
[ĉ, u_{t-1}].) Every linear map has a bias. Past a sequence's end nothing updates.

The streams' LSTMs do not read the memory, so they run first over the whole sequence; DMAN and the
proposal depend only on cell states and run over all steps at once; only the gated memory is scanned.

Streaming (`streaming=True`): the LSTMs' carries, the last cell states c_{t-1} and the memory u live in
the `carry` collection (see `cforce.models.recurrent`), so steps fed one at a time (every step real)
compute what the whole sequence computes.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from cforce.models import recurrent

Array = jax.Array


class _MLP(nn.Module):
  """Dense(hidden) -> relu -> dropout -> Dense(out): one MFN sub-network (`hidden`, `out` submodules)."""

  hidden: int
  out: int
  dropout: float
  deterministic: bool

  @nn.compact
  def __call__(self, x: Array) -> Array:
    y = nn.relu(nn.Dense(self.hidden, name='hidden')(x))
    y = nn.Dropout(self.dropout, deterministic=self.deterministic)(y)
    return nn.Dense(self.out, name='out')(y)


class _GatedMemoryStep(nn.Module):
  """u_t = γ1 ⊙ u_{t-1} + γ2 ⊙ ũ_t, held where the step is padding; scanned over time by `MFN`."""

  hidden: int
  d_mem: int
  dropout: float
  gates_see_memory: bool
  deterministic: bool

  @nn.compact
  def __call__(self, u: Array, inputs: tuple[Array, Array, Array]):
    """u (B, d_mem); inputs (ĉ (B, 2ΣH), ũ (B, d_mem), mask (B,) bool). Returns (u_t, u_t)."""
    c_hat, u_tilde, m = inputs
    gate_in = jnp.concatenate([c_hat, u], axis=-1) if self.gates_see_memory else c_hat
    gamma1 = jax.nn.sigmoid(_MLP(self.hidden, self.d_mem, self.dropout, self.deterministic, name='gamma1')(gate_in))
    gamma2 = jax.nn.sigmoid(_MLP(self.hidden, self.d_mem, self.dropout, self.deterministic, name='gamma2')(gate_in))
    u = jnp.where(m[:, None], gamma1 * u + gamma2 * u_tilde, u)
    return u, u


class MFN(nn.Module):
  """Memory Fusion Network over N streams (see module docstring).

  Submodules: `lower_{i}` (layers below the last of stream i, if any), `lstm_{i}` (last layer of stream i),
  `dman`, `proposal`, `memory` (with `gamma1`, `gamma2`), each MLP with `hidden` and `out` Dense layers.

  Attributes:
    layers: LSTM sizes of every stream, bottom first, e.g. ((512, 256, 64), (256, 64)).
    d_attention: DMAN hidden size (the paper: 128).
    d_mem: memory size (the paper: 32).
    hidden: hidden size of the proposal and gate networks (the paper: 32).
    dropout: dropout rate inside the DMAN, proposal and gate networks.
    gates_see_memory: gates read [ĉ, u_{t-1}] (True) or ĉ only (False).
  """

  layers: Sequence[Sequence[int]]
  d_attention: int = 128
  d_mem: int = 32
  hidden: int = 32
  dropout: float = 0.0
  gates_see_memory: bool = True
  streaming: bool = False

  @nn.compact
  def __call__(self, xs: Sequence[Array], mask: Array, train: bool = False) -> tuple[Array, Array]:
    """xs: one (B, T, D_i) float32 stream per modality; mask (B, T) bool (True at real steps).

    Returns (per-step [h of every stream, u] (B, T, ΣH_last + d_mem), zero at padded steps;
    the same at each sequence's last real step (B, ΣH_last + d_mem)).
    """
    if len(xs) != len(self.layers):
      raise ValueError(f'{len(xs)} streams given, {len(self.layers)} configured')
    hs, cs, h_final = [], [], []
    for i, (x, sizes) in enumerate(zip(xs, self.layers)):
      if len(sizes) > 1:
        x, _ = recurrent.RecurrentStack('lstm', tuple(sizes[:-1]), streaming=self.streaming,
                                        name=f'lower_{i}')(x, mask)
      (_, h_last), h, c = recurrent.LSTMLayer(sizes[-1], return_cells=True, streaming=self.streaming,
                                              name=f'lstm_{i}')(x, mask)
      hs.append(h)
      cs.append(c)
      h_final.append(h_last)
    c_t = jnp.concatenate(cs, axis=-1)
    b = c_t.shape[0]
    u0 = jnp.zeros((b, self.d_mem), c_t.dtype)
    c_before = jnp.zeros((b, c_t.shape[-1]), c_t.dtype)
    if self.streaming:
      held_c = self.variable('carry', 'c_prev', lambda: c_before)
      held_u = self.variable('carry', 'u', lambda: u0)
      c_before, u0 = held_c.value, held_u.value
    c_prev = jnp.concatenate([c_before[:, None], c_t[:, :-1]], axis=1)
    c_star = jnp.concatenate([c_prev, c_t], axis=-1)
    deterministic = not train
    a = jax.nn.softmax(_MLP(self.d_attention, c_star.shape[-1], self.dropout, deterministic, name='dman')(c_star),
                       axis=-1)
    c_hat = a * c_star
    u_tilde = jnp.tanh(_MLP(self.hidden, self.d_mem, self.dropout, deterministic, name='proposal')(c_hat))
    scan = nn.scan(_GatedMemoryStep, variable_broadcast='params', split_rngs={'params': False, 'dropout': True},
                   in_axes=1, out_axes=1)
    u_final, u = scan(self.hidden, self.d_mem, self.dropout, self.gates_see_memory, deterministic,
                      name='memory')(u0, (c_hat, u_tilde, mask))
    if self.streaming and not self.is_initializing():
      held_c.value = jnp.where(mask[:, -1:], c_t[:, -1], c_before)
      held_u.value = u_final
    per_step = jnp.concatenate(hs + [jnp.where(mask[..., None], u, 0.0)], axis=-1)
    final = jnp.concatenate(h_final + [u_final], axis=-1)
    return per_step, final
