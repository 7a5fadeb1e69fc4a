"""Tip angle from the tip electrode's silhouette, in pure JAX.

What it measures: the orientation of the tip electrode, the bright, compact metal blob at the free
end of the catheter's dark tube, by the second moments of its pixels, relative to the tissue line.
Every level and size it uses is measured on the recording itself, so it assumes nothing of one rig:

  1. gray = 0.299 R + 0.587 G + 0.114 B (ITU-R 601, as MATLAB's rgb2gray and OpenCV's RGB2GRAY);
  2. what is new: with the recording's background plate (the empty scene), the pixels whose RGB
     distance to it exceeds `NOISE_FACTOR` times its median over the frame (the sensor noise and
     illumination drift, most of the frame being scene); the catheter and whatever moved. Without a
     plate every pixel is new, the scene is the gray histogram's mode, the electrode split is the
     Otsu split of the levels above it and the tube lies below the mode;
  3. the electrode level: an Otsu split of the new pixels' gray levels (a 256-bin histogram of every
     second row and column) into the dark tube and the rest. Electrode candidates are new pixels above
     the split that are brighter than the plate behind them; tube pixels are new pixels below it that
     are darker than the plate. A lit phantom or backdrop is in the plate, so however bright it is it
     is not a candidate;
  4. bright structures touching the image border are removed (`morphology.clear_border`) and a
     closing with a small square (`closing_mm`) fills cracks in the electrode;
  5. the probe: an opening with a square of side `probe_fraction * width / sqrt(2)`, which fits
     inside a bar of that width at every orientation, while the ring electrodes (half as long as the
     tube is wide) and anything thinner are removed. The width is the tube's, measured outside the
     jitted core (`measure_width_px`: the distance-transform ridge of the tube's silhouette against
     the plate), or the recording's `electrode_width_mm` / `diameter_mm` when it gives one that the
     measurement does not contradict (`electrode_width`);
  6. each closed component holding a probe survivor is judged whole (`morphology.best_marked_component`)
     and the largest *plausible* one is the tip electrode: area `AREA_WIDTHS2` times width², its
     minor axis (sqrt(12 lambda_min) of its moments) `MINOR_WIDTHS` times the width, major over minor
     axis at most `MAX_ELONGATION`, touching tube pixels along at least `ATTACH_WIDTHS` widths of its
     ring, and brighter than that ring by the contrast floor (`_contrast_floor`);
  7. orientation of the ellipse with the same second moments; theta = atan2(-dy, dx) of its major
     axis (x right, y down, counter-clockwise positive on screen), folded into (-90, 90]. The moments
     weight each pixel of the electrode and its 1-pixel rim by its coverage,
     clip((gray - bg) / (hi - bg), 0, 1): hi, the metal level, is `METAL_QUANTILE` of the electrode's
     interior levels in this frame; bg, each pixel's scene level, the mean of the ring 2-3 px outside
     the electrode nearby with the tube's pixels left out (`local_background`), the plate's level (or
     the dark class's mean) where that ring holds none. The coverage recovers the antialiased rim,
     whose binary staircase tilts a ~45 x 23 px region's moments by up to ~2 deg near the image axes;
  8. angle relative to the tissue: wrap(theta - tissue_angle_deg) into (-90, 90].

How it fails: when no component passes step 6 (the electrode hidden, out of view or cut by the
border, merged with a structure as bright, or no contrast left), `valid` is False and `angle_deg`
and `axis_deg` are NaN, never a held value or 0. `method='paper'` keeps the paper's reading (§II-C:
fixed threshold `threshold` * 255, the largest probed component, `edge_ramp` constants), for
comparison only: its constants are those of cforce's simulated rig.

Structuring-element sizes are derived from `mm_per_px` and the width outside the jitted core, so
sequences whose scales round to the same pixel sizes share one compilation.
"""

import dataclasses
import functools
import math
from typing import Any, Mapping

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from cforce.preprocess import color, morphology

