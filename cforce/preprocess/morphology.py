"""Binary morphology with rectangular structuring elements, in pure JAX.

Semantics follow OpenCV (`cv2.dilate`, `cv2.erode`, `cv2.morphologyEx` with `cv2.MORPH_RECT`), so results
are bit-equal to it:

* A rectangle of `size = (height, width)` with `anchor = (ay, ax)` (default: `(height // 2, width // 2)`,
  OpenCV's `(-1, -1)`) covers the offsets `dy in [-ay, height - 1 - ay]`, `dx in [-ax, width - 1 - ax]`.
* `dilate(x)[y, x] = max over offsets of x[y + dy, x + dx]` and `erode` the same with min. Like OpenCV the
  element is *not* reflected, and `close = erode(dilate(x))`, `open = dilate(erode(x))` with the same anchor.
* Pixels outside the image never contribute (OpenCV's default border value): they count as False for
  dilation and as True for erosion.

A large rectangle is never applied as one window. It is decomposed (the structuring-element
decomposition of van den Boomgaard & van Balen, 1992): a rectangle is a line along y followed by a line
along x, and a line of length L is a chain of about log2(L) two-point elements {0, r} with r = 1, 2, 4, ...
Each step is the max (min) of two shifted views, so the cost per pixel grows with log2(L) instead of L.
The input is padded once by the whole element's extent and every step runs in "valid" mode, which makes
the chain equal to the single large window, border included.

All arrays are `(H, W)` (or with leading batch axes, `(..., H, W)`) bool unless stated otherwise.
"""

from typing import Callable

import jax
import jax.numpy as jnp


