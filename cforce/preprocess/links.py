"""The catheter's joint bending, read off the tube's sub-pixel edges on the gray frame (numpy).

A tendon-driven distal section is a short chain of nearly straight links joined by flexible parts
(the pseudo-rigid-body model); the force at the tip lives in how much each joint bends. A linear
model on the true joint angles is twice as accurate as one on the tip angle and the shape image's
moments, but only if the angles are read to a few hundredths of a degree: white noise of 0.1° on
them already loses that gain. The binary ViBe mask cannot give that; the tube's edges on the gray
image can: the tube is the darkest object in the scene, 2 mm (~22 px) wide with antialiased
edges, and a straight stretch of 5 mm holds ~100 sub-pixel edge samples per side.

Reading (one frame):
  1. start at the tip electrode (`cforce.preprocess.tip_angle`: its centroid and major axis); the
     proximal direction is the darker side beyond the electrode (the tube continues there);
  2. coarse trace: march proximally in `COARSE_STEP_MM` steps; at each step a gray profile across
     the direction of travel (±`COARSE_HALF_MM`) must hold a dark run `TUBE_MM` wide (±25 %) at least
     `MIN_CONTRAST` levels below the scene on both sides; the point moves to the run's centre. Ring
     electrodes (bright) and the sheath (wider) fail the test; the trace ends after 2 mm without one;
  3. refinement: profiles every `FINE_STEP_MM` of arc along the coarse line (samples 1/4 px apart,
     interpolated bilinearly); each edge is found where the profile crosses half-way between the
     tube's darkest level and that side's scene level, and placed by the area under its ramp within
     ±`EDGE_REACH_PX` (exact at any sub-pixel phase); the centre point lies between the two edges;
  4. each window of arc distance from the electrode's centroid (`windows_mm`, a straight stretch of
     one link) gets the orientation of a robust line fit to its centre points (principal axis,
     points beyond 3 robust σ from the line dropped, three rounds).

The electrode's own axis is the mean of its moments' axis (`tip_angle`) and the line through the
centres of its sub-pixel edges (the same profiles, bright run, between `ELECTRODE_SPAN_MM`).

Descriptor (`read`, K windows -> K + 1 values, radians): the electrode's bending against window 0,
window k−1's against window k, and window K−1's orientation relative to the tissue folded into
(−π/2, π/2] (the section's overall attitude, as the tip angle is the electrode's). Counter-clockwise
on screen is positive, as for the tip angle. The default windows are the straight stretches of the
simulated catheter's two long links (its 30 mm section, cforce.data.sim.mechanics: joints 2.5, 14.5
and 25 mm from the electrode's centroid, each with its flexible part around it); another catheter
names its own.

Accuracy (tests/test_links.py, and per simulated seed against the simulator's joint chain): on
simulated frames the windows' orientations are within about 0.02° (median) of the true links'. Cost:
~40 ms per 640 x 480 frame on a 2-core CPU.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

WINDOWS_MM = ((5.5, 11.5), (17.5, 22.5))
TUBE_MM = 2.0
ELECTRODE_LENGTH_MM = 4.0
PROBE_MM = (0.5, 1.5)          # beyond the electrode's ends: where the darker side is looked for
COARSE_STEP_MM = 1.0
COARSE_HALF_MM = 2.6
FINE_STEP_MM = 0.05
FINE_HALF_MM = 2.0
SAMPLE_PX = 0.25               # profile sample spacing
MAX_LENGTH_MM = 40.0
MAX_GAP_MM = 2.0               # the trace ends after this long without a tube cross-section
MIN_CONTRAST = 30.0            # gray levels between the tube and the scene on each side
WIDTH_TOLERANCE = 0.25         # a dark run whose width is off TUBE_MM by more than this fraction is not the tube
MIN_POINTS = 4
MIN_COVERAGE = 0.4               # of a window's length where the tube must be found
ELECTRODE_SPAN_MM = (-1.3, 1.5)  # of the electrode's centroid, proximal positive: its straight sides
EDGE_REACH_PX = 1.0            # each edge is placed by the ramp's area within this of its crossing
OUTLIER_SIGMAS = 3.0


def feature_names(windows_mm: Sequence[Sequence[float]] = WINDOWS_MM) -> tuple[str, ...]:
  k = len(windows_mm)
  return ('bend_0',) + tuple(f'bend_{i}' for i in range(1, k)) + (f'link_{k - 1}',)


def num_features(windows_mm: Sequence[Sequence[float]] = WINDOWS_MM) -> int:
  return len(windows_mm) + 1


def gray_of(frame: np.ndarray) -> np.ndarray:
  """(H, W, 3) RGB -> (H, W) float32 gray (ITU-R 601, as `cforce.preprocess.color`)."""
  f = np.asarray(frame, np.float32)
  return 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]


def profiles(gray: np.ndarray, points: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
  """(N, M) bilinear samples of `gray` at points[n] + offsets[m] * normals[n] (px, x right y down),
  the border replicated.

  Interpolated in float64 here: cv2.remap quantises sample positions to 1/32 px, which along an edge
  near an image axis shifts every sample alike and tilts a fitted line by a tenth of a degree."""
  xy = points[:, None, :] + offsets[None, :, None] * normals[:, None, :]
  h, w = gray.shape
  x = np.clip(xy[..., 0], 0.0, w - 1.0)
  y = np.clip(xy[..., 1], 0.0, h - 1.0)
  x0 = np.minimum(np.floor(x).astype(np.intp), w - 2)
  y0 = np.minimum(np.floor(y).astype(np.intp), h - 2)
  fx, fy = x - x0, y - y0
  top = gray[y0, x0] * (1 - fx) + gray[y0, x0 + 1] * fx
  bottom = gray[y0 + 1, x0] * (1 - fx) + gray[y0 + 1, x0 + 1] * fx
  return top * (1 - fy) + bottom * fy


def tube_edges(g: np.ndarray, offsets: np.ndarray, width_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """The dark run across each profile.

  The run is the stretch around the profile's darkest level (near its centre) below three quarters
  of the way up to its upper quartile. Each side's scene level is the mean just beyond the run, and
  the edge is found where the profile, from the run's end inwards, first falls below half-way
  between the darkest level and that side's scene level, and placed by the area under its ramp.

  Args:
    g: (N, M) profiles centred (index M // 2) near the tube's centre line.
    offsets: (M,) their sample offsets, px, evenly spaced.
    width_px: the tube's expected width.

  Returns:
    centre (N,) and width (N,) in px of offsets, and ok (N,) bool: a dark run of about the tube's
    width with enough contrast on both sides.
  """
  n, m = g.shape
  step = float(offsets[1] - offsets[0])
  w = width_px / step
  c = m // 2
  reach = max(1, int(0.9 * w))
  core = g[:, c - reach:c + reach + 1]
  lo = core.min(axis=1)
  darkest = c - reach + core.argmin(axis=1)
  idx = np.arange(m)[None, :]
  rows = np.arange(n)

  def last_left(above):   # the last index left of the darkest sample where `above` holds
    a = above & (idx < darkest[:, None])
    return np.where(a.any(axis=1), m - 1 - np.argmax(a[:, ::-1], axis=1), -1)

  def first_right(above):
    a = above & (idx > darkest[:, None])
    return np.where(a.any(axis=1), np.argmax(a, axis=1), m)

  # The run: below three quarters of the way from the darkest level to the upper quartile (mostly
  # scene: a profile spans more than twice the tube). Not half-way: the tube's specular stripe along
  # its middle rises to about half-way over a darker scene and would cut the run in two.
  upper = np.partition(g, (3 * (m - 1)) // 4, axis=1)[:, (3 * (m - 1)) // 4]  # the upper quartile
  rough = lo + 0.75 * (upper - lo)
  l0, r0 = last_left(g >= rough[:, None]), first_right(g >= rough[:, None])
  near, far = max(1, int(round(0.15 * w))), max(2, int(round(0.6 * w)))
  csum = np.concatenate([np.zeros((n, 1)), np.cumsum(g, axis=1, dtype=np.float64)], axis=1)

  def scene(first, last):  # mean level of samples first..last (NaN with fewer than 2 in the profile)
    a, b = np.clip(first, 0, m), np.clip(last + 1, 0, m)
    count = b - a
    return np.where(count >= 2, (csum[rows, b] - csum[rows, a]) / np.maximum(count, 1), np.nan)

  left_scene = scene(l0 - far, l0 - near)
  right_scene = scene(r0 + near, r0 + far)
  mid_l, mid_r = 0.5 * (left_scene + lo), 0.5 * (right_scene + lo)
  # Each edge from the run's end inwards: the first sample below half-way (the stripe lies beyond).
  below_l = (g < mid_l[:, None]) & (idx > l0[:, None])
  below_r = (g < mid_r[:, None]) & (idx < r0[:, None])
  il = np.argmax(below_l, axis=1) - 1                     # the last scene sample left of the run
  ir = m - np.argmax(below_r[:, ::-1], axis=1)            # the first one right of it
  ok = ((left_scene - lo > MIN_CONTRAST) & (right_scene - lo > MIN_CONTRAST) & (l0 >= 0) & (r0 < m) &
        below_l.any(axis=1) & below_r.any(axis=1) & (il >= 0) & (ir < m))
  il, ir = np.clip(il, 0, m - 2), np.clip(ir, 1, m - 1)

  # The half-way crossing of an area-sampled edge, linearly interpolated, is off by up to ~0.08 px
  # with the edge's sub-pixel phase; along an edge near an image axis the phase hardly changes, so
  # the bias tilts a whole link. The area under the ramp, normalised between the scene's level and
  # the tube's just inside, is exact at any phase: it places the edge.
  span = max(1, int(round(EDGE_REACH_PX / step)))
  k = np.arange(-span, span + 2)

  def by_area(i0, scene_level, dark_after):  # i0: the sample before the crossing
    at = np.clip(i0[:, None] + k[None, :], 0, m - 1)
    vals = g[rows[:, None], at]
    inner = vals[:, -1] if dark_after else vals[:, 0]
    alpha = (scene_level[:, None] - vals) / np.maximum(scene_level - inner, 1e-6)[:, None]
    area = step * (alpha.sum(axis=1) - 0.5 * (alpha[:, 0] + alpha[:, -1]))
    return offsets[at[:, -1]] - area if dark_after else offsets[at[:, 0]] + area

  left, right = by_area(il, left_scene, True), by_area(ir - 1, right_scene, False)
  width = right - left
  ok &= np.abs(width - width_px) <= WIDTH_TOLERANCE * width_px
  return 0.5 * (left + right), width, ok


def proximal_direction(gray: np.ndarray, centroid_xy: np.ndarray, axis_deg: float, mm_per_px: float,
                       electrode_length_mm: float = ELECTRODE_LENGTH_MM) -> np.ndarray:
  """(2,) unit vector (x right, y down) along the electrode's axis towards the darker side (the tube)."""
  a = math.radians(axis_deg)
  u = np.array([math.cos(a), -math.sin(a)])
  to_px = 1.0 / mm_per_px
  r = 0.5 * electrode_length_mm * to_px + np.linspace(PROBE_MM[0], PROBE_MM[1], 5) * to_px

  def mean_level(sign):
    pts = centroid_xy[None, :] + sign * r[:, None] * u[None, :]
    return float(np.mean(profiles(gray, pts, np.zeros_like(pts), np.zeros(1))))

  return u if mean_level(1.0) <= mean_level(-1.0) else -u


def trace(gray: np.ndarray, centroid_xy: np.ndarray, direction: np.ndarray, mm_per_px: float,
          electrode_length_mm: float = ELECTRODE_LENGTH_MM,
          max_length_mm: float = MAX_LENGTH_MM) -> tuple[np.ndarray, np.ndarray]:
  """The coarse centre line from the electrode's proximal end: (N, 2) px points and (N,) their arc
  distance from the electrode's centroid, mm (step 2 of the module docstring)."""
  to_px = 1.0 / mm_per_px
  width = TUBE_MM * to_px
  offsets = np.arange(-COARSE_HALF_MM * to_px, COARSE_HALF_MM * to_px + 1e-6, SAMPLE_PX)
  d = np.asarray(direction, np.float64)
  r = 0.5 * electrode_length_mm
  p = np.asarray(centroid_xy, np.float64) + r * to_px * d
  points, arcs, gap = [], [], 0.0
  anchors = [p.copy()]  # the electrode's proximal end, then every tube point found
  while r < max_length_mm and gap <= MAX_GAP_MM:
    p, r = p + COARSE_STEP_MM * to_px * d, r + COARSE_STEP_MM
    normal = np.array([-d[1], d[0]])
    centre, _, ok = tube_edges(profiles(gray, p[None], normal[None], offsets), offsets, width)
    if not ok[0]:
      gap += COARSE_STEP_MM
      continue
    gap = 0.0
    p = p + centre[0] * normal
    points.append(p)
    arcs.append(r)
    anchors.append(p)
    # Follow the tube's bend at once (a joint right behind the electrode may turn it by tens of
    # degrees), over the last 2.5 mm once there are that many points.
    v = anchors[-1] - anchors[max(0, len(anchors) - 6)]
    d = 0.5 * d + 0.5 * v / max(np.linalg.norm(v), 1e-9)
    d /= np.linalg.norm(d)
  return np.asarray(points, np.float64).reshape(-1, 2), np.asarray(arcs, np.float64)


def refine(gray: np.ndarray, points: np.ndarray, arcs: np.ndarray, mm_per_px: float) -> tuple[np.ndarray, np.ndarray]:
  """Sub-pixel centre points every FINE_STEP_MM of arc along the coarse line (step 3): (N, 2), (N,)."""
  if len(points) < 2:
    return np.zeros((0, 2)), np.zeros(0)
  to_px = 1.0 / mm_per_px
  s = np.arange(arcs[0], arcs[-1], FINE_STEP_MM)

  def along(at):
    return np.stack([np.interp(at, arcs, points[:, k]) for k in range(2)], axis=1)

  base = along(s)
  tangent = along(s + 1.0) - along(s - 1.0)
  tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
  normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
  offsets = np.arange(-FINE_HALF_MM * to_px, FINE_HALF_MM * to_px + 1e-6, SAMPLE_PX)
  centre, _, ok = tube_edges(profiles(gray, base, normal, offsets), offsets, TUBE_MM * to_px)
  return (base + centre[:, None] * normal)[ok], s[ok]


def electrode_axis(gray: np.ndarray, centroid_xy: np.ndarray, direction: np.ndarray, mm_per_px: float,
                   span_mm: tuple[float, float] = ELECTRODE_SPAN_MM) -> float:
  """The tip electrode's proximal direction atan2(−dy, dx), rad, from a line through the centres of
  its sub-pixel edges (the bright run across profiles every FINE_STEP_MM between `span_mm` of its
  centroid along `direction`, past the rounded distal corners); NaN when too few are found."""
  to_px = 1.0 / mm_per_px
  d = np.asarray(direction, np.float64)
  normal = np.array([-d[1], d[0]])
  s = np.arange(span_mm[0], span_mm[1] + 1e-9, FINE_STEP_MM)
  base = np.asarray(centroid_xy, np.float64)[None, :] + s[:, None] * to_px * d[None, :]
  offsets = np.arange(-FINE_HALF_MM * to_px, FINE_HALF_MM * to_px + 1e-6, SAMPLE_PX)
  normals = np.broadcast_to(normal, base.shape)
  centre, _, ok = tube_edges(-profiles(gray, base, normals, offsets), offsets, TUBE_MM * to_px)
  return line_orientation((base + centre[:, None] * normal)[ok])


def line_orientation(points: np.ndarray) -> float:
  """Orientation atan2(−dy, dx), rad, of a robust line fit to (N, 2) px points ordered distal to
  proximal (the direction of travel); NaN with fewer than MIN_POINTS."""
  keep = np.ones(len(points), bool)
  direction = None
  for _ in range(3):
    if keep.sum() < MIN_POINTS:
      break
    q = points[keep]
    centre = q.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((q - centre).T))
    direction, normal = vecs[:, 1], vecs[:, 0]
    residual = np.abs((points - centre) @ normal)
    sigma = 1.4826 * np.median(residual[keep]) + 1e-3
    keep = residual <= OUTLIER_SIGMAS * sigma
  if direction is None:
    return math.nan
  if np.dot(direction, points[-1] - points[0]) < 0:
    direction = -direction
  return math.atan2(-direction[1], direction[0])


