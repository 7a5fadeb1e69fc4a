"""Tip angle from the tip electrode's silhouette, in pure JAX.

Pipeline (the paper's §II-C):
  1. gray = 0.299 R + 0.587 G + 0.114 B (ITU-R 601, as MATLAB's rgb2gray and OpenCV's RGB2GRAY);
  2. binary = gray > `threshold` * 255 (paper: 0.6);
  3. bright structures touching the image border are removed (reconstruction by dilation from the
     border, `morphology.clear_border`);
  4. a closing with a small rectangle (`closing_mm`) fills holes and cracks in the electrode;
  5. the probe: an opening with a square of side `probe_fraction * electrode_width / sqrt(2)`. A
     rectangle aligned with the image axes only fits the 4 mm x 2 mm electrode when the electrode is
     near-axis-aligned; a square of side w / sqrt(2) fits inside a w-wide bar at *every* orientation
     (its extent across any direction is at most side * sqrt(2)), while the 1 mm ring electrodes and
     anything thinner than the square are removed. Like every rectangle here, the square is built by
     structuring-element decomposition (two lines, each a chain of ~log2(side) two-point elements);
  6. the components of the closed mask that contain a probe survivor are restored whole
     (reconstruction by dilation), because the opening itself cuts the corners of a tilted bar;
     the largest is the tip electrode;
  7. orientation of the ellipse with the same second moments; theta = atan2(-dy, dx) of its major
     axis (x right, y down, counter-clockwise positive on screen), folded into (-90, 90]. By default
     the moments weight each pixel of the kept electrode and its 1-pixel rim by its estimated
     coverage, clip((gray - bg) / (hi - bg), 0, 1), with hi = `edge_ramp[1]` the gray level of fully
     covered metal and bg each pixel's scene level: the mean of the ring 2-3 px outside the
     electrode nearby (`local_background`; `edge_ramp[0]` where there is none). The binary mask of a
     ~45 x 23 px electrode has a staircase rim that tilts its moments by up to ~2 deg near the image
     axes; the coverage weights recover the antialiased edge, and the local scene level keeps a
     light backdrop's rim from weighing in (tests/test_tip_angle.py, two simulated sequences near
     the horizontal: median error 0.03 deg and at most 0.21 deg, against 0.23 deg and 1.95 deg for
     the binary region). `edge_ramp=None` gives the paper's moments of the binary region (MATLAB
     regionprops);
  8. angle relative to the tissue: wrap(theta - tissue_angle_deg) into (-90, 90].

Structuring-element sizes are derived from `mm_per_px` outside the jitted core, so sequences whose
scales round to the same pixel sizes share one compilation.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from cforce.preprocess import color, morphology

THRESHOLD = 0.6
ELECTRODE_WIDTH_MM = 2.0
ELECTRODE_LENGTH_MM = 4.0
CLOSING_MM = 0.3
PROBE_FRACTION = 0.9
# Gray levels: the scene around the electrode where none is seen nearby, fully covered metal
# (cforce.data.sim's brightness budget: backdrop and phantom <~150 with the phantom's centre near 124,
# metal >~180).
EDGE_RAMP = (120.0, 200.0)
DARK_LEVEL = 100.0      # below it a pixel next to the electrode is the tube, not the scene
BACKGROUND_WINDOW = 9   # px: the neighbourhood over which a rim pixel's scene level is averaged


@dataclasses.dataclass(frozen=True)
class TipAngle:
  """Result for one frame (arrays are scalars, or carry leading batch axes).

  Attributes:
    angle_deg: float32 tip angle relative to the tissue, degrees in (-90, 90]; 0 when not valid.
    axis_deg: float32 orientation theta of the electrode's major axis in the image, (-90, 90].
    valid: bool, False when no electrode survived the probe.
    area_px: int32 pixel area of the kept electrode.
    centroid_xy: (2,) float32 electrode centroid (x, y) in pixels (of the moments' weights).
  """
  angle_deg: jax.Array
  axis_deg: jax.Array
  valid: jax.Array
  area_px: jax.Array
  centroid_xy: jax.Array


jax.tree_util.register_dataclass(
    TipAngle, data_fields=['angle_deg', 'axis_deg', 'valid', 'area_px', 'centroid_xy'], meta_fields=[])


def fold_deg(a: jax.Array) -> jax.Array:
  """Folds angles in degrees into (-90, 90]."""
  return 90.0 - jnp.mod(90.0 - a, 180.0)


gray = color.rgb_to_gray


def orientation_deg(mask: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Second-moment orientation of a bool (H, W) region, or of float (H, W) pixel weights.

  Returns:
    (theta degrees in (-90, 90] of the major axis, atan2(-dy, dx) convention; area (sum of weights)
     int32, rounded; centroid (x, y) float32). theta is 0 for an empty region.
  """
  m = jnp.asarray(mask, jnp.float32)
  h, w = m.shape
  ys = jnp.arange(h, dtype=jnp.float32)[:, None]
  xs = jnp.arange(w, dtype=jnp.float32)[None, :]
  area = jnp.sum(m)
  safe = jnp.maximum(area, 1.0)
  cx = jnp.sum(m * xs) / safe
  cy = jnp.sum(m * ys) / safe
  dx, dy = xs - cx, ys - cy
  mu20 = jnp.sum(m * dx * dx)
  mu02 = jnp.sum(m * dy * dy)
  mu11 = jnp.sum(m * dx * dy)
  # Major axis direction (cos a, sin a) in (x, y-down) pixels; theta = atan2(-dy, dx) = -a.
  a = 0.5 * jnp.arctan2(2.0 * mu11, mu20 - mu02)
  theta = fold_deg(-jnp.degrees(a))
  return theta, jnp.round(area).astype(jnp.int32), jnp.stack([cx, cy])


def sizes_px(mm_per_px: float, *, electrode_width_mm: float = ELECTRODE_WIDTH_MM, closing_mm: float = CLOSING_MM,
             probe_fraction: float = PROBE_FRACTION) -> tuple[int, int]:
  """(closing side, probe side) in pixels for a camera scale (mm per pixel)."""
  if not mm_per_px > 0:
    raise ValueError(f'mm_per_px must be positive, got {mm_per_px}')
  closing = max(1, int(round(closing_mm / mm_per_px)))
  probe = max(1, int(math.floor(probe_fraction * electrode_width_mm / mm_per_px / math.sqrt(2.0))))
  return closing, probe


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'threshold'))
def electrode_mask(frame: jax.Array, *, closing_px: int, probe_px: int, threshold: float = THRESHOLD) -> jax.Array:
  """Steps 1-6: the tip electrode's pixels, (H, W) bool, from an (H, W, 3) RGB uint8 frame."""
  binary = gray(frame) > threshold * 255.0
  binary = morphology.clear_border(binary)
  closed = morphology.closing(binary, (closing_px, closing_px))
  probed = morphology.opening(closed, (probe_px, probe_px))
  return morphology.largest_marked_component(probed, closed)