def _resolve(size: tuple[int, int], anchor: tuple[int, int] | None) -> tuple[int, int, int, int]:
  height, width = int(size[0]), int(size[1])
  if height < 1 or width < 1:
    raise ValueError(f'structuring element size must be positive, got {size}')
  ay, ax = (height // 2, width // 2) if anchor is None else (int(anchor[0]), int(anchor[1]))
  if not (0 <= ay < height and 0 <= ax < width):
    raise ValueError(f'anchor {anchor} lies outside a {height}x{width} element')
  return height, width, ay, ax


def line_steps(length: int) -> tuple[int, ...]:
  """Two-point decomposition of a line of `length` pixels.

  Returns the shifts `r_k` such that the chain of elements {0, r_1}, {0, r_2}, ... equals the line
  {0, ..., length - 1}: powers of two 1, 2, 4, ... followed by one remainder step, all summing to
  `length - 1`. Empty for `length == 1`.
  """
  steps = []
  covered = 1  # the chain so far equals {0, ..., covered - 1}
  while covered < length:
    r = min(covered, length - covered)  # {0..c-1} + {0, r} = {0..c-1+r} while r <= c
    steps.append(r)
    covered += r
  return tuple(steps)


def _line(x: jax.Array, length: int, axis: int, op: Callable) -> jax.Array:
  """Valid-mode reduction over a window of `length` along `axis` (shrinks that axis by length - 1)."""
  for r in line_steps(length):
    n = x.shape[axis]
    a = jax.lax.slice_in_dim(x, 0, n - r, axis=axis)
    b = jax.lax.slice_in_dim(x, r, n, axis=axis)
    x = op(a, b)
  return x


def _rect(x: jax.Array, size, anchor, dilation: bool) -> jax.Array:
  height, width, ay, ax = _resolve(size, anchor)
  x = jnp.asarray(x, bool)
  pad = [(0, 0)] * (x.ndim - 2) + [(ay, height - 1 - ay), (ax, width - 1 - ax)]
  # Outside pixels are the identity of the reduction: they never win a max (min).
  x = jnp.pad(x, pad, constant_values=not dilation)
  op = jnp.logical_or if dilation else jnp.logical_and
  x = _line(x, height, x.ndim - 2, op)
  return _line(x, width, x.ndim - 1, op)


def dilate(x: jax.Array, size: tuple[int, int], anchor: tuple[int, int] | None = None) -> jax.Array:
  """Dilation of a bool (..., H, W) mask by a `size = (height, width)` rectangle (OpenCV semantics)."""
  return _rect(x, size, anchor, dilation=True)


def erode(x: jax.Array, size: tuple[int, int], anchor: tuple[int, int] | None = None) -> jax.Array:
  """Erosion of a bool (..., H, W) mask by a `size = (height, width)` rectangle (OpenCV semantics)."""
  return _rect(x, size, anchor, dilation=False)


def opening(x: jax.Array, size: tuple[int, int], anchor: tuple[int, int] | None = None) -> jax.Array:
  """Opening = dilate(erode(x)): keeps the parts of the mask the rectangle fits into."""
  return dilate(erode(x, size, anchor), size, anchor)


def closing(x: jax.Array, size: tuple[int, int], anchor: tuple[int, int] | None = None) -> jax.Array:
  """Closing = erode(dilate(x)): fills holes and gaps smaller than the rectangle."""
  return erode(dilate(x, size, anchor), size, anchor)


# Reconstruction runs on bit-packed masks: 32 pixels of a row per uint32 word, bit k of word j holding
# column 32 j + k (bits past the last column are 0). A geodesic 3x3 dilation is then a dozen word
# operations on (H, ceil(W / 32)) words instead of a pass over H x W bytes, and the loop, whose step
# count is the components' geodesic diameter, runs ~10x faster at 640 x 480.

_WORD = 32


def pack_bits(x: jax.Array) -> jax.Array:
  """(..., H, W) bool -> (..., H, ceil(W / 32)) uint32, row-wise, padding bits 0."""
  w = x.shape[-1]
  n = -(-w // _WORD)
  x = jnp.pad(jnp.asarray(x, bool), [(0, 0)] * (x.ndim - 1) + [(0, n * _WORD - w)])
  bits = x.reshape(x.shape[:-1] + (n, _WORD)).astype(jnp.uint32)
  bits = bits << jnp.arange(_WORD, dtype=jnp.uint32)
  return jnp.sum(bits, axis=-1, dtype=jnp.uint32)  # distinct bits: the sum is their OR


def unpack_bits(p: jax.Array, width: int) -> jax.Array:
  """Inverse of `pack_bits`: (..., H, n) uint32 -> (..., H, width) bool."""
  bits = (p[..., None] >> jnp.arange(_WORD, dtype=jnp.uint32)) & jnp.uint32(1)
  return bits.astype(bool).reshape(p.shape[:-1] + (-1,))[..., :width]


def _shift_axis(p: jax.Array, axis: int, by: int) -> jax.Array:
  """y[..., i, ...] = p[..., i - by, ...] along `axis`, zero-filled (by = +-1)."""
  cfg = [(0, 0, 0)] * p.ndim
  cfg[axis] = (by, -by, 0)
  return jax.lax.pad(p, jnp.zeros((), p.dtype), cfg)


def _dilate3_packed(p: jax.Array) -> jax.Array:
  """3x3 dilation of a packed (..., H, n) mask, outside False (its padding bits may turn 1)."""
  # Column c - 1 and c + 1 of the same word by bit shifts, across word edges by the neighbour word's
  # end bit.
  h = (p | (p << 1) | (_shift_axis(p, -1, 1) >> (_WORD - 1)) | (p >> 1)
       | (_shift_axis(p, -1, -1) << (_WORD - 1)))
  return h | _shift_axis(h, -2, 1) | _shift_axis(h, -2, -1)


def _reconstruct_packed(marker: jax.Array, mask: jax.Array, steps_per_check: int) -> jax.Array:
  """`reconstruct` of packed masks (marker a subset of mask)."""
  def body(carry):
    _, cur = carry
    new = cur
    for _ in range(steps_per_check):
      new = _dilate3_packed(new) & mask  # & mask clears the padding bits again
    return jnp.any(new != cur), new

  # The work stays inside the loop, whose operands XLA materialises. One step per check is fastest
  # (measured at 640 x 480): XLA fuses several steps into one pass that recomputes each step's
  # shifted views for every consumer, which costs more than the checks it saves.
  _, out = jax.lax.while_loop(lambda carry: carry[0], body, (jnp.bool_(True), marker))
  return out


def reconstruct(marker: jax.Array, mask: jax.Array, steps_per_check: int = 1) -> jax.Array:
  """Morphological reconstruction by dilation of `marker` under `mask`, 8-connected.

  Repeats `marker = dilate3x3(marker) & mask` until nothing changes (a `lax.while_loop` over
  bit-packed masks); the result is the union of the 8-connected components of `mask` that hold a
  marker pixel. `steps_per_check` geodesic dilations run between two convergence tests.

  Args:
    marker: (H, W) bool; only its pixels inside `mask` matter.
    mask: (H, W) bool.
    steps_per_check: geodesic dilations per loop iteration (static).
  Returns:
    (H, W) bool, a subset of `mask`.
  """
  mask = jnp.asarray(mask, bool)
  mask_p = pack_bits(mask)
  marker_p = pack_bits(jnp.asarray(marker, bool)) & mask_p
  return unpack_bits(_reconstruct_packed(marker_p, mask_p, steps_per_check), mask.shape[-1])


def _best_packed(marker_p: jax.Array, mask_p: jax.Array, score) -> tuple[jax.Array, jax.Array]:
  """The marked component of the packed `mask_p` (`pack_bits`) with the highest `score(packed
  component) -> float32`, one component at a time from its first marker pixel in raster order; ties
  go to the component met first. Returns (packed component, all zero when none; its score, -inf)."""

  def body(carry):
    remaining, best, best_score = carry
    # The first marker pixel in raster order: the lowest set bit of the first non-zero word.
    flat = remaining.reshape(-1)
    first = jnp.argmax(flat != 0)
    word = flat[first]
    seed = jnp.zeros_like(flat).at[first].set(word & (~word + jnp.uint32(1))).reshape(mask_p.shape)
    component = _reconstruct_packed(seed, mask_p, 1)
    s = jnp.asarray(score(component), jnp.float32)
    better = s > best_score
    return (remaining & ~component, jnp.where(better, component, best), jnp.where(better, s, best_score))

  _, best, best_score = jax.lax.while_loop(lambda c: jnp.any(c[0] != 0), body,
                                           (marker_p & mask_p, jnp.zeros_like(mask_p), jnp.float32(-jnp.inf)))
  return best, best_score


def largest_marked_component(marker: jax.Array, mask: jax.Array) -> jax.Array:
  """The largest 8-connected component of `mask` that holds a `marker` pixel, (H, W) bool.

  Reconstructs one marked component at a time from its first marker pixel (raster order) and keeps
  the largest, so the cost grows with the number of marked components (usually one or two) instead
  of labelling the whole image. Ties go to the component met first. All False if nothing is marked.
  """
  mask = jnp.asarray(mask, bool)
  best, _ = _best_packed(pack_bits(jnp.asarray(marker, bool)), pack_bits(mask),
                         lambda c: jnp.sum(jax.lax.population_count(c), dtype=jnp.int32))
  return unpack_bits(best, mask.shape[-1])


def best_marked_component(marker: jax.Array, mask: jax.Array,
                          score: Callable[[jax.Array], jax.Array]) -> tuple[jax.Array, jax.Array]:
  """The 8-connected component of `mask` holding a `marker` pixel with the highest `score`.

  As `largest_marked_component`, one marked component at a time, but each is judged by
  `score(component)` ((H, W) bool -> float32 scalar) instead of its area, so a caller can pass over
  large components that are not what it looks for. Ties go to the component met first.

  Returns:
    ((H, W) bool, the best component, all False when no marked component scores above -inf;
     float32 scalar, its score, -inf when none).
  """
  mask = jnp.asarray(mask, bool)
  width = mask.shape[-1]
  best, best_score = _best_packed(pack_bits(jnp.asarray(marker, bool)), pack_bits(mask),
                                  lambda c: score(unpack_bits(c, width)))
  return unpack_bits(best, width), best_score


def border(shape: tuple[int, int]) -> jax.Array:
  """(H, W) bool mask of the image's outermost rows and columns."""
  b = jnp.zeros(shape, bool)
  return b.at[0].set(True).at[-1].set(True).at[:, 0].set(True).at[:, -1].set(True)


def clear_border(x: jax.Array) -> jax.Array:
  """Removes the 8-connected components of a bool (H, W) mask that touch the image border.

  Same result as `skimage.segmentation.clear_border` (with `buffer_size=0`) and MATLAB's
  `imclearborder` on binary images: the border-touching components are found by reconstruction by
  dilation from the border pixels of the mask.
  """
  x = jnp.asarray(x, bool)
  x_p = pack_bits(x)
  touching = _reconstruct_packed(pack_bits(x & border(x.shape)), x_p, 1)
  return unpack_bits(x_p & ~touching, x.shape[-1])