def _wrap(a: float) -> float:
  return math.atan2(math.sin(a), math.cos(a))


def _fold(a: float) -> float:
  """An axis orientation into (−π/2, π/2]."""
  a = _wrap(a)
  if a > math.pi / 2:
    a -= math.pi
  elif a <= -math.pi / 2:
    a += math.pi
  return a


def read(frame: np.ndarray, centroid_xy, axis_deg: float, valid: bool, tissue_angle_deg: float,
         mm_per_px: float, windows_mm: Sequence[Sequence[float]] = WINDOWS_MM,
         electrode_length_mm: float = ELECTRODE_LENGTH_MM) -> tuple[np.ndarray, np.ndarray]:
  """The descriptor of one frame (module docstring).

  Args:
    frame: (H, W, 3) uint8 RGB.
    centroid_xy, axis_deg, valid: the tip electrode of `tip_angle.tip_angle` (px; degrees in the
      atan2(−dy, dx) convention; found or not).
    tissue_angle_deg: the phantom surface's orientation, same convention.
    mm_per_px: camera scale.

  Returns:
    values (K + 1,) float32 radians, and ok (K + 1,) bool: False where a window held too few tube
    points (or no electrode was found); its value is then 0.
  """
  k = len(windows_mm)
  values, ok = np.zeros(k + 1, np.float32), np.zeros(k + 1, bool)
  if not valid:
    return values, ok
  gray = gray_of(frame)
  c = np.asarray(centroid_xy, np.float64)
  d = proximal_direction(gray, c, float(axis_deg), mm_per_px, electrode_length_mm)
  points, arcs = refine(gray, *trace(gray, c, d, mm_per_px, electrode_length_mm), mm_per_px)
  angles = []
  for lo, hi in windows_mm:
    inside = (arcs >= lo) & (arcs <= hi)
    # A window counts when the tube was found along at least MIN_COVERAGE of it (rings excepted, a
    # few millimetres): a handful of points off a wrong trace would otherwise give any angle.
    enough = inside.sum() * FINE_STEP_MM >= MIN_COVERAGE * (hi - lo)
    angles.append(line_orientation(points[inside]) if enough else math.nan)
  # The electrode's axis: the mean of its moments' axis (tip_angle) and the line through its edges,
  # whose errors are independent (on simulated frames 0.05 and 0.09 deg median, 0.09 and 0.12 deg
  # rms; the mean 0.05 and 0.07).
  moments_axis = math.atan2(-d[1], d[0])
  edges_axis = electrode_axis(gray, c, d, mm_per_px)
  if not math.isnan(edges_axis):
    moments_axis += 0.5 * _wrap(edges_axis - moments_axis)
  chain = [moments_axis] + angles
  for i in range(k):
    if not (math.isnan(chain[i]) or math.isnan(chain[i + 1])):
      values[i], ok[i] = _wrap(chain[i] - chain[i + 1]), True
  if not math.isnan(chain[-1]):
    values[k], ok[k] = _fold(chain[-1] - math.radians(tissue_angle_deg)), True
  return values, ok


