"""The catheter's centerline, traced from the tip electrode along the foreground mask, in pure JAX.

The force at the tip shows in how the whole distal section bends: a tendon-driven section is a few
joint angles and a slide in the sheath, the shape of one curve. This stage reads that curve off each
frame at full resolution as a short per-frame vector, and needs no ground truth (any rig whose
catheter has a bright tip electrode on a darker tube).

Tracing (one frame):
  1. start at the tip electrode (`cforce.preprocess.tip_angle`: its weighted centroid and the
     orientation of its major axis). Of the two directions along that axis, the proximal one is where
     the tube continues: the darker of the two short segments `probe_mm` beyond the electrode's ends
     (the tube is the darkest object in the scene; beyond the tip lies background or phantom);
  2. march proximally in steps of `step_mm`: predict the next point straight ahead, sample the mask
     (bilinear) across the direction of travel over ±`half_width_mm`, keep the run of foreground that
     contains the predicted point, and move the point to that run's centroid. Only the contiguous run
     counts, so a foreground blob beside the tube (the phantom while ViBe still learns it) does not
     pull the line. Where no run is found ahead (the sheath, which belongs to the background plate)
     the trace ends for good;
  3. the tube's pixels are the foreground within `half_width_mm` of the traced line. Their centroid
     in bands of distance r_k ± `band_mm`/2 from the electrode's centroid (r_k = `arc_mm`) averages
     hundreds of pixels each, far finer than any one cross-section or the binary mask's staircase.
     On a straight tube the band's centroid sits at r − w²/(24 r) along the axis (w the tube's width).

Descriptor (`features`, K = len(arc_mm)), relative to the tissue like the tip angle:
  bend_k   direction of the chord from band k−1's centroid to band k's (band −1: the electrode's
           centroid), relative to the electrode's proximal axis, rad in (−π, π], counter-clockwise on
           screen positive: the cumulative bending between the tip and r_k;
  x_k, y_k band k's centroid relative to the electrode's centroid, mm, in the tissue's frame (x along
           the surface, y along its normal, up on screen); a band with no tube (beyond the sheath)
           takes the point on the electrode's axis;
  length   the tube's area over its width, mm: the visible length, which the slide in the sheath moves;
  tip_x, tip_y  the electrode's centroid in the tissue's frame, mm from the image's top-left corner;
  found    1 where a tip electrode was detected, else 0 (every entry is then 0).

Accuracy and cost: on a drawn tube (tests/test_centerline.py) the bends are exact to 0.3° and the
points to 0.03 mm; on simulated frames the ViBe mask's descriptor is within about 0.1° and 0.005 mm of
the true mask's (`tools/probe_shape.py` measures it per seed). It runs over every pixel of the frame
(the distance to the traced line and the bands): 0.1–0.3 s per 640 x 480 frame on a 2-core CPU.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cforce.preprocess import color

ARC_MM = (4.0, 7.0, 10.0, 13.0, 16.0, 19.0, 22.0, 25.0, 28.0, 31.0, 34.0, 37.0)
STEP_MM = 1.0
MAX_LENGTH_MM = 42.0
HALF_WIDTH_MM = 1.6
PROBE_MM = (0.5, 1.5)
ELECTRODE_LENGTH_MM = 4.0
MIN_RUN_MM = 0.6
BAND_MM = 3.0  # width of the distance bands whose tube centroids make the descriptor
TUBE_RADIUS_MM = 1.0  # a foreground run narrower than this across the tube (2 mm) is not the tube


def feature_names(arc_mm: Sequence[float] = ARC_MM) -> tuple[str, ...]:
  """Names of the `features` columns, in order."""
  k = len(arc_mm)
  return (tuple(f'bend_{i}' for i in range(k)) + tuple(f'x_{i}' for i in range(k)) +
          tuple(f'y_{i}' for i in range(k)) + ('length', 'tip_x', 'tip_y', 'found'))


def num_features(arc_mm: Sequence[float] = ARC_MM) -> int:
  return 3 * len(arc_mm) + 4


def _sample(image: jax.Array, xy: jax.Array) -> jax.Array:
  """Bilinear samples of (H, W) `image` at (..., 2) points (x, y) px; 0 outside the image."""
  return jax.scipy.ndimage.map_coordinates(image, [xy[..., 1], xy[..., 0]], order=1, mode='constant', cval=0.0)


def _unit(v: jax.Array) -> jax.Array:
  return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _contiguous_run(values: jax.Array) -> jax.Array:
  """(2W+1,) samples across the tube -> (2W+1,) 0/1 weights of the run of values > 0.5 that
  contains the centre sample (all zero when the centre is background)."""
  on = (values > 0.5).astype(jnp.float32)
  c = values.shape[0] // 2
  right = jnp.cumprod(on[c:])
  left = jnp.cumprod(on[:c + 1][::-1])[::-1]
  return jnp.concatenate([left[:-1], right])


@functools.partial(jax.jit, static_argnames=('step_px', 'num_steps', 'half_width_px', 'min_run_px'))
def _trace(mask: jax.Array, start: jax.Array, direction: jax.Array, *, step_px: float, num_steps: int,
           half_width_px: int, min_run_px: float) -> tuple[jax.Array, jax.Array]:
  """(num_steps + 1, 2) points from `start` along the mask, and (num_steps,) bool 'on the tube'."""
  offsets = jnp.arange(-half_width_px, half_width_px + 1, dtype=jnp.float32)
  m = mask.astype(jnp.float32)

  def body(carry, _):
    p, d, lost = carry
    ahead = p + step_px * d
    n = jnp.stack([-d[1], d[0]])
    values = _sample(m, ahead[None, :] + offsets[:, None] * n[None, :])
    run = _contiguous_run(values) * values
    width = jnp.sum(run)
    on = (~lost) & (width >= min_run_px)
    shift = jnp.where(on, jnp.sum(run * offsets) / jnp.maximum(width, 1e-6), 0.0)
    nxt = ahead + shift * n
    new_d = jnp.where(on, _unit(nxt - p), d)
    return (nxt, new_d, lost | ~on), (nxt, on)

  (_, _, _), (points, on) = jax.lax.scan(body, (start, _unit(direction), jnp.array(False)), None,
                                         length=num_steps)
  return jnp.concatenate([start[None], points]), on


def _distance_to_polyline(xy: jax.Array, points: jax.Array) -> jax.Array:
  """(H, W) distance in px of every pixel centre (H, W, 2) to the polyline (N, 2)."""
  a, b = points[:-1], points[1:]
  ab = b - a
  def seg(d_min, k):
    ap = xy - a[k]
    u = jnp.clip(jnp.sum(ap * ab[k], -1) / jnp.maximum(jnp.sum(ab[k] * ab[k]), 1e-9), 0.0, 1.0)
    d = jnp.linalg.norm(ap - u[..., None] * ab[k], axis=-1)
    return jnp.minimum(d_min, d), None
  init = jnp.full(xy.shape[:-1], jnp.inf, jnp.float32)
  return jax.lax.scan(seg, init, jnp.arange(a.shape[0]))[0]


@functools.partial(jax.jit, static_argnames=('mm_per_px', 'arc_mm', 'step_mm', 'max_length_mm',
                                             'half_width_mm', 'probe_mm', 'electrode_length_mm', 'min_run_mm',
                                             'band_mm'))
def features(frame: jax.Array, mask: jax.Array, tip_centroid_xy: jax.Array, tip_axis_deg: jax.Array,
             tip_valid: jax.Array, tissue_angle_deg: jax.Array, *, mm_per_px: float,
             arc_mm: tuple[float, ...] = ARC_MM, step_mm: float = STEP_MM,
             max_length_mm: float = MAX_LENGTH_MM, half_width_mm: float = HALF_WIDTH_MM,
             probe_mm: tuple[float, float] = PROBE_MM, electrode_length_mm: float = ELECTRODE_LENGTH_MM,
             min_run_mm: float = MIN_RUN_MM, band_mm: float = BAND_MM) -> jax.Array:
  """The centerline descriptor of one frame (module docstring), (3K + 4,) float32.

  Args:
    frame: (H, W, 3) uint8 RGB.
    mask: (H, W) bool foreground (ViBe) at the frame's resolution.
    tip_centroid_xy, tip_axis_deg, tip_valid: the tip electrode of `tip_angle.tip_angle` (px, degrees
      in the atan2(−dy, dx) convention, bool).
    tissue_angle_deg: the phantom surface's orientation, same convention.
    mm_per_px: camera scale (static).
  """
  to_px = 1.0 / mm_per_px
  a = jnp.deg2rad(tip_axis_deg)
  u = jnp.stack([jnp.cos(a), -jnp.sin(a)])  # the axis in (x right, y down) px
  half = 0.5 * electrode_length_mm * to_px
  gray = color.rgb_to_gray(frame)
  seg = jnp.linspace(half + probe_mm[0] * to_px, half + probe_mm[1] * to_px, 5)[:, None]
  c = jnp.asarray(tip_centroid_xy, jnp.float32)
  dark_plus = jnp.mean(_sample(gray, c + seg * u))
  dark_minus = jnp.mean(_sample(gray, c - seg * u))
  proximal = jnp.where(dark_plus <= dark_minus, u, -u)
  points, on = _trace(mask, c + half * proximal, proximal, step_px=step_mm * to_px,
                      num_steps=int(math.ceil((max_length_mm - electrode_length_mm) / step_mm)),
                      half_width_px=max(1, int(round(half_width_mm * to_px))), min_run_px=min_run_mm * to_px)
  steps_on = jnp.sum(jnp.cumprod(on.astype(jnp.float32))).astype(jnp.int32)
  # The tube's pixels: foreground within the tube's half-width (+ margin) of the traced line, up to
  # where the trace left the foreground. Their centroids in bands of distance from the electrode's
  # centroid average hundreds of pixels each: far finer than any one cross-section.
  h, w = mask.shape
  xy = jnp.stack(jnp.meshgrid(jnp.arange(w, dtype=jnp.float32), jnp.arange(h, dtype=jnp.float32)), -1)
  line = jnp.concatenate([c[None], points])
  last = jnp.arange(line.shape[0]) <= steps_on + 1
  line = jnp.where(last[:, None], line, line[jnp.minimum(steps_on + 1, line.shape[0] - 1)])
  near = _distance_to_polyline(xy, line) <= half_width_mm * to_px
  tube = (mask & near).astype(jnp.float32)
  r = jnp.linalg.norm(xy - c, axis=-1) * mm_per_px
  at = jnp.asarray(arc_mm, jnp.float32)
  band = (jnp.abs(r[None] - at[:, None, None]) <= 0.5 * band_mm) * tube[None]  # (K, H, W)
  count = jnp.sum(band, axis=(1, 2))
  centroid = jnp.einsum('khw,hwc->kc', band, xy) / jnp.maximum(count, 1.0)[:, None]
  centroid = jnp.where(count[:, None] > 0, centroid, c + at[:, None] * to_px * proximal)
  # Bending: the direction of each chord between consecutive band centroids, relative to the axis.
  prev = jnp.concatenate([c[None], centroid[:-1]])
  chord = centroid - prev
  chord_angle = jnp.arctan2(-chord[:, 1], chord[:, 0])
  axis_angle = jnp.arctan2(-proximal[1], proximal[0])
  bend = jnp.angle(jnp.exp(1j * (chord_angle - axis_angle)))
  # Positions relative to the electrode's centroid, mm, rotated into the tissue's frame.
  phi = jnp.deg2rad(tissue_angle_deg)
  rot = jnp.array([[jnp.cos(phi), jnp.sin(phi)], [-jnp.sin(phi), jnp.cos(phi)]])

  def local(p):
    return jnp.stack([p[..., 0], -p[..., 1]], axis=-1) * mm_per_px @ rot.T

  rel = local(centroid - c)
  length = jnp.sum(tube) * mm_per_px ** 2 / (2.0 * TUBE_RADIUS_MM)
  out = jnp.concatenate([bend, rel[:, 0], rel[:, 1], jnp.stack([length]), local(c), jnp.ones(1)])
  return jnp.where(tip_valid, out, 0.0).astype(jnp.float32)


def true_features(joints_px: np.ndarray, tissue_angle_deg: float, mm_per_px: float,
                  arc_mm: Sequence[float] = ARC_MM, step_mm: float = STEP_MM) -> np.ndarray:
  """The descriptor's bend and position entries (3K,) computed from a true joint chain (6, 2) px
  (sheath exit ... tip end, as the simulator's truth.npz `joints_px`): the reference that the traced
  descriptor's accuracy is measured against."""
  pts = np.asarray(joints_px, np.float64)[::-1]  # tip end first
  seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
  arc = np.concatenate([[0.0], np.cumsum(seg)]) * mm_per_px
  # Beyond the sheath exit the straight shaft continues inside the sheath.
  far = pts[-1] + (pts[-1] - pts[-2]) / max(seg[-1], 1e-9) * 100.0 / mm_per_px
  pts = np.concatenate([pts, far[None]])
  arc = np.concatenate([arc, [arc[-1] + 100.0]])
  at = np.asarray(arc_mm, np.float64)

  def resample(s):
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], -1)

  h = 0.5 * step_mm
  tangent = resample(at + h) - resample(np.maximum(at - h, 0.0))
  axis = pts[1] - pts[0]
  ta = np.arctan2(-tangent[:, 1], tangent[:, 0])
  aa = math.atan2(-axis[1], axis[0])
  bend = np.angle(np.exp(1j * (ta - aa)))
  phi = math.radians(tissue_angle_deg)
  rel = (resample(at) - pts[0]) * mm_per_px
  rel_up = np.stack([rel[:, 0], -rel[:, 1]], -1)
  rot = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi), math.cos(phi)]])
  local = rel_up @ rot.T
  return np.concatenate([bend, local[:, 0], local[:, 1]]).astype(np.float32)