CLOSING_MM = 0.3
PROBE_FRACTION = 0.9
BACKGROUND_WINDOW = 9   # px: the neighbourhood over which a rim pixel's scene level is averaged
NOISE_FACTOR = 3.0      # a pixel is new when its distance to the plate exceeds this many median distances
NOISE_FLOOR = 6.0       # gray levels: the least such distance (a plate identical to the frame has median 0)
OUTLINE_COVERAGE = 0.3  # the electrode's outline: this coverage of metal over the plate
METAL_QUANTILE = 0.05   # of the electrode interior's levels: fully covered metal, its shading's dark side
# Plausibility of the tip electrode, in units of the measured width w (px): a catheter's tip electrode
# is a cylinder as wide as its tube and one to four widths long.
AREA_WIDTHS2 = (0.8, 8.0)
MINOR_WIDTHS = (0.6, 1.6)
MAX_ELONGATION = 5.0
ATTACH_WIDTHS = 0.5     # tube pixels in the ring 1-3 px around it, in widths (a full end face gives ~2)
CONTRAST_FRACTION = 0.2  # of the split's class-mean gap: the least margin of the electrode over its ring
WIDTH_MM_RANGE = (0.3, 10.0)  # a plausible catheter diameter
WIDTH_AGREEMENT = 1.5   # metadata's width is used unless it and the measurement differ by more than this factor

# The paper's reading (method='paper'): constants of cforce's own simulated rig.
THRESHOLD = 0.6
ELECTRODE_WIDTH_MM = 2.0
EDGE_RAMP = (120.0, 200.0)
DARK_LEVEL = 100.0      # below it a pixel next to the electrode is the tube, not the scene
METHODS = ('measured', 'paper')


@dataclasses.dataclass(frozen=True)
class TipAngle:
  """Result for one frame (arrays are scalars, or carry leading batch axes).

  Attributes:
    angle_deg: float32 tip angle relative to the tissue, degrees in (-90, 90]; NaN when not valid.
    axis_deg: float32 orientation theta of the electrode's major axis in the image, (-90, 90]; NaN
      when not valid.
    valid: bool, False when no plausible electrode was found.
    area_px: int32 pixel area of the kept electrode (0 when not valid).
    centroid_xy: (2,) float32 electrode centroid (x, y) in pixels (of the moments' weights).
    threshold: float32 gray level of the electrode split this frame (the paper's fixed level there).
    metal_level: float32 gray level of fully covered metal used by the coverage weights.
  """
  angle_deg: jax.Array
  axis_deg: jax.Array
  valid: jax.Array
  area_px: jax.Array
  centroid_xy: jax.Array
  threshold: jax.Array
  metal_level: jax.Array


jax.tree_util.register_dataclass(
    TipAngle, data_fields=['angle_deg', 'axis_deg', 'valid', 'area_px', 'centroid_xy', 'threshold', 'metal_level'],
    meta_fields=[])


def fold_deg(a: jax.Array) -> jax.Array:
  """Folds angles in degrees into (-90, 90]."""
  return 90.0 - jnp.mod(90.0 - a, 180.0)


gray = color.rgb_to_gray


def _moments(m):
  """Area, centroid (x, y) and central second moments (mu20, mu02, mu11, unnormalised) of (H, W) weights."""
  h, w = m.shape
  ys = jnp.arange(h, dtype=jnp.float32)[:, None]
  xs = jnp.arange(w, dtype=jnp.float32)[None, :]
  area = jnp.sum(m)
  safe = jnp.maximum(area, 1.0)
  cx = jnp.sum(m * xs) / safe
  cy = jnp.sum(m * ys) / safe
  dx, dy = xs - cx, ys - cy
  return area, cx, cy, jnp.sum(m * dx * dx), jnp.sum(m * dy * dy), jnp.sum(m * dx * dy)