def true_reading(joints_px: np.ndarray) -> np.ndarray:
  """The descriptor's bending entries from the simulator's joint chain (truth.npz `joints_px`, (6, 2)
  px: sheath exit, section base, J1, J2, J3, tip end) for the default windows (one per long link):
  (2,) rad, the electrode's bending against link J3–J2 and that link's against J2–J1. With
  `true_attitude` it is what a perfect reading gives; probes and tests measure `read` against it."""
  j = np.asarray(joints_px, np.float64)
  heading = [math.atan2(-(j[b] - j[a])[1], (j[b] - j[a])[0]) for a, b in ((5, 4), (4, 3), (3, 2))]
  return np.array([_wrap(heading[0] - heading[1]), _wrap(heading[1] - heading[2])])


def true_attitude(joints_px: np.ndarray, tissue_angle_deg: float) -> float:
  """The link J2–J1's attitude relative to the tissue, rad in (−π/2, π/2], from the joint chain."""
  j = np.asarray(joints_px, np.float64)
  v = j[2] - j[3]
  return _fold(math.atan2(-v[1], v[0]) - math.radians(tissue_angle_deg))


def carry_forward(values: np.ndarray, ok: np.ndarray, last: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
  """Live filling: entries not read this frame keep the last reading (0 before any).

  Returns the filled (F,) float32 values and the new `last` (F,) float32 (NaN: none yet)."""
  last = np.full(values.shape, np.nan, np.float32) if last is None else last
  last = np.where(ok, values, last).astype(np.float32)
  return np.nan_to_num(last, nan=0.0).astype(np.float32), last


def fill_leading(values: np.ndarray, ok: np.ndarray) -> np.ndarray:
  """Offline: (T, F) values before an entry's first reading take that reading (not 0)."""
  out = np.array(values, np.float32, copy=True)
  for f in range(out.shape[1]):
    if ok[:, f].any():
      first = int(np.argmax(ok[:, f]))
      out[:first, f] = out[first, f]
  return out
