"""Transformer decoder baseline of the paper (Table III "Dense+Transformer Decoder 2048-1").

Reading of the paper: "2048-1" is the per-modality dense layer (2048 units, ReLU) followed by one decoder
layer; "the hidden size of the forward network of the transformer is two, and the number of heads is set
to one" (§III-G). There is no encoder, so a decoder layer is a self-attention block: the model dimension
is whatever the dense layer delivers (2048, or 2049 for the shape stream with the tip angle appended),
with no further projection. Each layer is post-norm, as the original Transformer and the Keras decoder
layer the paper's baselines were presumably built from:

  x = LayerNorm(x + Dropout(SelfAttention(x)))      1 head, q/k/v/out projections of size d_model
  x = LayerNorm(x + Dropout(W2·relu(W1·x)))         W1: d_model -> mlp_dim (2), W2: mlp_dim -> d_model

Sinusoidal positional encoding (Vaswani et al.) is added to the input. Attention is causal (a frame sees
only itself and earlier frames, as in a decoder) and never attends to padded frames.

Streaming (`streaming=True`, one step per call, every step real): each layer keeps the inputs of the
last `window` steps in the `carry` collection and a new step attends over them and itself, at its
absolute position. For sequences of at most window + 1 steps this is exactly the offline causal
decoder; past that, a step sees the last `window` steps only (a bounded cache, as any live decoder).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

LAYER_NORM_EPSILON = 1e-5


def sinusoidal_encoding(length: int, dim: int) -> np.ndarray:
  """Positional encoding (length, dim) float32: PE[t, 2i] = sin(t/10000^(2i/dim)), PE[t, 2i+1] = cos(...).

  An odd `dim` keeps the sine of its last (unpaired) frequency.
  """
  pos = np.arange(length, dtype=np.float64)[:, None]
  i = np.arange((dim + 1) // 2, dtype=np.float64)[None, :]
  angle = pos / np.power(10000.0, 2.0 * i / dim)
  pe = np.zeros((length, dim), np.float64)
  pe[:, 0::2] = np.sin(angle)
  pe[:, 1::2] = np.cos(angle[:, : dim // 2])
  return pe.astype(np.float32)


def sinusoidal_at(position: Array, dim: int) -> Array:
  """`sinusoidal_encoding` rows at traced integer positions (B,) -> (B, dim) float32."""
  i = np.arange((dim + 1) // 2, dtype=np.float64)
  freq = jnp.asarray(1.0 / np.power(10000.0, 2.0 * i / dim), jnp.float32)
  angle = position.astype(jnp.float32)[:, None] * freq[None]
  pe = jnp.zeros((position.shape[0], dim), jnp.float32)
  pe = pe.at[:, 0::2].set(jnp.sin(angle))
  return pe.at[:, 1::2].set(jnp.cos(angle[:, :dim // 2]))


def attention_mask(mask: Array, causal: bool) -> Array:
  """(B, 1, T, T) bool attention mask: query and key both real steps, and key ≤ query if causal."""
  attn = nn.make_attention_mask(mask, mask, dtype=jnp.bool_)
  if causal:
    attn = jnp.logical_and(attn, nn.make_causal_mask(mask, dtype=jnp.bool_))
  return attn


class DecoderLayer(nn.Module):
  """One post-norm self-attention block (see module docstring).

  Attributes:
    num_heads: attention heads (the paper: 1).
    mlp_dim: hidden size of the feed-forward network (the paper: 2).
    dropout: dropout rate on the attention weights and on both residual branches.
  """

  num_heads: int = 1
  mlp_dim: int = 2
  dropout: float = 0.0

  @nn.compact
  def __call__(self, x: Array, attn_mask: Array, train: bool = False, context: Array | None = None) -> Array:
    """x (B, T, D) float32, attn_mask (B, 1, T, S) bool; the keys and values are `context` (B, S, D)
    (default: x itself, S = T). Returns (B, T, D)."""
    d_model = x.shape[-1]
    y = nn.MultiHeadDotProductAttention(
        num_heads=self.num_heads, qkv_features=d_model, out_features=d_model, dropout_rate=self.dropout,
        deterministic=not train, name='attention')(x, x if context is None else context, mask=attn_mask)
    y = nn.Dropout(self.dropout, deterministic=not train)(y)
    x = nn.LayerNorm(epsilon=LAYER_NORM_EPSILON, name='attention_norm')(x + y)
    y = nn.relu(nn.Dense(self.mlp_dim, name='mlp_hidden')(x))
    y = nn.Dense(d_model, name='mlp_out')(y)
    y = nn.Dropout(self.dropout, deterministic=not train)(y)
    return nn.LayerNorm(epsilon=LAYER_NORM_EPSILON, name='mlp_norm')(x + y)


class TransformerDecoder(nn.Module):
  """Positional encoding and a stack of decoder layers `layer_0` … over right-padded sequences.

  Attributes:
    num_layers: decoder layers (the paper: 1).
    num_heads, mlp_dim, dropout: see `DecoderLayer`.
    causal: restrict attention to earlier and current frames.
  """

  num_layers: int = 1
  num_heads: int = 1
  mlp_dim: int = 2
  dropout: float = 0.0
  causal: bool = True
  streaming: bool = False
  window: int = 256

  @nn.compact
  def __call__(self, x: Array, mask: Array, train: bool = False) -> Array:
    """x (B, T, D) float32, mask (B, T) bool (True at real steps). Returns (B, T, D), zero at padded steps."""
    if self.streaming:
      return self._step(x, mask, train)
    t, d_model = x.shape[-2:]
    x = x + jnp.asarray(sinusoidal_encoding(t, d_model), x.dtype)
    attn = attention_mask(mask, self.causal)
    for i in range(self.num_layers):
      x = DecoderLayer(self.num_heads, self.mlp_dim, self.dropout, name=f'layer_{i}')(x, attn, train)
    return jnp.where(mask[..., None], x, 0.0)

  def _step(self, x: Array, mask: Array, train: bool) -> Array:
    """One streamed step: x (B, 1, D); the cache of past layer inputs lives in the `carry` collection."""
    b, _, d_model = x.shape
    count = self.variable('carry', 'count', lambda: jnp.zeros((b,), jnp.int32))
    valid = self.variable('carry', 'valid', lambda: jnp.zeros((b, self.window), jnp.bool_))
    x = x + sinusoidal_at(count.value, d_model)[:, None]
    attn = jnp.concatenate([valid.value, mask[:, -1:]], axis=1)[:, None, None, :]
    for i in range(self.num_layers):
      held = self.variable('carry', f'inputs_{i}', lambda: jnp.zeros((b, self.window, d_model), jnp.float32))
      context = jnp.concatenate([held.value, x], axis=1)
      y = DecoderLayer(self.num_heads, self.mlp_dim, self.dropout, name=f'layer_{i}')(x, attn, train, context)
      if not self.is_initializing():
        held.value = context[:, 1:]
      x = y
    if not self.is_initializing():
      valid.value = jnp.concatenate([valid.value[:, 1:], mask[:, -1:]], axis=1)
      count.value = count.value + mask[:, -1].astype(jnp.int32)
    return jnp.where(mask[..., None], x, 0.0)