def local_background(g: jax.Array, mask: jax.Array, default: float) -> jax.Array:
  """(H, W) float32: each pixel's scene level, the mean gray of the ring 2-3 px outside `mask`
  within BACKGROUND_WINDOW px of it, dark pixels (the tube, below DARK_LEVEL) left out; `default`
  where the window holds none of the ring."""
  ring = morphology.dilate(mask, (7, 7)) & ~morphology.dilate(mask, (3, 3)) & (g > DARK_LEVEL)
  w = ring.astype(jnp.float32)

  def box_sum(x):  # separable: a column sum, then a row sum (2k adds a pixel instead of k²)
    x = jax.lax.reduce_window(x, 0.0, jax.lax.add, (BACKGROUND_WINDOW, 1), (1, 1), 'SAME')
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, BACKGROUND_WINDOW), (1, 1), 'SAME')

  total, count = box_sum(g * w), box_sum(w)
  return jnp.where(count > 0, total / jnp.maximum(count, 1.0), default)


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'threshold', 'edge_ramp'))
def _measure(frame, tissue_angle_deg, *, closing_px, probe_px, threshold, edge_ramp):
  mask = electrode_mask(frame, closing_px=closing_px, probe_px=probe_px, threshold=threshold)
  valid = jnp.any(mask)
  if edge_ramp is None:
    weights = mask
  else:
    g = gray(frame)
    lo, hi = edge_ramp
    bg = local_background(g, mask, lo)
    coverage = jnp.clip((g - bg) / jnp.maximum(hi - bg, 1.0), 0.0, 1.0)
    weights = jnp.where(morphology.dilate(mask, (3, 3)), coverage, 0.0)
  theta, _, centroid = orientation_deg(weights)
  area = jnp.sum(mask, dtype=jnp.int32)
  angle = jnp.where(valid, fold_deg(theta - tissue_angle_deg), 0.0).astype(jnp.float32)
  return TipAngle(angle_deg=angle, axis_deg=theta.astype(jnp.float32), valid=valid, area_px=area,
                  centroid_xy=centroid)


