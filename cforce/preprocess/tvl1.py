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
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

# cv2.COLOR_RGB2GRAY weights (ITU-R BT.601).
_GRAY_WEIGHTS = (0.299, 0.587, 0.114)
_MIN_LEVEL_SIDE = 16
_CUBIC_A = -0.75


def rgb_to_gray(frames: jax.Array) -> jax.Array:
  """RGB (..., 3) uint8 or float in [0, 255] -> gray (...) float32 in [0, 255], cv2.COLOR_RGB2GRAY weights."""
  frames = jnp.asarray(frames, jnp.float32)
  w = jnp.asarray(_GRAY_WEIGHTS, jnp.float32)
  return frames @ w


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


def _warp_bicubic(stack: jax.Array, u1: jax.Array, u2: jax.Array) -> jax.Array:
  """Samples (H, W, C) `stack` at (x + u1, y + u2) bicubically, 0 outside the frame -> (C, H, W)."""
  h, w, c = stack.shape
  mx = jnp.arange(w, dtype=jnp.float32)[None, :] + u1
  my = jnp.arange(h, dtype=jnp.float32)[:, None] + u2
  x0, y0 = jnp.floor(mx), jnp.floor(my)
  wx, wy = _cubic_weights(mx - x0), _cubic_weights(my - y0)
  x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
  flat = stack.reshape(h * w, c)
  out = jnp.zeros((h, w, c), jnp.float32)
  for j in range(4):
    yj = y0 + (j - 1)
    row = jnp.clip(yj, 0, h - 1) * w
    oky = (yj >= 0) & (yj < h)
    acc = jnp.zeros((h, w, c), jnp.float32)
    for i in range(4):
      xi = x0 + (i - 1)
      idx = row + jnp.clip(xi, 0, w - 1)
      ok = oky & (xi >= 0) & (xi < w)
      acc = acc + jnp.where(ok, wx[i], 0)[..., None] * jnp.take(flat, idx, axis=0, mode='clip')
    out = out + wy[j][..., None] * acc
  return jnp.moveaxis(out, -1, 0)


# --------------------------------------------------------------------------------------------------
# Finite differences with OpenCV's boundary rules.


