"""TV-L1 optical flow (Zach, Pock & Bischof 2007) as a pure, jit-compiled JAX function.

The numerical scheme follows OpenCV's `cv::optflow::DualTVL1OpticalFlow` and the IPOL description
(Sánchez, Meinhardt-Llopis & Facciolo, "TV-L1 Optical Flow Estimation", IPOL 2013):

* an image pyramid built by repeated bilinear resizing by `scaleStep` (OpenCV's INTER_LINEAR
  geometry, half-pixel centres, clamped borders); levels stop before either side falls below 16 px,
  so the level count is `min(nscales, levels that keep both sides >= 16)`, as OpenCV does;
* coarse to fine: at each level `warps` times the second frame and its centred gradient are warped
  by the current flow with bicubic interpolation (Keys kernel, a = -0.75, as OpenCV's INTER_CUBIC),
  and the linearised problem is solved by alternating the point-wise thresholding step (λ, θ) and
  the dual projection step (τ); a 5×5 (`medianFiltering`) median filter is applied to the flow
  before each block of `innerIterations`, at most `outerIterations` blocks per warp;
* the loop stops once the mean squared flow update of one iteration falls to `epsilon²` (OpenCV's
  `sum(|Δu|²) <= ε² · H · W`), checked every iteration through `lax.while_loop`;
* the flow is upsampled bilinearly and scaled by `1 / scaleStep` between levels; the dual
  variables restart at zero on each level.

As in OpenCV's `remap` (BORDER_CONSTANT), taps outside the frame contribute 0, so where the flow
points out of the frame the gradient vanishes and the data term switches itself off. Unlike `remap`,
the warp uses the exact sub-pixel position (OpenCV quantises it to 1/32 px).

Convention: `flow[y, x] = (dx, dy)` in pixels with `frame1(p + flow(p)) ≈ frame0(p)`, OpenCV's.
Frames are gray, float in [0, 255] (OpenCV scales float input by 255, so it wants [0, 1]).

Cost on CPU is set by memory passes, not arithmetic, so the layout is chosen for XLA's fusion: the
dual variables live on pixel edges (no padding in the dual step), one primal-dual iteration is four
fused passes, the warped planes are materialised once per warp, and the median is a pruned sorting
network of compare-and-selects on shifted views. On video the stopping test usually ends a warp
after one or two iterations, so the warp and the median dominate: where the integer displacements
are small the warp picks its taps from shifted planes instead of gathering them (`_warp_bicubic`),
with the same bits. Pyramid shapes are static, derived from the frame shape, so `tvl1_flow`
compiles once per frame size and parameter set.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cforce.errors import ConfigError

_MIN_LEVEL_SIDE = 16
_CUBIC_A = -0.75


def pyramid_shapes(height: int, width: int, nscales: int, scaleStep: float) -> list[tuple[int, int]]:
  """Per-level (H, W), finest first, as OpenCV's DualTVL1 builds them.

  Each level is `cv2.resize(prev, None, fx=scaleStep, fy=scaleStep)` of the previous one, whose size
  is the previous size times `scaleStep` rounded half to even; the first level with a side under
  16 px is dropped together with all coarser ones.
  """
  shapes = [(height, width)]
  for _ in range(1, nscales):
    h, w = shapes[-1]
    nh, nw = round(h * scaleStep), round(w * scaleStep)
    if nh < _MIN_LEVEL_SIDE or nw < _MIN_LEVEL_SIDE:
      break
    shapes.append((nh, nw))
  return shapes


# --------------------------------------------------------------------------------------------------
# Resampling helpers (static index tables, built in numpy at trace time).


def _linear_taps(n_src: int, n_dst: int, inv_scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """OpenCV INTER_LINEAR taps along one axis: dst[i] = (1 - f) src[i0] + f src[i1]."""
  s = (np.arange(n_dst, dtype=np.float64) + 0.5) / inv_scale - 0.5
  i0 = np.floor(s)
  f = s - i0
  low = i0 < 0
  i0[low], f[low] = 0, 0
  high = i0 >= n_src - 1
  i0[high], f[high] = n_src - 1, 0
  i0 = i0.astype(np.int32)
  i1 = np.minimum(i0 + 1, n_src - 1)
  return i0, i1, f.astype(np.float32)


def _resize_linear(img: jax.Array, shape: tuple[int, int], inv_scale: tuple[float, float]) -> jax.Array:
  """Bilinear resize of (..., H, W) to (..., *shape) with OpenCV's geometry for the given fy, fx."""
  (h, w), (nh, nw) = img.shape[-2:], shape
  r0, r1, fr = _linear_taps(h, nh, inv_scale[0])
  c0, c1, fc = _linear_taps(w, nw, inv_scale[1])
  rows = img[..., r0, :] * (1 - fr)[:, None] + img[..., r1, :] * fr[:, None]
  return rows[..., c0] * (1 - fc) + rows[..., c1] * fc