def orientation_deg(mask: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Second-moment orientation of a bool (H, W) region, or of float (H, W) pixel weights.

  Returns:
    (theta degrees in (-90, 90] of the major axis, atan2(-dy, dx) convention; area (sum of weights)
     int32, rounded; centroid (x, y) float32). theta is 0 for an empty region.
  """
  area, cx, cy, mu20, mu02, mu11 = _moments(jnp.asarray(mask, jnp.float32))
  # Major axis direction (cos a, sin a) in (x, y-down) pixels; theta = atan2(-dy, dx) = -a.
  a = 0.5 * jnp.arctan2(2.0 * mu11, mu20 - mu02)
  theta = fold_deg(-jnp.degrees(a))
  return theta, jnp.round(area).astype(jnp.int32), jnp.stack([cx, cy])


def sizes_px(mm_per_px: float, *, electrode_width_mm: float = ELECTRODE_WIDTH_MM, closing_mm: float = CLOSING_MM,
             probe_fraction: float = PROBE_FRACTION) -> tuple[int, int]:
  """(closing side, probe side) in pixels for a camera scale (mm per pixel) and electrode width (mm)."""
  if not mm_per_px > 0:
    raise ValueError(f'mm_per_px must be positive, got {mm_per_px}')
  if not electrode_width_mm > 0:
    raise ValueError(f'electrode_width_mm must be positive, got {electrode_width_mm}')
  closing = max(1, int(round(closing_mm / mm_per_px)))
  probe = max(1, int(math.floor(probe_fraction * electrode_width_mm / mm_per_px / math.sqrt(2.0))))
  return closing, probe


# --------------------------------------------------------------------------------------------------
# The width, measured once per sequence on the host.


def _otsu_np(values: np.ndarray) -> float:
  hist = np.bincount(np.clip(np.round(values), 0, 255).astype(np.int64), minlength=256).astype(np.float64)
  return float(_otsu(jnp.asarray(hist, jnp.float32))[0])


def measure_width_px(frame: np.ndarray, background: np.ndarray | None) -> float | None:
  """The catheter tube's width in px from one frame and the background plate, or None.

  The tube is the largest component of new pixels (step 2) below the electrode split and darker
  than the plate by half the tube's contrast (so its outline sits at half coverage); a strip w px
  wide has distance-transform ridge value (w + 1) / 2. None without a plate or without a tube of at
  least 3 px width and 3 widths long.

  Args:
    frame, background: (H, W, 3) uint8 RGB.
  """
  if background is None:
    return None
  f = np.asarray(frame, np.float32)
  p = np.asarray(background, np.float32)
  if f.shape != p.shape:
    return None
  g, b = f @ np.float32([0.299, 0.587, 0.114]), p @ np.float32([0.299, 0.587, 0.114])
  d = np.abs(f - p).max(-1)
  tau = max(NOISE_FACTOR * float(np.median(d)), NOISE_FLOOR)
  new = d > tau
  if new.sum() < 50:
    return None
  split = _otsu_np(g[new])
  coarse = new & (g <= split) & (g < b - tau)
  if coarse.sum() < 50:
    return None
  level = float(np.median(g[coarse]))
  near = cv2.dilate(coarse.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
  tube = near & (b - g > 0.5 * (b - level)) & (g <= split)
  n, labels, stats, _ = cv2.connectedComponentsWithStats(tube.astype(np.uint8), connectivity=8)
  if n < 2:
    return None
  k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
  comp = (labels == k).astype(np.uint8)
  dist = cv2.distanceTransform(comp, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
  ridge = (dist >= cv2.dilate(dist, np.ones((3, 3), np.uint8))) & (dist >= 1.5)
  if not ridge.any():
    return None
  # A strip of n px has ridge value (n + 1) / 2 for odd n, n / 2 for even n.
  w = 2.0 * float(np.median(dist[ridge])) - 0.5
  if w < 3.0 or comp.sum() < 3 * w * w:
    return None
  return w


def electrode_width(meta: Mapping[str, Any], mm_per_px: float, measured_px: float | None) -> tuple[float, str]:
  """The electrode width (mm) for the probe and the plausibility checks, and where it came from.

  The recording's `electrode_width_mm` (else `diameter_mm`) when it lies in `WIDTH_MM_RANGE` and
  within `WIDTH_AGREEMENT` of the measured tube width (when there is one); else the measured width;
  else `ELECTRODE_WIDTH_MM` (cforce's simulated catheter), reported as 'nominal'.
  """
  measured = None if measured_px is None else measured_px * mm_per_px
  for key in ('electrode_width_mm', 'diameter_mm'):
    v = meta.get(key)
    if v is None:
      continue
    v = float(v)
    lo, hi = WIDTH_MM_RANGE
    if lo <= v <= hi and (measured is None or 1 / WIDTH_AGREEMENT <= v / measured <= WIDTH_AGREEMENT):
      return v, key
  if measured is not None and WIDTH_MM_RANGE[0] <= measured <= WIDTH_MM_RANGE[1]:
    return measured, 'measured'
  return ELECTRODE_WIDTH_MM, 'nominal'


# --------------------------------------------------------------------------------------------------
# The jitted per-frame reading.


def _otsu(hist: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Otsu split of a (256,) histogram of gray levels: (threshold k + 0.5, dark class mean, bright
  class mean); the levels <= k are the dark class."""
  levels = jnp.arange(256, dtype=jnp.float32)
  w0 = jnp.cumsum(hist)
  total = w0[-1]
  m0 = jnp.cumsum(hist * levels)
  w1 = total - w0
  mu0 = m0 / jnp.maximum(w0, 1e-6)
  mu1 = (m0[-1] - m0) / jnp.maximum(w1, 1e-6)
  between = jnp.where((w0 > 0) & (w1 > 0), w0 * w1 * (mu0 - mu1) ** 2, -1.0)
  k = jnp.argmax(between)
  return k.astype(jnp.float32) + 0.5, mu0[k], mu1[k]


def _hist(values: jax.Array, weights: jax.Array) -> jax.Array:
  idx = jnp.clip(jnp.round(values), 0, 255).astype(jnp.int32).reshape(-1)
  return jnp.zeros(256, jnp.float32).at[idx].add(weights.astype(jnp.float32).reshape(-1))


def _quantile(hist: jax.Array, q: float) -> jax.Array:
  """The gray level at quantile q of a (256,) histogram."""
  c = jnp.cumsum(hist)
  return jnp.argmax(c >= q * c[-1]).astype(jnp.float32)


def _box_sum(x):  # separable: a column sum, then a row sum (2k adds a pixel instead of k²)
  x = jax.lax.reduce_window(x, 0.0, jax.lax.add, (BACKGROUND_WINDOW, 1), (1, 1), 'SAME')
  return jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, BACKGROUND_WINDOW), (1, 1), 'SAME')


