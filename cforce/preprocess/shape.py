"""Shape images: the extracted catheter (the frame masked by its ViBe foreground, as the paper's
Fig. 4 shows it) and the mask itself, cropped and resized to the network's S x S input, in pure JAX.

Crop window (`box`, the same for every frame of a sequence so shape and flow images stay aligned):
  * crop='full' (default): the whole frame, letterboxed to a square: the window is centred on the
    frame and as wide as its longer side, and the bands outside the frame are black (zero), like
    the masked-out background. No part of the catheter can be cut off and the aspect is kept.
  * crop='roi': a fixed region of interest `roi = (top, left, height, width)` in pixels (pixel edges;
    fractional values and parts outside the frame allowed, outside is black). A non-square ROI is
    stretched to the square output.
Boxes use cforce.preprocess.flow_encoding.crop_resize's convention, so the flow images can be cut with
the identical window.

Resampling: `jax.image.scale_and_translate` with `method` (default 'linear') and `antialias` (default
True, an area-like average when shrinking 640 x 480 frames to 224 px). The masked frame is resampled
(not the frame and the mask separately), so the catheter's rim blends into black.
"""

import functools
from typing import Literal

import jax
import jax.numpy as jnp

Box = tuple[float, float, float, float]


def crop_box(frame_hw: tuple[int, int], crop: Literal['full', 'roi'] = 'full',
             roi: Box | None = None) -> Box:
  """The crop window (top, left, height, width) in px for frames of size frame_hw = (H, W)."""
  h, w = frame_hw
  if crop == 'full':
    if roi is not None:
      raise ValueError("roi is only used with crop='roi'")
    side = float(max(h, w))
    return ((h - side) / 2.0, (w - side) / 2.0, side, side)
  if crop == 'roi':
    if roi is None or len(roi) != 4:
      raise ValueError('crop=roi needs roi = (top, left, height, width)')
    top, left, height, width = (float(v) for v in roi)
    if not (height > 0 and width > 0):
      raise ValueError(f'roi height and width must be positive, got {roi}')
    return (top, left, height, width)
  raise ValueError(f"crop must be 'full' or 'roi', got {crop!r}")


def _resample(image: jax.Array, box: jax.Array, size: int, method: str, antialias: bool) -> jax.Array:
  """(..., H, W, C) float -> (..., size, size, C) over the window box."""
  top, left, height, width = jnp.asarray(box, jnp.float32)
  sy, sx = size / height, size / width
  return jax.image.scale_and_translate(
      image, image.shape[:-3] + (size, size, image.shape[-1]), spatial_dims=(image.ndim - 3, image.ndim - 2),
      scale=jnp.stack([sy, sx]), translation=jnp.stack([-top * sy, -left * sx]), method=method,
      antialias=antialias)


@functools.partial(jax.jit, static_argnames=('size', 'method', 'antialias'))
def masked_frame(frame: jax.Array, mask: jax.Array, box: jax.Array, size: int, *, method: str = 'linear',
                 antialias: bool = True) -> jax.Array:
  """The extracted catheter: frame * mask over `box`, resized to (size, size, 3) uint8.

  Args:
    frame: (..., H, W, 3) uint8 RGB.
    mask: (..., H, W) bool foreground.
    box: (top, left, height, width) px window (a traced array: one compilation serves every box).
    size: S.
  """
  img = jnp.where(mask[..., None], jnp.asarray(frame, jnp.float32), 0.0)
  out = _resample(img, box, size, method, antialias)
  return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


@functools.partial(jax.jit, static_argnames=('size', 'method', 'antialias'))
def mask_image(mask: jax.Array, box: jax.Array, size: int, *, method: str = 'linear',
               antialias: bool = True) -> jax.Array:
  """The mask over `box` resized to (..., size, size) uint8 coverage, 0 (background) .. 255 (foreground)."""
  img = jnp.asarray(mask, jnp.float32)[..., None] * 255.0
  out = _resample(img, box, size, method, antialias)[..., 0]
  return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def shape_images(frames: jax.Array, masks: jax.Array, size: int, *, crop: Literal['full', 'roi'] = 'full',
                 roi: Box | None = None, method: str = 'linear', antialias: bool = True) -> tuple[jax.Array, Box]:
  """Shape images of a sequence.

  Args:
    frames: (T, H, W, 3) uint8 RGB.
    masks: (T, H, W) bool ViBe foreground.
    size: S, side of the square output.
    crop, roi: the crop window (module docstring).
    method, antialias: resampling (module docstring).
  Returns:
    (images (T, S, S, 3) uint8, box (top, left, height, width) px used for every frame).
  """
  frames = jnp.asarray(frames)
  box = crop_box(frames.shape[-3:-1], crop, roi)
  images = masked_frame(frames, jnp.asarray(masks, bool), jnp.asarray(box, jnp.float32), int(size),
                        method=method, antialias=antialias)
  return images, box