def _cubic_weights(t: jax.Array) -> list[jax.Array]:
  """Keys cubic convolution weights for taps at offsets -1, 0, 1, 2 from floor, fraction t."""
  a = _CUBIC_A
  w0 = ((a * (t + 1) - 5 * a) * (t + 1) + 8 * a) * (t + 1) - 4 * a
  w1 = ((a + 2) * t - (a + 3)) * t * t + 1
  s = 1 - t
  w2 = ((a + 2) * s - (a + 3)) * s * s + 1
  return [w0, w1, w2, 1 - w0 - w1 - w2]


_WARP_PAD = 4  # zero border wide enough that a clamped 4×4 window lies wholly in it
# The select path: per axis, a run of _NEAR integer displacements floor(u) starting at one of
# _NEAR_STARTS (chosen per warp). For these no window is clamped and the border holds every tap.
_NEAR = 4
_NEAR_STARTS = (-3, -2, -1)
# Rows with a pixel outside that run (mostly none or a few) are redone by gathers, as one batch of
# _FIX_ROWS rows; with more, the whole frame is gathered. (Batches of several sizes measured no
# faster and cost ~0.7 s of compilation per size and level.)
_FIX_ROWS = 16
# Levels with fewer pixels gather every tap: there the select path saves nothing measurable and
# costs its compilation.
_NEAR_MIN_PIXELS = 10000