def local_background(g: jax.Array, mask: jax.Array, default: float | jax.Array,
                     tube: jax.Array | None = None) -> jax.Array:
  """(H, W) float32: each pixel's scene level, the mean gray of the ring 2-3 px outside `mask`
  within BACKGROUND_WINDOW px of it, the tube's pixels left out (`tube`, (H, W) bool; None: those
  below DARK_LEVEL, the paper's reading); `default` (scalar or (H, W)) where the window holds none
  of the ring."""
  ring = morphology.dilate(mask, (7, 7)) & ~morphology.dilate(mask, (3, 3))
  ring &= (g > DARK_LEVEL) if tube is None else ~tube
  w = ring.astype(jnp.float32)
  total, count = _box_sum(g * w), _box_sum(w)
  return jnp.where(count > 0, total / jnp.maximum(count, 1.0), default)


def _contrast_floor(tau, mu0, mu1):
  """Least gray margin of the electrode over its ring: twice the plate's noise threshold and a
  fraction of the split's class-mean gap."""
  return jnp.maximum(2.0 * tau, CONTRAST_FRACTION * (mu1 - mu0))


def _plausibility(c, g, tube, width_px, contrast):
  """Score of a candidate component c ((H, W) bool): its area when it is a plausible tip electrode
  (module docstring, step 6), -inf otherwise."""
  cf = c.astype(jnp.float32)
  area, _, _, mu20, mu02, mu11 = _moments(cf)
  safe = jnp.maximum(area, 1.0)
  a, b, h = mu20 / safe, mu02 / safe, mu11 / safe
  root = jnp.sqrt(((a - b) / 2) ** 2 + h * h)
  minor = jnp.sqrt(12.0 * jnp.maximum((a + b) / 2 - root, 0.0))
  major = jnp.sqrt(12.0 * ((a + b) / 2 + root))
  ring = morphology.dilate(c, (7, 7)) & ~c
  attached = jnp.sum(ring & tube)
  rf = ring.astype(jnp.float32)
  ring_level = jnp.sum(g * rf) / jnp.maximum(jnp.sum(rf), 1.0)
  metal = jnp.sum(g * cf) / safe
  w2 = width_px * width_px
  ok = ((area >= AREA_WIDTHS2[0] * w2) & (area <= AREA_WIDTHS2[1] * w2)
        & (minor >= MINOR_WIDTHS[0] * width_px) & (minor <= MINOR_WIDTHS[1] * width_px)
        & (major <= MAX_ELONGATION * jnp.maximum(minor, 1e-3))
        & (attached >= ATTACH_WIDTHS * width_px) & (metal - ring_level >= contrast))
  return jnp.where(ok, area, -jnp.inf)


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'width_px'))
def _measure(frame, background, tissue_angle_deg, *, closing_px, probe_px, width_px):
  g = gray(frame)
  if background is None:
    new = jnp.ones(g.shape, bool)
    brighter = darker = new
    tau = jnp.float32(0.0)
  else:
    b = gray(background)
    d = jnp.max(jnp.abs(jnp.asarray(frame, jnp.float32) - jnp.asarray(background, jnp.float32)), axis=-1)
    tau = jnp.maximum(NOISE_FACTOR * _quantile(_hist(d[::2, ::2], jnp.ones(d[::2, ::2].shape)), 0.5),
                      NOISE_FLOOR)
    new = d > tau
    brighter, darker = g > b + 2.0 * tau, g < b - tau
  hist = _hist(g[::2, ::2], new[::2, ::2])
  split, mu0, mu1 = _otsu(hist)
  if background is None:
    # Without a plate the scene is the histogram's mode: the electrode split is the Otsu split of
    # the levels above it (scene against metal), the tube what lies below the first split and the mode.
    mode = jnp.argmax(hist).astype(jnp.float32)
    levels = jnp.arange(256, dtype=jnp.float32)
    low = jnp.minimum(split, mode)
    split, _, mu1 = _otsu(jnp.where(levels > mode, hist, 0.0))
    mu0 = mode
    darker = g < low
  bright = new & (g > split) & brighter
  tube = new & (g <= split) & darker
  binary = morphology.clear_border(bright)
  closed = morphology.closing(binary, (closing_px, closing_px))
  probed = morphology.opening(closed, (probe_px, probe_px))
  contrast = _contrast_floor(tau, mu0, mu1)
  mask, score = morphology.best_marked_component(
      probed, closed, lambda c: _plausibility(c, g, tube, float(width_px), contrast))
  valid = score > 0
  # The metal level: a low quantile of the interior's levels (the rim's antialiasing left out), the
  # dark side of the metal's shading, so that fully covered pixels weigh 1.
  # (Every second row and column: a full-frame histogram's scatter costs more than the rest of the
  # reading.)
  interior = morphology.erode(mask, (3, 3))[::2, ::2]
  hist = _hist(g[::2, ::2], interior)
  hi = jnp.where(jnp.sum(hist) > 0, _quantile(hist, METAL_QUANTILE), mu1)
  default = mu0 if background is None else b  # without a plate: the scene's mode
  if background is not None:
    # The electrode's outline at OUTLINE_COVERAGE against the plate: the scattered pixels that the
    # scene's own motion (a stage moving against its plate) brightens past the candidates' low floor
    # (2 tau over the plate), which the closing may have joined to the electrode, fall away.
    mask = mask & (g - b > OUTLINE_COVERAGE * (hi - b))
  bg = local_background(g, mask, default, tube)
  coverage = jnp.clip((g - bg) / jnp.maximum(hi - bg, 1.0), 0.0, 1.0)
  weights = jnp.where(morphology.dilate(mask, (3, 3)), coverage, 0.0)
  return _result(weights, mask, valid, tissue_angle_deg, split, hi)


