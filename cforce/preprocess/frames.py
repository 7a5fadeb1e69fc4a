"""The per-frame steps of preprocessing, jit-compiled once per frame size: what `cforce.prepare` runs
over a recording and `cforce.stream` runs on each live frame, so the two compute the same numbers.

  vibe_init, vibe_step   ViBe background model (cforce.preprocess.vibe); vibe_step consumes the
                         state it is given (donated, so the 30 sample planes update in place:
                         a copy of them is ~40 % of a step at 640x480); use the one it returns
  flow_gray              RGB frame -> gray at the flow's resolution
  flow_grid              (h, w) of the flow grid for a frame size and `flow_scale`
  flow_window            the shape image's crop window mapped onto the flow grid
  crop_encode            TV-L1 flow -> the S x S uint8 code of cforce.preprocess.flow_encoding
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from cforce.preprocess import color, flow_encoding, vibe

vibe_init = jax.jit(vibe.init, static_argnames=("radius", "subsampling", "num_samples", "min_matches"))
vibe_step = jax.jit(vibe.step, donate_argnums=0)


@functools.partial(jax.jit, static_argnames=("size",))
def flow_gray(frame: jax.Array, size: tuple[int, int]) -> jax.Array:
  """(H, W, 3) uint8 RGB -> (h, w) float32 gray in [0, 255], antialiased bilinear when resized."""
  gray = color.rgb_to_gray(frame)
  if gray.shape == size:
    return gray
  return jax.image.resize(gray, size, method="linear", antialias=True)


def flow_grid(height: int, width: int, flow_scale: float) -> tuple[int, int]:
  """The (h, w) grid TV-L1 runs on for (height, width) frames: scaled by `flow_scale` < 1, ≥ 16 px."""
  if flow_scale < 1:
    return max(16, round(height * flow_scale)), max(16, round(width * flow_scale))
  return height, width


def flow_window(box, height: int, width: int, grid: tuple[int, int]) -> jax.Array:
  """The crop window (top, left, height, width) of full-resolution px mapped to the flow grid."""
  fh, fw = grid
  top, left, box_h, box_w = box
  return jnp.asarray([top * fh / height, left * fw / width, box_h * fh / height, box_w * fw / width],
                     jnp.float32)


@functools.partial(jax.jit, static_argnames=("size", "bound", "method", "antialias"))
def crop_encode(flow: jax.Array, box: jax.Array, size: int, bound: float, method: str,
                antialias: bool) -> jax.Array:
  """(h, w, 2) flow over the window `box` -> (size, size, 2) uint8 codes (vectors in px of the crop)."""
  return flow_encoding.encode(
      flow_encoding.crop_resize(flow, box, (size, size), method=method, antialias=antialias), bound)
