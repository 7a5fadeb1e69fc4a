"""Optical flow as network input: resizing with vector rescaling, uint8 encoding, temporal stacking.

Conventions (shared with cforce.preprocess.tvl1 and the prepared dataset):
  * A flow field is (..., H, W, 2) float, channel 0 = x (right), channel 1 = y (down), in pixels of
    the image it lives on. Resizing the field to another resolution must rescale the vectors too, so
    a displacement stays the same fraction of the image: `resize`, `scale_vectors`.
  * Encoding (`encode`/`decode`) follows the two-stream UCF101 recipe (Simonyan & Zisserman 2014;
    Feichtenhofer et al. 2016; TSN): clip each component to [-bound, +bound] px and map linearly
    onto 0..255, so 0 px encodes to 128 (127.5 rounded) and the quantisation error of a value inside
    the bound is at most bound/255 px. The UCF101 networks used a 20 px bound for human actions;
    the catheter moves far less: in the simulator (10 Hz, 640 x 480) the tip moves at most ~3 px
    per frame, ~1 px in a 224 px crop, which a 20 px bound would squeeze into +-6 codes around 128.
    DEFAULT_BOUND = 4 px (of the crop) spreads that motion over +-32 codes, closer to the code
    statistics the pretrained flow networks saw, and clips only motion over ~3.5x the
    simulator's fastest.
  * Stacking (`stack`): the network at step t sees the L most recent steps t-L+1..t (causal, so the
    same input is available in a live estimator), channels interleaved oldest first:
    [x_{t-L+1}, y_{t-L+1}, ..., x_t, y_t] (2L channels), as the UCF101 flow networks take them.
    Steps before the start of the sequence are padded with zero motion (pad='zero': 0.0 for float
    flow, 128 = encode(0) for uint8 flow) or with the first step repeated (pad='edge').
All functions are jitted, with bound, size (a tuple), num_steps, pad, method and antialias static.
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp

DEFAULT_BOUND = 4.0
ZERO_CODE = 128  # encode(0.0) for any bound: round(127.5) with round-half-to-even


@functools.partial(jax.jit, static_argnames=("bound",))
def encode(flow: jax.Array, bound: float = DEFAULT_BOUND) -> jax.Array:
  """Quantises flow to uint8.

  Args:
    flow: (..., 2) float flow in px (any leading shape).
    bound: clipping bound in px (> 0).

  Returns:
    uint8 array of the same shape: round((clip(flow, -bound, bound) + bound) * 255 / (2 bound)).
  """
  if bound <= 0:
    raise ValueError(f"bound must be positive, got {bound}")
  f = jnp.clip(jnp.asarray(flow, jnp.float32), -bound, bound)
  q = jnp.round((f + bound) * (255.0 / (2.0 * bound)))
  return jnp.clip(q, 0, 255).astype(jnp.uint8)


@functools.partial(jax.jit, static_argnames=("bound",))
def decode(code: jax.Array, bound: float = DEFAULT_BOUND) -> jax.Array:
  """Inverse of `encode`: uint8 codes (..., 2) -> float32 flow in px, in [-bound, bound]."""
  if bound <= 0:
    raise ValueError(f"bound must be positive, got {bound}")
  return jnp.asarray(code, jnp.float32) * (2.0 * bound / 255.0) - bound


def scale_vectors(flow: jax.Array, sx: float, sy: float) -> jax.Array:
  """Multiplies the x and y components by sx and sy (a field resampled by those factors)."""
  return flow * jnp.asarray([sx, sy], dtype=flow.dtype)


@functools.partial(jax.jit, static_argnames=("size", "method", "antialias"))
def resize(flow: jax.Array, size: tuple[int, int], method: str = "linear",
           antialias: bool = True) -> jax.Array:
  """Resamples a flow field to (h, w) and rescales its vectors to the new pixel size.

  Args:
    flow: (..., H, W, 2) float flow in px of the H x W grid.
    size: (h, w) output size.
    method, antialias: as `jax.image.resize` (antialiased linear averages vectors when shrinking).

  Returns:
    (..., h, w, 2) float flow in px of the h x w grid: x scaled by w/W, y by h/H.
  """
  h, w = size
  in_h, in_w = flow.shape[-3], flow.shape[-2]
  flow = jnp.asarray(flow, jnp.float32)
  out = jax.image.resize(flow, flow.shape[:-3] + (h, w, 2), method=method, antialias=antialias)
  return scale_vectors(out, w / in_w, h / in_h)


@functools.partial(jax.jit, static_argnames=("size", "method", "antialias"))
def crop_resize(flow: jax.Array, box: jax.Array | tuple[float, float, float, float],
                size: tuple[int, int], method: str = "linear", antialias: bool = True) -> jax.Array:
  """Resamples the window `box` of a flow field to (h, w), rescaling vectors to the output pixels.

  Args:
    flow: (..., H, W, 2) float flow in px of the H x W grid.
    box: (top, left, height, width) of the window in px of the H x W grid, pixel edges (the full
      field is (0, 0, H, W)); fractional values allowed, and it may be a traced array (one
      compilation serves every box).
    size: (h, w) output size.
    method, antialias: as `jax.image.scale_and_translate`.

  Returns:
    (..., h, w, 2) float32 flow in px of the output grid: x scaled by w/width, y by h/height.
  """
  top, left, height, width = jnp.asarray(box, jnp.float32)
  h, w = size
  flow = jnp.asarray(flow, jnp.float32)
  sy, sx = h / height, w / width
  out = jax.image.scale_and_translate(
      flow, flow.shape[:-3] + (h, w, 2), spatial_dims=(flow.ndim - 3, flow.ndim - 2),
      scale=jnp.stack([sy, sx]), translation=jnp.stack([-top * sy, -left * sx]), method=method,
      antialias=antialias)
  return out * jnp.stack([sx, sy])


@functools.partial(jax.jit, static_argnames=("num_steps", "pad"))
def stack(flow: jax.Array, num_steps: int, pad: Literal["zero", "edge"] = "zero") -> jax.Array:
  """Stacks each step with the num_steps-1 steps before it along channels (causal).

  Args:
    flow: (..., T, H, W, 2) float flow or uint8 codes from `encode`.
    num_steps: L >= 1, the number of consecutive steps per input.
    pad: what precedes step 0: 'zero' (no motion: 0.0, or ZERO_CODE for uint8 codes) or 'edge'
      (step 0 repeated).

  Returns:
    (..., T, H, W, 2L), same dtype; out[..., t, :, :, 2k:2k+2] = flow[..., t-L+1+k, :, :, :].
  """
  if num_steps < 1:
    raise ValueError(f"num_steps must be >= 1, got {num_steps}")
  flow = jnp.asarray(flow)
  if flow.ndim < 4 or flow.shape[-1] != 2:
    raise ValueError(f"flow must be (..., T, H, W, 2), got {flow.shape}")
  if num_steps == 1:
    return flow
  t_axis = flow.ndim - 4
  num_t = flow.shape[t_axis]
  widths = [(0, 0)] * flow.ndim
  widths[t_axis] = (num_steps - 1, 0)
  if pad == "zero":
    fill = ZERO_CODE if flow.dtype == jnp.uint8 else 0
    padded = jnp.pad(flow, widths, constant_values=fill)
  elif pad == "edge":
    padded = jnp.pad(flow, widths, mode="edge")
  else:
    raise ValueError(f"pad must be 'zero' or 'edge', got {pad!r}")
  steps = [jax.lax.slice_in_dim(padded, k, k + num_t, axis=t_axis) for k in range(num_steps)]
  return jnp.concatenate(steps, axis=-1)