def _result(weights, mask, valid, tissue_angle_deg, threshold, metal):
  theta, _, centroid = orientation_deg(weights)
  nan = jnp.float32(jnp.nan)
  return TipAngle(angle_deg=jnp.where(valid, fold_deg(theta - tissue_angle_deg), nan).astype(jnp.float32),
                  axis_deg=jnp.where(valid, theta, nan).astype(jnp.float32), valid=valid,
                  area_px=jnp.sum(mask, dtype=jnp.int32), centroid_xy=centroid,
                  threshold=jnp.float32(threshold), metal_level=jnp.float32(metal))


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'threshold'))
def electrode_mask(frame: jax.Array, *, closing_px: int, probe_px: int, threshold: float = THRESHOLD) -> jax.Array:
  """The paper's steps: the largest probed component of gray > `threshold` * 255 away from the
  border, (H, W) bool, from an (H, W, 3) RGB uint8 frame."""
  binary = gray(frame) > threshold * 255.0
  binary = morphology.clear_border(binary)
  closed = morphology.closing(binary, (closing_px, closing_px))
  probed = morphology.opening(closed, (probe_px, probe_px))
  return morphology.largest_marked_component(probed, closed)


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'threshold', 'edge_ramp'))
def _measure_paper(frame, tissue_angle_deg, *, closing_px, probe_px, threshold, edge_ramp):
  mask = electrode_mask(frame, closing_px=closing_px, probe_px=probe_px, threshold=threshold)
  valid = jnp.any(mask)
  lo, hi = (0.0, 1.0) if edge_ramp is None else edge_ramp
  if edge_ramp is None:
    weights = mask
  else:
    g = gray(frame)
    bg = local_background(g, mask, lo)
    coverage = jnp.clip((g - bg) / jnp.maximum(hi - bg, 1.0), 0.0, 1.0)
    weights = jnp.where(morphology.dilate(mask, (3, 3)), coverage, 0.0)
  return _result(weights, mask, valid, tissue_angle_deg, threshold * 255.0, hi)