def _centered_gradient(img: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Central differences; at the border 0.5 × the one-sided difference (replicate padding)."""
  p = jnp.pad(img, 1, mode='edge')
  return 0.5 * (p[1:-1, 2:] - p[1:-1, :-2]), 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])


def _forward_gradient(u: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Forward differences, zero on the last column / row."""
  ux = jnp.pad(u[:, 1:] - u[:, :-1], ((0, 0), (0, 1)))
  uy = jnp.pad(u[1:, :] - u[:-1, :], ((0, 1), (0, 0)))
  return ux, uy


def _divergence(px: jax.Array, py: jax.Array) -> jax.Array:
  """Backward-difference divergence, the negative adjoint of `_forward_gradient`."""
  return px - jnp.pad(px[:, :-1], ((0, 0), (1, 0))) + py - jnp.pad(py[:-1, :], ((1, 0), (0, 0)))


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


def _median_filter(u: jax.Array, ksize: int) -> jax.Array:
  """ksize × ksize median of (H, W) float32, border replicated (as cv2.medianBlur)."""
  r = ksize // 2
  h, w = u.shape
  p = jnp.pad(u, r, mode='edge')
  vals = [p[dy:dy + h, dx:dx + w] for dy in range(ksize) for dx in range(ksize)]
  n = len(vals)
  vals += [None] * ((1 << (n - 1).bit_length()) - n)
  for i, j, need_min, need_max in _median_network(n):
    a, b = vals[i], vals[j]
    if not (need_min or need_max):
      vals[i], vals[j] = b, a
      continue
    vals[i] = jnp.minimum(a, b) if need_min else None
    vals[j] = jnp.maximum(a, b) if need_max else None
  return vals[n // 2]


# --------------------------------------------------------------------------------------------------
# The solver.


def _solve_level(i0, i1, u1, u2, *, tau, lambda_, theta, warps, epsilon, innerIterations,
                 outerIterations, medianFiltering):
  """Refines the flow (u1, u2) at one pyramid level; all arrays (H, W) float32."""
  h, w = i0.shape
  l_t = jnp.float32(lambda_ * theta)
  taut = jnp.float32(tau / theta)
  theta = jnp.float32(theta)
  scaled_eps = jnp.float32(epsilon * epsilon * h * w)
  tiny = jnp.float32(np.finfo(np.float32).eps)
  i1x, i1y = _centered_gradient(i1)
  stack = jnp.stack([i1, i1x, i1y], axis=-1)
  zeros = jnp.zeros_like(u1)

  def inner_step(carry, consts):
    u1, u2, p11, p12, p21, p22, _ = carry
    ix, iy, grad, rho_c = consts
    # Thresholding step TH: v = u + d minimises the linearised L1 data term plus |v - u|² / 2θ.
    rho = rho_c + ix * u1 + iy * u2
    lt_grad = l_t * grad
    fi = jnp.where(rho < -lt_grad, l_t, jnp.where(rho > lt_grad, -l_t,
                   jnp.where(grad > tiny, -rho / jnp.where(grad > tiny, grad, 1), 0)))
    v1, v2 = u1 + fi * ix, u2 + fi * iy
    # Primal step, then the dual (Chambolle) projection step with τ / θ.
    n1 = v1 + theta * _divergence(p11, p12)
    n2 = v2 + theta * _divergence(p21, p22)
    err = jnp.sum(jnp.square(n1 - u1) + jnp.square(n2 - u2))
    u1x, u1y = _forward_gradient(n1)
    u2x, u2y = _forward_gradient(n2)
    ng1 = 1 + taut * jnp.sqrt(u1x * u1x + u1y * u1y)
    ng2 = 1 + taut * jnp.sqrt(u2x * u2x + u2y * u2y)
    return (n1, n2, (p11 + taut * u1x) / ng1, (p12 + taut * u1y) / ng1,
            (p21 + taut * u2x) / ng2, (p22 + taut * u2y) / ng2, err)

  def warp_step(_, carry):
    u1, u2, p11, p12, p21, p22 = carry
    i1w, ix, iy = _warp_bicubic(stack, u1, u2)
    grad = ix * ix + iy * iy
    rho_c = i1w - ix * u1 - iy * u2 - i0
    consts = (ix, iy, grad, rho_c)

    def inner_cond(c):
      return (c[1] < innerIterations) & (c[0][-1] > scaled_eps)

    def inner_body(c):
      return inner_step(c[0], consts), c[1] + 1

    def outer_cond(c):
      return (c[1] < outerIterations) & (c[0][-1] > scaled_eps)

    def outer_body(c):
      s, n_outer = c
      if medianFiltering > 1:
        s = (_median_filter(s[0], medianFiltering), _median_filter(s[1], medianFiltering)) + s[2:]
      s, _ = jax.lax.while_loop(inner_cond, inner_body, (s, jnp.int32(0)))
      return s, n_outer + 1

    init = (u1, u2, p11, p12, p21, p22, jnp.float32(np.inf))
    s, _ = jax.lax.while_loop(outer_cond, outer_body, (init, jnp.int32(0)))
    return s[:-1]

  state = (u1, u2, zeros, zeros, zeros, zeros)
  u1, u2, *_ = jax.lax.fori_loop(0, warps, warp_step, state)
  return u1, u2


@functools.partial(jax.jit, static_argnames=(
    'tau', 'lambda_', 'theta', 'nscales', 'warps', 'epsilon', 'innerIterations', 'outerIterations',
    'scaleStep', 'gamma', 'medianFiltering'))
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
    medianFiltering: median filter size applied to the flow per outer iteration (1 = off; 3 or 5).

  Returns:
    (H, W, 2) float32 flow (dx, dy) in pixels, frame1(p + flow(p)) ≈ frame0(p).
  """
  if gamma != 0.0:
    raise NotImplementedError('tvl1_flow supports gamma == 0 only')
  if frame0.shape != frame1.shape or frame0.ndim != 2:
    raise ValueError(f'frames must be two (H, W) arrays of one shape, got {frame0.shape}, {frame1.shape}')
  if not 0.0 < scaleStep < 1.0:
    raise ValueError(f'scaleStep must lie in (0, 1), got {scaleStep}')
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
    u = jnp.stack(solve(i0s[level], i1s[level], u[0], u[1]))
  return jnp.moveaxis(u, 0, -1)


def tvl1_flow_batch(frames0: jax.Array, frames1: jax.Array, **params) -> jax.Array:
  """`tvl1_flow` over (B, H, W) frame pairs -> (B, H, W, 2) float32, via `jax.vmap`.

  Under vmap each stopping test runs until every pair in the batch has stopped, so a pair may take
  a few more iterations than alone (more iterations only refine it). For the flow of a sequence
  `frames` (T, H, W) from t - 1 to t use `tvl1_flow_batch(frames[:-1], frames[1:])`.
  """
  return jax.vmap(functools.partial(tvl1_flow, **params))(frames0, frames1)