def _pad_for_warp(planes: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(C, H, W) -> the planes as `_warp_bicubic` reads them, built once per pyramid level.

  Returns padded (C, H + 8, W + 8), zero-bordered, for the select path, and pairs
  (C, (H + 8) * (W + 8), 2), the same flattened with entry k holding pixels k and k + 1, for the
  gather path: one gather fetches two taps of a window row, ~1.4x faster than one gather per tap.
  """
  c = planes.shape[0]
  padded = jnp.pad(planes, ((0, 0), (_WARP_PAD, _WARP_PAD), (_WARP_PAD, _WARP_PAD)))
  flat = padded.reshape(c, -1)
  return padded, jnp.stack([flat, jnp.pad(flat[:, 1:], ((0, 0), (0, 1)))], axis=-1)


def _floors(u1: jax.Array, u2: jax.Array, ys: jax.Array):
  """Sampling positions (x + u1, y + u2) of rows ys (R,) float32 and their floors, all (R, W)."""
  mx = jnp.arange(u1.shape[-1], dtype=jnp.float32)[None, :] + u1
  my = ys[:, None] + u2
  return mx, my, jnp.floor(mx), jnp.floor(my)


def _taps(u1: jax.Array, u2: jax.Array, ys: jax.Array):
  """Window corners and Keys weights for the displacements u1, u2 (R, W) of rows ys (R,) float32.

  Returns (x0, y0) (R, W) int32 floors of the sampling position (x + u1, y + u2), and wx, wy: 4
  weight planes (R, W) each for the taps at offsets -1, 0, 1, 2.
  """
  mx, my, fx, fy = _floors(u1, u2, ys)
  return (fx.astype(jnp.int32), fy.astype(jnp.int32), _cubic_weights(mx - fx), _cubic_weights(my - fy))


def _gather_warp(pairs: jax.Array, u1, u2, ys, shape: tuple[int, int]) -> tuple[jax.Array, ...]:
  """Bicubic samples by gathering every tap: any displacement.

  Args:
    pairs: (C, (H + 8) * (W + 8), 2) planes from `_pad_for_warp`; shape = (H, W).
    u1, u2: (R, W) displacements of the frame rows ys (R,) float32.
  Returns:
    C planes (R, W) float32.
  """
  h, w = shape
  wp = w + 2 * _WARP_PAD

  def taps():
    x0, y0, wx, wy = _taps(u1, u2, ys)
    # A window starting at x0 - 1 <= -4 or x0 - 1 >= W lies outside the frame: clamping it there
    # keeps it in the zero border, so no tap needs a mask.
    x0i = jnp.clip(x0, -3, w + 1) + (_WARP_PAD - 1)
    y0i = jnp.clip(y0, -3, h + 1) + (_WARP_PAD - 1)
    return y0i * wp + x0i, jnp.stack(wx), jnp.stack(wy)

  base, wx, wy = _materialised(taps, u1[0, 0])

  def planes():
    out = []
    for c in range(pairs.shape[0]):
      acc = 0
      for j in range(4):
        left = pairs[c].at[base + j * wp].get(mode='promise_in_bounds')
        right = pairs[c].at[base + (j * wp + 2)].get(mode='promise_in_bounds')
        row = wx[0] * left[..., 0] + wx[1] * left[..., 1] + wx[2] * right[..., 0] + wx[3] * right[..., 1]
        acc = acc + wy[j] * row
      out.append(acc)
    return tuple(out)

  return _materialised(planes, u1[0, 0])


def _select(index: jax.Array, options: list[jax.Array]) -> jax.Array:
  """Per pixel options[index] (index in [0, len(options)); others give options[0])."""
  out = options[0]
  for i in range(1, len(options)):
    out = jnp.where(index == i, options[i], out)
  return out


def _near_warp(padded: jax.Array, u1, u2, start_x, start_y) -> tuple[jax.Array, ...]:
  """Bicubic samples where the integer displacement is one of _NEAR values per axis, without gathers.

  Each tap is picked among the planes shifted by the _NEAR displacements (static slices of one
  dynamic slice), then summed in `_gather_warp`'s order, so both paths give the same bits.

  Args:
    padded: (C, H + 8, W + 8) planes from `_pad_for_warp`.
    u1, u2: (H, W) displacements, px.
    start_x, start_y: int32 scalars from _NEAR_STARTS; the samples are right where floor(u1) -
      start_x and floor(u2) - start_y lie in [0, _NEAR), garbage elsewhere.
  Returns:
    C planes (H, W) float32.
  """
  c, hp, wpd = padded.shape
  h, w = hp - 2 * _WARP_PAD, wpd - 2 * _WARP_PAD
  x0, y0, wx, wy = _taps(u1, u2, jnp.arange(h, dtype=jnp.float32))
  dx = x0 - jnp.arange(w, dtype=jnp.int32)[None, :] - start_x
  dy = y0 - jnp.arange(h, dtype=jnp.int32)[:, None] - start_y
  # The (H + _NEAR + 2, W + _NEAR + 2) region the taps can reach, so the views below are static.
  span = (c, h + _NEAR + 2, w + _NEAR + 2)
  region = jax.lax.dynamic_slice(padded, (0, _WARP_PAD - 1 + start_y, _WARP_PAD - 1 + start_x), span)

  def view(p, row, col):
    return p[row:row + h, col:col + w]

  out = []
  for k in range(c):
    # rows[r]: the 4-tap horizontal sum of region row y + r over each pixel's x window.
    rows = []
    for r in range(_NEAR + 3):
      t = [_select(dx, [view(region[k], r, d + i) for d in range(_NEAR)]) for i in range(4)]
      rows.append(wx[0] * t[0] + wx[1] * t[1] + wx[2] * t[2] + wx[3] * t[3])
    acc = 0
    for j in range(4):
      acc = acc + wy[j] * _select(dy, [rows[d + j] for d in range(_NEAR)])
    out.append(acc)
  return tuple(out)


def _best_start(d: jax.Array) -> jax.Array:
  """The start in _NEAR_STARTS whose run of _NEAR values holds the most of d (int32, (H, W)).

  Counted on every 4th row and column: the choice only steers which path runs, so an estimate does.
  """
  d = d[::4, ::4]
  inside = jnp.stack([jnp.sum((d >= s) & (d < s + _NEAR), dtype=jnp.int32) for s in _NEAR_STARTS])
  return jnp.asarray(_NEAR_STARTS, jnp.int32)[jnp.argmax(inside)]


def _warp_bicubic(planes: tuple[jax.Array, jax.Array], u1: jax.Array,
                  u2: jax.Array) -> tuple[jax.Array, ...]:
  """Samples planes at (x + u1, y + u2) bicubically, 0 outside the frame.

  A gather costs ~1 ns per float on CPU, 48 per pixel. Where the integer displacements floor(u) of
  the frame fall in a run of _NEAR values per axis (the usual case: the catheter moves a few px),
  `_near_warp` picks the taps from shifted planes instead, 2-3x faster; rows holding a pixel outside
  the run are redone by gathers (up to _FIX_ROWS of them; with more, the whole frame is). Every
  path computes the same bits. Levels under _NEAR_MIN_PIXELS always gather.

  Args:
    planes: (padded, pairs) from `_pad_for_warp`.
    u1, u2: (H, W) displacement in x and y, px.
  Returns:
    C planes (H, W) float32 (separate buffers: slices of one stacked result would be copies).
  """
  padded, pairs = planes
  shape = u1.shape
  h, w = shape
  ys = jnp.arange(h, dtype=jnp.float32)
  if h * w < _NEAR_MIN_PIXELS:
    return _gather_warp(pairs, u1, u2, ys, shape)
  _, _, fx, fy = _floors(u1, u2, ys)
  dx = fx.astype(jnp.int32) - jnp.arange(w, dtype=jnp.int32)[None, :]
  dy = fy.astype(jnp.int32) - jnp.arange(h, dtype=jnp.int32)[:, None]
  start_x, start_y = _best_start(dx), _best_start(dy)
  far = (dx < start_x) | (dx >= start_x + _NEAR) | (dy < start_y) | (dy >= start_y + _NEAR)
  far_rows = jnp.any(far, axis=1)
  num_far = jnp.sum(far_rows, dtype=jnp.int32)
  batch = min(_FIX_ROWS, h)

  def gather():
    return _gather_warp(pairs, u1, u2, ys, shape)

  def near():
    samples = _near_warp(padded, u1, u2, start_x, start_y)

    def fix():
      # Slots past the count hold row 0: redone by gathers, it gets its own (right) values.
      rows = jnp.nonzero(far_rows, size=batch, fill_value=0)[0]
      fixed = _gather_warp(pairs, u1[rows], u2[rows], rows.astype(jnp.float32), shape)
      return tuple(plane.at[rows].set(f) for plane, f in zip(samples, fixed))

    # The samples are this cond's operand, so XLA computes them once, not in each consumer.
    return jax.lax.cond(num_far > 0, fix, lambda: samples)

  return jax.lax.cond(num_far > batch, gather, near)


def _materialised(fn, probe: jax.Array):
  """fn()'s result, computed once into buffers.

  XLA inlines cheap producers into each of their consumers (and drops optimization barriers): the
  tap positions and weights would be recomputed for every tap, and the 16-tap sums for every user
  of a warped plane, several times the cost of the warp. A conditional's result is always
  materialised. `probe` (a float scalar) is only NaN for a NaN flow, whose warp is NaN anyway.
  """
  def fallback():
    return jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan if s.dtype == jnp.float32 else 0, s.dtype),
                        jax.eval_shape(fn))
  return jax.lax.cond(probe == probe, fn, fallback)


# --------------------------------------------------------------------------------------------------
# Finite differences with OpenCV's boundary rules.


def _centered_gradient(img: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Central differences; at the border 0.5 × the one-sided difference (replicate padding)."""
  p = jnp.pad(img, 1, mode='edge')
  return 0.5 * (p[1:-1, 2:] - p[1:-1, :-2]), 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])