# --------------------------------------------------------------------------------------------------
# Entry points.


def _ramp(edge_ramp):
  if edge_ramp is None:
    return None
  lo, hi = (float(v) for v in edge_ramp)
  if not hi > lo:
    raise ValueError(f'edge_ramp needs lo < hi, got {edge_ramp}')
  return (lo, hi)


def _static(frame0, background, mm_per_px, method, electrode_width_mm, closing_mm, probe_fraction):
  """Static sizes (closing, probe, width px) of a reading, the width measured from frame0 when not given."""
  if method not in METHODS:
    raise ValueError(f'tip_angle method must be one of {METHODS}, got {method!r}')
  if electrode_width_mm is None:
    electrode_width_mm = (ELECTRODE_WIDTH_MM if method == 'paper' else
                          electrode_width({}, mm_per_px, measure_width_px(np.asarray(frame0), background))[0])
  closing_px, probe_px = sizes_px(mm_per_px, electrode_width_mm=float(electrode_width_mm), closing_mm=closing_mm,
                                  probe_fraction=probe_fraction)
  return closing_px, probe_px, max(1, int(round(float(electrode_width_mm) / mm_per_px)))


def tip_angle(frame: jax.Array, tissue_angle_deg: float | jax.Array, mm_per_px: float,
              background: jax.Array | None = None, *, method: str = 'measured',
              electrode_width_mm: float | None = None, closing_mm: float = CLOSING_MM,
              probe_fraction: float = PROBE_FRACTION, threshold: float = THRESHOLD,
              edge_ramp: tuple[float, float] | None = EDGE_RAMP) -> TipAngle:
  """Tip angle of one frame.

  Args:
    frame: (H, W, 3) uint8 RGB.
    tissue_angle_deg: phantom surface orientation phi (degrees, same convention as theta).
    mm_per_px: camera scale (static: sets the structuring elements).
    background: (H, W, 3) uint8 RGB empty scene of the recording, or None (every pixel is new).
    method: 'measured' (module docstring) or 'paper' (fixed `threshold` and `edge_ramp`).
    electrode_width_mm: tip electrode diameter; None: measured from this frame against the plate
      (`measure_width_px`; the stage measures it once per sequence, `electrode_width`), 2 mm where
      that fails or for 'paper'.
    closing_mm: side of the closing square.
    probe_fraction: probe side as a fraction of width / sqrt(2) (margin for the antialiased rim).
    threshold, edge_ramp: 'paper' only: binarisation level as a fraction of 255 (paper: 0.6), and
      the (lo, hi) gray levels of its coverage weights (None: the binary region's moments).
  Returns:
    TipAngle (scalars); area_px counts the electrode mask, centroid_xy is the moments' centroid.
  """
  sizes = _static(frame, background, mm_per_px, method, electrode_width_mm, closing_mm, probe_fraction)
  phi = jnp.float32(tissue_angle_deg)
  if method == 'paper':
    return _measure_paper(frame, phi, closing_px=sizes[0], probe_px=sizes[1], threshold=float(threshold),
                          edge_ramp=_ramp(edge_ramp))
  return _measure(frame, None if background is None else jnp.asarray(background), phi, closing_px=sizes[0],
                  probe_px=sizes[1], width_px=sizes[2])