def tip_angle(frame: jax.Array, tissue_angle_deg: float | jax.Array, mm_per_px: float, *,
              threshold: float = THRESHOLD, electrode_width_mm: float = ELECTRODE_WIDTH_MM,
              closing_mm: float = CLOSING_MM, probe_fraction: float = PROBE_FRACTION,
              edge_ramp: tuple[float, float] | None = EDGE_RAMP) -> TipAngle:
  """Tip angle of one frame.

  Args:
    frame: (H, W, 3) uint8 RGB.
    tissue_angle_deg: phantom surface orientation phi (degrees, same convention as theta).
    mm_per_px: camera scale (static: sets the structuring elements).
    threshold: binarisation level as a fraction of 255 (paper: 0.6).
    electrode_width_mm: tip electrode diameter (paper: 2 mm; its length is 4 mm).
    closing_mm: side of the closing square.
    probe_fraction: probe side as a fraction of electrode_width / sqrt(2) (margin for the
      antialiased rim the threshold trims).
    edge_ramp: (lo, hi) gray levels of the coverage weights in the moments (module docstring, step
      7); None for the binary region's moments.
  Returns:
    TipAngle (scalars); area_px counts the binary electrode mask, centroid_xy is the moments' centroid.
  """
  closing_px, probe_px = sizes_px(mm_per_px, electrode_width_mm=electrode_width_mm, closing_mm=closing_mm,
                                  probe_fraction=probe_fraction)
  return _measure(frame, jnp.float32(tissue_angle_deg), closing_px=closing_px, probe_px=probe_px,
                  threshold=float(threshold), edge_ramp=_ramp(edge_ramp))


def _ramp(edge_ramp):
  if edge_ramp is None:
    return None
  lo, hi = (float(v) for v in edge_ramp)
  if not hi > lo:
    raise ValueError(f'edge_ramp needs lo < hi, got {edge_ramp}')
  return (lo, hi)


def tip_angles(frames: jax.Array, tissue_angle_deg: float | jax.Array, mm_per_px: float, **kwargs) -> TipAngle:
  """`tip_angle` over (T, H, W, 3) frames with `lax.map` (one frame's buffers live at a time); keyword
  arguments as `tip_angle`.

  Returns TipAngle with leading axis T.
  """
  threshold = float(kwargs.pop('threshold', THRESHOLD))
  edge_ramp = _ramp(kwargs.pop('edge_ramp', EDGE_RAMP))
  closing_px, probe_px = sizes_px(mm_per_px, **kwargs)
  phi = jnp.float32(tissue_angle_deg)
  return _map(jnp.asarray(frames), phi, closing_px=closing_px, probe_px=probe_px, threshold=threshold,
              edge_ramp=edge_ramp)


@functools.partial(jax.jit, static_argnames=('closing_px', 'probe_px', 'threshold', 'edge_ramp'))
def _map(frames, phi, *, closing_px, probe_px, threshold, edge_ramp):
  return jax.lax.map(
      lambda f: _measure(f, phi, closing_px=closing_px, probe_px=probe_px, threshold=threshold,
                         edge_ramp=edge_ramp), frames)