def _pad(a: jax.Array, top: int = 0, bottom: int = 0, left: int = 0, right: int = 0) -> jax.Array:
  """Zero-pads the last two axes of (..., H, W)."""
  cfg = [(0, 0, 0)] * (a.ndim - 2) + [(top, bottom, 0), (left, right, 0)]
  return jax.lax.pad(a, jnp.zeros((), a.dtype), cfg)


# The dual variables live on the edges between pixels: px on (H, W - 1), py on (H - 1, W). OpenCV keeps
# them on (H, W), but its forward differences are 0 on the last column / row, so those entries stay 0;
# dropping them lets the divergence read zero-padded copies and the dual step read plain slices, which
# XLA fuses into a few passes over memory.


def _divergence(px: jax.Array, py: jax.Array) -> jax.Array:
  """Backward-difference divergence (..., H, W) of px (..., H, W - 1), py (..., H - 1, W)."""
  return _pad(px, right=1) - _pad(px, left=1) + _pad(py, bottom=1) - _pad(py, top=1)


# --------------------------------------------------------------------------------------------------
# Median filter: a Batcher sorting network pruned to the median output, on shifted views.


@functools.lru_cache(maxsize=None)
def _median_network(n: int) -> tuple[tuple[int, int, bool, bool], ...]:
  """Operations (i, j, need_min, need_max) that leave the median of n inputs in slot n // 2.

  Batcher's odd-even merge sort on the next power of two, with the padding slots known to hold
  +inf, so their comparators are no-ops or static swaps (need_min = need_max = False marks a swap);
  then pruned backwards to the operations the median depends on.
  """
  size = 1 << (n - 1).bit_length()
  comps = []

  def merge(lo, m, r):
    step = r * 2
    if step < m:
      merge(lo, m, step)
      merge(lo + r, m, step)
      comps.extend((i, i + r) for i in range(lo + r, lo + m - r, step))
    else:
      comps.append((lo, lo + r))

  def sort(lo, m):
    if m > 1:
      half = m // 2
      sort(lo, half)
      sort(lo + half, half)
      merge(lo, m, 1)

  sort(0, size)
  is_inf = [k >= n for k in range(size)]
  ops = []
  for i, j in comps:
    if is_inf[j]:
      continue
    if is_inf[i]:
      is_inf[i], is_inf[j] = False, True
      ops.append((i, j, False, False))
    else:
      ops.append((i, j, True, True))
  needed = {n // 2}
  kept = []
  for i, j, is_cmp, _ in reversed(ops):
    if not is_cmp:
      needed = {j if k == i else i if k == j else k for k in needed}
      kept.append((i, j, False, False))
    elif i in needed or j in needed:
      kept.append((i, j, i in needed, j in needed))
      needed |= {i, j}
  return tuple(reversed(kept))


def _edge_pad(u: jax.Array, r: int) -> jax.Array:
  """(..., H, W) -> (..., H + 2r, W + 2r), border replicated.

  As zero pads and selects, which XLA fuses into the median's network; jnp.pad's 'edge' mode
  becomes concatenations that each take a pass over memory (the median then costs ~1.3x).
  """
  h, w = u.shape[-2:]
  lead = [(0, 0, 0)] * (u.ndim - 2)
  p = jax.lax.pad(u, jnp.zeros((), u.dtype), lead + [(r, r, 0), (0, 0, 0)])
  i = jax.lax.broadcasted_iota(jnp.int32, p.shape, u.ndim - 2)
  p = jnp.where(i < r, u[..., :1, :], jnp.where(i >= h + r, u[..., -1:, :], p))
  q = jax.lax.pad(p, jnp.zeros((), u.dtype), lead + [(0, 0, 0), (r, r, 0)])
  j = jax.lax.broadcasted_iota(jnp.int32, q.shape, u.ndim - 1)
  return jnp.where(j < r, p[..., :, :1], jnp.where(j >= w + r, p[..., :, -1:], q))


def _median_filter(u: jax.Array, ksize: int) -> jax.Array:
  """ksize × ksize median over the last two axes of (..., H, W) float32, border replicated (cv2.medianBlur)."""
  r = ksize // 2
  h, w = u.shape[-2:]
  p = _edge_pad(u, r)
  vals = [p[..., dy:dy + h, dx:dx + w] for dy in range(ksize) for dx in range(ksize)]
  n = len(vals)
  vals += [None] * ((1 << (n - 1).bit_length()) - n)
  # Compare-and-select rather than jnp.minimum / maximum: XLA's NaN-propagating min / max cost
  # several instructions each, a select one (flows are finite).
  for i, j, need_min, need_max in _median_network(n):
    a, b = vals[i], vals[j]
    if not (need_min or need_max):
      vals[i], vals[j] = b, a
      continue
    lower = a < b
    vals[i] = jnp.where(lower, a, b) if need_min else None
    vals[j] = jnp.where(lower, b, a) if need_max else None
  return vals[n // 2]


# --------------------------------------------------------------------------------------------------
# The solver.


def _solve_level(i0, i1, u, *, tau, lambda_, theta, warps, epsilon, innerIterations,
                 outerIterations, medianFiltering):
  """Refines the flow u (2, H, W) at one level with frames i0, i1 (H, W); float32 throughout."""
  h, w = i0.shape
  l_t = jnp.float32(lambda_ * theta)
  taut = jnp.float32(tau / theta)
  theta = jnp.float32(theta)
  scaled_eps = jnp.float32(epsilon * epsilon * h * w)
  tiny = jnp.float32(np.finfo(np.float32).eps)
  i1x, i1y = _centered_gradient(i1)
  planes = _pad_for_warp(jnp.stack([i1, i1x, i1y]))

  def inner_step(carry, consts):
    u, px, py, _ = carry
    i, rho_c, inv_grad = consts
    # Thresholding step TH: v = u + fi ∇I1w minimises the linearised L1 data term + |v - u|² / 2θ.
    # OpenCV's three cases (rho < -λθ|∇I|², > λθ|∇I|², else -rho / |∇I|²) are this clip; where
    # |∇I|² < float eps the step is below 1e-5 px either way.
    rho = rho_c + i[0] * u[0] + i[1] * u[1]
    fi = jnp.clip(-rho * inv_grad, -l_t, l_t)
    n = u + fi * i + theta * _divergence(px, py)
    err = jnp.sum(jnp.square(n - u))
    # Dual step: p <- (p + τ/θ ∇u) / (1 + τ/θ |∇u|), with the forward differences of u.
    gx = n[:, :, 1:] - n[:, :, :-1]
    gy = n[:, 1:, :] - n[:, :-1, :]
    gy_at_x = _pad(gy[:, :, :-1], bottom=1)
    gx_at_y = _pad(gx[:, :-1, :], right=1)
    px = (px + taut * gx) / (1 + taut * jnp.sqrt(gx * gx + gy_at_x * gy_at_x))
    py = (py + taut * gy) / (1 + taut * jnp.sqrt(gy * gy + gx_at_y * gx_at_y))
    return n, px, py, err

  def warp_step(_, carry):
    u, px, py = carry
    i1w, ix, iy = _warp_bicubic(planes, u[0], u[1])
    i = jnp.stack([ix, iy])
    rho_c = i1w - ix * u[0] - iy * u[1] - i0
    consts = (i, rho_c, 1 / jnp.maximum(ix * ix + iy * iy, tiny))

    def inner_cond(c):
      return (c[1] < innerIterations) & (c[0][-1] > scaled_eps)

    def inner_body(c):
      return inner_step(c[0], consts), c[1] + 1

    def outer_cond(c):
      return (c[1] < outerIterations) & (c[0][-1] > scaled_eps)

    def outer_body(c):
      s, n_outer = c
      if medianFiltering > 1:
        s = (_median_filter(s[0], medianFiltering),) + s[1:]
      s, _ = jax.lax.while_loop(inner_cond, inner_body, (s, jnp.int32(0)))
      return s, n_outer + 1

    init = (u, px, py, jnp.float32(np.inf))
    s, _ = jax.lax.while_loop(outer_cond, outer_body, (init, jnp.int32(0)))
    return s[:-1]

  # The dual variables restart from 0 at every level, as in OpenCV.
  state = (u, jnp.zeros((2, h, w - 1), jnp.float32), jnp.zeros((2, h - 1, w), jnp.float32))
  return jax.lax.fori_loop(0, warps, warp_step, state)[0]


_PARAM_NAMES = ('tau', 'lambda_', 'theta', 'nscales', 'warps', 'epsilon', 'innerIterations',
                'outerIterations', 'scaleStep', 'gamma', 'medianFiltering')


@functools.partial(jax.jit, static_argnames=_PARAM_NAMES)
def tvl1_flow(frame0: jax.Array, frame1: jax.Array, *, tau: float = 0.125, lambda_: float = 0.15,
              theta: float = 0.3, nscales: int = 15, warps: int = 9, epsilon: float = 0.04,
              innerIterations: int = 30, outerIterations: int = 10, scaleStep: float = 0.5,
              gamma: float = 0.0, medianFiltering: int = 5) -> jax.Array:
  """Dense TV-L1 optical flow from `frame0` to `frame1`.

  Args:
    frame0, frame1: (H, W) gray frames, float (any real dtype), values in [0, 255].
    tau: time step of the dual update (paper Table II: 0.125).
    lambda_: weight of the L1 data term (OpenCV's `lambda`).
    theta: coupling between the flow and its thresholded copy.
    nscales: maximum number of pyramid levels (capped by image size, see `pyramid_shapes`).
    warps: warpings per level (paper: 9).
    epsilon: stop once the RMS flow update of an iteration is <= epsilon px (paper: 0.04).
    innerIterations, outerIterations: iterations per median-filter block and blocks per warp.
    scaleStep: pyramid scale factor in (0, 1).
    gamma: OpenCV's illumination-change term; only 0 (off) is supported.
    medianFiltering: median filter size applied to the flow per outer iteration (1 = off, odd).

  Returns:
    (H, W, 2) float32 flow (dx, dy) in pixels, frame1(p + flow(p)) ≈ frame0(p).

  Raises:
    ConfigError: a parameter outside what the scheme supports.
  """
  if gamma != 0.0:
    raise ConfigError(f'tvl1 gamma: only 0 (no illumination term) is supported, got {gamma}')
  if not 0.0 < scaleStep < 1.0:
    raise ConfigError(f'tvl1 scaleStep: must lie in (0, 1), got {scaleStep}')
  if medianFiltering < 1 or (medianFiltering > 1 and medianFiltering % 2 == 0):
    raise ConfigError(f'tvl1 medianFiltering: must be 1 (off) or an odd size, got {medianFiltering}')
  if min(warps, innerIterations, outerIterations, nscales) < 1:
    raise ConfigError('tvl1 warps, innerIterations, outerIterations, nscales: must all be >= 1')
  if frame0.shape != frame1.shape or frame0.ndim != 2 or min(frame0.shape) < 2:
    raise ValueError(f'frames must be two (H, W) arrays of one shape, got {frame0.shape}, {frame1.shape}')
  shapes = pyramid_shapes(*frame0.shape, nscales, scaleStep)
  i0s = [jnp.asarray(frame0, jnp.float32)]
  i1s = [jnp.asarray(frame1, jnp.float32)]
  for shape in shapes[1:]:
    i0s.append(_resize_linear(i0s[-1], shape, (scaleStep, scaleStep)))
    i1s.append(_resize_linear(i1s[-1], shape, (scaleStep, scaleStep)))
  solve = functools.partial(
      _solve_level, tau=tau, lambda_=lambda_, theta=theta, warps=warps, epsilon=epsilon,
      innerIterations=innerIterations, outerIterations=outerIterations,
      medianFiltering=medianFiltering)
  u = jnp.zeros((2,) + shapes[-1], jnp.float32)
  for level in range(len(shapes) - 1, -1, -1):
    if level < len(shapes) - 1:
      (h, w), (nh, nw) = shapes[level + 1], shapes[level]
      u = _resize_linear(u, (nh, nw), (nh / h, nw / w)) / jnp.float32(scaleStep)
    u = solve(i0s[level], i1s[level], u)
  return jnp.moveaxis(u, 0, -1)


@functools.partial(jax.jit, static_argnames=_PARAM_NAMES)
def tvl1_flow_batch(frames0: jax.Array, frames1: jax.Array, **params) -> jax.Array:
  """`tvl1_flow` over (B, H, W) frame pairs -> (B, H, W, 2) float32, vectorised with `jax.vmap`.

  Takes the keyword parameters of `tvl1_flow`. Under vmap each stopping test runs until every pair
  in the batch has stopped, so a pair may take a few more iterations than alone (they only refine
  it). The flow of a sequence `frames` (T, H, W) from t - 1 to t is
  `tvl1_flow_batch(frames[:-1], frames[1:])`. On CPU a loop of `tvl1_flow` calls is faster (under
  vmap the warp's choice of path becomes a select, so every path runs); the vectorised form is for
  accelerators.
  """
  return jax.vmap(functools.partial(tvl1_flow, **params))(frames0, frames1)