def tip_angles(frames: jax.Array, tissue_angle_deg: float | jax.Array, mm_per_px: float,
               background: jax.Array | None = None, **kwargs) -> TipAngle:
  """`tip_angle` over (T, H, W, 3) frames with `lax.map` (one frame's buffers live at a time); keyword
  arguments as `tip_angle` (a width not given is measured on the first frame).

  Returns TipAngle with leading axis T.
  """
  method = kwargs.pop('method', 'measured')
  threshold = float(kwargs.pop('threshold', THRESHOLD))
  edge_ramp = _ramp(kwargs.pop('edge_ramp', EDGE_RAMP))
  sizes = _static(np.asarray(frames[0]), background, mm_per_px, method, kwargs.pop('electrode_width_mm', None),
                  kwargs.pop('closing_mm', CLOSING_MM), kwargs.pop('probe_fraction', PROBE_FRACTION))
  if kwargs:
    raise TypeError(f'tip_angles: unknown arguments {sorted(kwargs)}')
  phi = jnp.float32(tissue_angle_deg)
  frames = jnp.asarray(frames)
  if method == 'paper':
    return _map_paper(frames, phi, closing_px=sizes[0], probe_px=sizes[1], threshold=threshold, edge_ramp=edge_ramp)
  bg = None if background is None else jnp.asarray(background)
  return _map(frames, bg, phi, closing_px=sizes[0], probe_px=sizes[1], width_px=sizes[2])


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'width_px'))
def _map(frames, background, phi, *, closing_px, probe_px, width_px):
  return jax.lax.map(lambda f: _measure(f, background, phi, closing_px=closing_px, probe_px=probe_px,
                                        width_px=width_px), frames)


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'threshold', 'edge_ramp'))
def _map_paper(frames, phi, *, closing_px, probe_px, threshold, edge_ramp):
  return jax.lax.map(lambda f: _measure_paper(f, phi, closing_px=closing_px, probe_px=probe_px, threshold=threshold,
                                              edge_ramp=edge_ramp), frames)
