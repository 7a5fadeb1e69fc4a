"""Colour conversion shared by the preprocessing stages."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def rgb_to_gray(frames: jax.Array) -> jax.Array:
  """RGB (..., 3) in any range -> gray (...) float32 in the same range.

  ITU-R BT.601 luma, 0.299 R + 0.587 G + 0.114 B: the weights of cv2.COLOR_RGB2GRAY and MATLAB's
  rgb2gray.
  """
  f = jnp.asarray(frames, jnp.float32)
  return 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]
