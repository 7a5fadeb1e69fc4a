"""Deterministic camera model and renderer of the simulated rig (numpy + OpenCV).

World frame: millimetres, origin at the image's top-left corner, x right, y up; a world point
(x, y) images at pixel (x / mm_per_px, −y / mm_per_px) (x right, y down, pixel centres at integers).

The scene has four layers, back to front:
  1. a static backdrop card: light, non-uniform (vignetting, blotches, grain, a faint 5 mm grid);
  2. the stage layer: the Ecoflex phantom slab (pink, speckled) on its angled adapter and the stage
     plate, which touch the bottom border; the layer translates upward with the stage;
  3. the catheter: a dark polymer tube 2 mm (6 Fr) wide with cylindrical shading, a bright metal
     4 mm × 2 mm tip electrode and 1 mm ring electrodes proximal to it. The tube's and the tip
     electrode's coverage of each pixel comes from the pixel centre's exact distance to the
     centreline (signed distance to the electrode's outline), so their edges sit where the geometry
     puts them at any orientation and sub-pixel phase, as a camera images them; rasterising the tube
     as an antialiased thick line instead tilts straight stretches by a few hundredths of a degree,
     the size of the joint motions the force shows in. A pixel shows the electrode over the part of
     it the electrode covers and the tube over the rest of the tube's part, so that a pixel on any
     edge is linear in its coverage, as a camera integrates it;
  4. the static sheath, entering from the right border, which hides the catheter inside it.
Then a slow global illumination drift (gain within ±1.5 %) and Gaussian sensor noise (σ = 2 levels,
truncated at ±2.9σ).

Brightness budget, which the preprocessing relies on: every static or stage-layer pixel stays below
~150 grey levels (< 0.6·255) and the tube stays below ~90 with at least ~50 levels of RGB distance to
anything behind it, while every fully covered tip-electrode pixel is above ~180. The only bright
compact structures are therefore the electrodes, and the tip electrode is the largest.
"""

from __future__ import annotations

import dataclasses
import math

import statistics

import cv2
import numpy as np
import scipy.spatial

from cforce.data.sim import rig as rig_lib

WIDTH, HEIGHT = 640, 480
TUBE_MM = 2.0
TIP_ELECTRODE_MM = 4.0
RING_MM = 1.0
RINGS_FROM_TIP_MM = rig_lib.NOMINAL.rings_from_tip_mm  # 2 mm spacing behind the 4 mm tip
SHEATH_MM = 2.9
NOISE_SIGMA = 2.0
_SUB = 4  # fixed-point bits for OpenCV drawing (1/16 px)
_TUBE_SPEC = 38.0
_METAL_RGB = np.array([188.0, 188.0, 182.0], np.float32)
_METAL_SPEC = 58.0
_SHEATH_RGB = np.array([62.0, 86.0, 118.0], np.float32)
# Sensor noise by inverse-CDF lookup of random bytes: a Gaussian of STD NOISE_SIGMA quantised to 256
# equiprobable levels (truncated at ±2.9σ), several times cheaper than drawing normals per pixel.
_NOISE_LUT = NOISE_SIGMA * np.array([statistics.NormalDist().inv_cdf((k + 0.5) / 256) for k in range(256)],
                                    np.float32)
_NOISE_LUT.setflags(write=False)


@dataclasses.dataclass(frozen=True)
class Scene:
  """The static parts of one sequence's scene.

  Attributes:
    mm_per_px: camera scale.
    backdrop: (H, W, 3) float32 RGB levels.
    stage_rgb: (H + pad, W, 3) float32 stage layer (phantom, adapter, plate) at stage 0,
      premultiplied by stage_alpha.
    stage_alpha: (H + pad, W) float32 coverage of the stage layer.
    sheath_rgb / sheath_alpha: (H, W, 3) / (H, W) float32 static sheath layer (premultiplied).
    gain: base illumination gain; drift_amp, drift_hz, drift_phase: its slow drift.
    light: (H, W) float32 illumination field (the rig's gradient) or None for a uniform one.
    flicker: STD of the per-frame gain factor.
    camera: (2, 3) affine map of nominal px to the rig's, or None (rig.Rig.camera_matrix).
    blur: the optics (motion-blur kernel (k, k) float32 or None, defocus STD px).
    noise_sigma: sensor noise STD, grey levels.
  """
  mm_per_px: float
  backdrop: np.ndarray
  stage_rgb: np.ndarray
  stage_alpha: np.ndarray
  sheath_rgb: np.ndarray
  sheath_alpha: np.ndarray
  gain: float
  drift_amp: float
  drift_hz: float
  drift_phase: float
  light: np.ndarray | None = None
  flicker: float = 0.0
  camera: np.ndarray | None = None
  blur: tuple[np.ndarray | None, float] = (None, 0.0)
  noise_sigma: float = NOISE_SIGMA


def to_px(xy: np.ndarray, mm_per_px: float) -> np.ndarray:
  """World mm (…, 2) to image px (…, 2), x right, y down."""
  xy = np.asarray(xy, np.float64)
  return np.stack([xy[..., 0], -xy[..., 1]], axis=-1) / mm_per_px


def axis_deg(direction_rad: float) -> float:
  """Orientation of an axis with world direction angle ψ (CCW), folded into (−90, 90] degrees.

  A world direction (cos ψ, sin ψ) images as (dx, dy) = (cos ψ, −sin ψ), whose orientation
  atan2(−dy, dx) is ψ itself (the shared convention), so only the fold remains.
  """
  return fold_deg(math.degrees(direction_rad))


def fold_deg(a: float) -> float:
  """Folds an angle in degrees into (−90, 90]."""
  a = math.fmod(a, 180.0)
  if a <= -90.0:
    a += 180.0
  elif a > 90.0:
    a -= 180.0
  return a


def sensor_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float = NOISE_SIGMA) -> np.ndarray:
  """Zero-mean camera noise of STD ≈ sigma grey levels, float32 of the given shape."""
  idx = np.frombuffer(rng.bytes(math.prod(shape)), np.uint8).reshape(shape)
  lut = _NOISE_LUT if sigma == NOISE_SIGMA else _NOISE_LUT * np.float32(sigma / NOISE_SIGMA)
  return np.take(lut, idx)


def _fixed(px: np.ndarray) -> np.ndarray:
  return np.round(np.asarray(px) * (1 << _SUB)).astype(np.int32)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
  """Zero-mean, unit-STD Gaussian-smoothed noise field (float32)."""
  n = rng.standard_normal(shape, dtype=np.float32)
  n = cv2.GaussianBlur(n, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
  return (n - n.mean()) / (n.std() + 1e-6)


def make_backdrop(rng: np.random.Generator, mm_per_px: float, rig: rig_lib.Rig = rig_lib.NOMINAL) -> np.ndarray:
  """The backdrop behind the catheter: (H, W, 3) float32, grey ≲ 140.

  'card' (the nominal rig): a light, non-uniform printed card with a faint 5 mm grid, tinted and
  textured as the rig says; 'cloth': a woven green drape, its weave about 0.8 mm.
  """
  yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
  cx, cy = rng.uniform(0.3, 0.7) * WIDTH, rng.uniform(0.3, 0.7) * HEIGHT
  r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(WIDTH * WIDTH)
  if rig.backdrop == 'cloth':
    return _cloth(rng, mm_per_px, xx, yy, r2)
  base = np.array([rng.uniform(122, 130), rng.uniform(120, 126), rng.uniform(112, 120)], np.float32)
  base += np.asarray(rig.backdrop_tint, np.float32)
  lum = 6.0 - 40.0 * r2  # vignetting: centre brighter than the corners
  lum += rig.backdrop_texture * 4.0 * _smooth_noise(rng, (HEIGHT, WIDTH), 40.0)
  lum += rig.backdrop_texture * 1.5 * _smooth_noise(rng, (HEIGHT, WIDTH), 1.2)
  img = base[None, None, :] + lum[..., None]
  if not rig.grid:
    return img.astype(np.float32)
  # A faint 5 mm grid printed on the card, slightly rotated.
  grid = np.zeros((HEIGHT, WIDTH), np.uint8)
  pitch = 5.0 / mm_per_px
  ang = math.radians(rng.uniform(-3, 3))
  ox, oy = rng.uniform(0, pitch, 2)
  c, s = math.cos(ang), math.sin(ang)
  span = 2 * max(WIDTH, HEIGHT)
  for k in range(-int(span / pitch), int(span / pitch) + 1):
    off = k * pitch
    for (ux, uy), (vx, vy) in (((c, s), (-s, c)), ((-s, c), (c, s))):
      px0 = WIDTH / 2 + ox + off * vx - span * ux
      py0 = HEIGHT / 2 + oy + off * vy - span * uy
      px1 = WIDTH / 2 + ox + off * vx + span * ux
      py1 = HEIGHT / 2 + oy + off * vy + span * uy
      cv2.line(grid, tuple(_fixed([px0, py0])), tuple(_fixed([px1, py1])), 255, 1, cv2.LINE_AA, _SUB)
  img -= (9.0 * grid.astype(np.float32) / 255.0)[..., None] * np.array([1.0, 1.1, 0.8], np.float32)
  return img.astype(np.float32)


def _cloth(rng, mm_per_px, xx, yy, r2) -> np.ndarray:
  """A woven drape: threads about 0.8 mm apart at a random angle, folds, vignetting."""
  base = np.array([rng.uniform(80, 90), rng.uniform(112, 122), rng.uniform(100, 108)], np.float32)
  ang = math.radians(rng.uniform(0, 90))
  pitch = rng.uniform(0.7, 0.9) / mm_per_px
  u = (xx * math.cos(ang) + yy * math.sin(ang)) * (2 * math.pi / pitch)
  v = (-xx * math.sin(ang) + yy * math.cos(ang)) * (2 * math.pi / pitch)
  weave = 5.0 * np.sin(u) * np.sin(v) + 2.0 * np.sin(2 * u)
  lum = 8.0 - 45.0 * r2 + weave + 7.0 * _smooth_noise(rng, (HEIGHT, WIDTH), 60.0)
  lum += 2.0 * _smooth_noise(rng, (HEIGHT, WIDTH), 1.0)
  return (base[None, None, :] + lum[..., None]).astype(np.float32)


def make_stage_layer(rng: np.random.Generator, mm_per_px: float, surface_origin: np.ndarray,
                     tissue_angle_deg: float, left_mm: float, pad: int) -> tuple[np.ndarray, np.ndarray]:
  """The phantom slab, its adapter and the stage plate at stage 0.

  Args:
    surface_origin: (2,) world point on the phantom's surface line (the tip's landing area).
    tissue_angle_deg: surface orientation φ.
    left_mm: how far the slab extends from surface_origin towards −X (up-left); it runs off the
      image towards +X.
    pad: extra rows below the image so the layer can rise without uncovering a gap.

  Returns:
    (rgb premultiplied (H+pad, W, 3), alpha (H+pad, W)) float32.
  """
  h = HEIGHT + pad
  phi = math.radians(tissue_angle_deg)
  t = np.array([math.cos(phi), math.sin(phi)])
  n = np.array([-math.sin(phi), math.cos(phi)])
  o = np.asarray(surface_origin, np.float64)
  far = 3.0 * WIDTH * mm_per_px
  thick = 5.0
  bottom_y = -(h + 5) * mm_per_px
  a = o - left_mm * t
  b = o + far * t
  slab = np.array([a, b, b - thick * n, a - thick * n])
  # The adapter is a wedge under the slab down to the stage plate (below the image).
  adapter = np.array([a - thick * n, b - thick * n, [b[0], bottom_y], [a[0] - 2.0, bottom_y]])
  plate_top = -(HEIGHT - rng.uniform(10, 25)) * mm_per_px
  plate = np.array([[-5.0, plate_top], [far, plate_top], [far, bottom_y], [-5.0, bottom_y]])

  rgb = np.zeros((h, WIDTH, 3), np.float32)
  alpha = np.zeros((h, WIDTH), np.float32)

  def paint(poly_world, color_field):
    cov = np.zeros((h, WIDTH), np.uint8)
    cv2.fillPoly(cov, [_fixed(to_px(poly_world, mm_per_px))], 255, cv2.LINE_AA, _SUB)
    cv = cov.astype(np.float32)[..., None] / 255.0
    rgb[:] = rgb * (1 - cv) + color_field * cv
    alpha[:] = alpha * (1 - cv[..., 0]) + cv[..., 0]

  plate_col = np.array([58.0, 58.0, 64.0], np.float32) + 3.0 * _smooth_noise(rng, (h, WIDTH), 1.0)[..., None]
  paint(plate, plate_col)
  adapter_col = (np.array([92.0, 94.0, 100.0], np.float32)
                 + (4.0 * _smooth_noise(rng, (h, WIDTH), 8.0) + 2.0 * _smooth_noise(rng, (h, WIDTH), 1.0))[..., None])
  paint(adapter, adapter_col)
  speck = 5.0 * _smooth_noise(rng, (h, WIDTH), 1.0) + 4.0 * _smooth_noise(rng, (h, WIDTH), 12.0)
  phantom_col = np.array([178.0, 100.0, 108.0], np.float32) + speck[..., None] * np.array([1.0, 0.8, 0.8], np.float32)
  paint(slab, phantom_col)
  return rgb, alpha


def make_sheath_layer(mm_per_px: float, exit_xy, shaft_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
  """The static sheath from beyond the right border to its exit point: (rgb premult., alpha)."""
  a = math.radians(shaft_angle_deg)
  d = np.array([math.cos(a), math.sin(a)])
  nrm = np.array([-d[1], d[0]])
  e = np.asarray(exit_xy, np.float64)
  back = e - 2.0 * WIDTH * mm_per_px * d
  half = SHEATH_MM / 2
  poly = np.array([e + half * nrm, e - half * nrm, back - half * nrm, back + half * nrm])
  cov = np.zeros((HEIGHT, WIDTH), np.uint8)
  cv2.fillPoly(cov, [_fixed(to_px(poly, mm_per_px))], 255, cv2.LINE_AA, _SUB)
  alpha = cov.astype(np.float32) / 255.0
  # Cylindrical shading across the sheath.
  yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
  ep = to_px(e, mm_per_px)
  npx = np.array([nrm[0], -nrm[1]])
  v = ((xx - ep[0]) * npx[0] + (yy - ep[1]) * npx[1]) * mm_per_px / half
  shade = np.sqrt(np.clip(1.0 - v * v, 0.0, 1.0)).astype(np.float32)
  rgb = (_SHEATH_RGB * (0.6 + 0.4 * shade[..., None]) + 14.0 * shade[..., None] ** 6) * alpha[..., None]
  return rgb.astype(np.float32), alpha


def centerline(points: np.ndarray, blends: tuple[tuple[float, float], ...], step_mm: float = 0.05) -> np.ndarray:
  """A C¹ centreline through a polyline, each inner corner replaced by a quadratic Bézier blend.

  Args:
    points: (K, 2) world polyline.
    blends: for each inner corner k = 1..K−2, (τ_in, τ_out) tangent lengths in mm of the blend
      (clipped to the neighbouring segments); (0, 0) keeps the corner.
    step_mm: sampling step.

  Returns:
    (M, 2) world points from points[0] to points[-1]; the parts of the segments outside the
    blends are exactly the polyline's.
  """
  pts = np.asarray(points, np.float64)
  out = [pts[0]]
  start = pts[0]
  for k in range(1, len(pts) - 1):
    d_in = pts[k] - pts[k - 1]
    d_out = pts[k + 1] - pts[k]
    l_in, l_out = np.linalg.norm(d_in), np.linalg.norm(d_out)
    tin, tout = blends[k - 1]
    tin, tout = min(tin, 0.49 * l_in), min(tout, 0.49 * l_out)
    p0 = pts[k] - tin * d_in / l_in
    p2 = pts[k] + tout * d_out / l_out
    out.append(_segment(start, p0, step_mm))
    if tin > 0 or tout > 0:
      n = max(2, int(math.ceil((tin + tout) / step_mm)))
      u = np.linspace(0, 1, n + 1)[1:, None]
      out.append((1 - u) ** 2 * p0 + 2 * u * (1 - u) * pts[k] + u ** 2 * p2)
    start = p2
  out.append(_segment(start, pts[-1], step_mm))
  return np.concatenate([np.atleast_2d(o) for o in out])


def _segment(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
  n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
  u = np.linspace(0, 1, n + 1)[1:, None]
  return a + u * (b - a)


def _densify(points: np.ndarray, step: float) -> np.ndarray:
  """A polyline resampled at most `step` apart (linear), so a nearest-vertex distance is the
  distance to the line within step² / (8 r)."""
  seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
  s = np.concatenate([[0.0], np.cumsum(seg)])
  at = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / step)) + 1))
  return np.stack([np.interp(at, s, points[:, 0]), np.interp(at, s, points[:, 1])], axis=1)


def _arc_slice(curve: np.ndarray, s: np.ndarray, s0: float, s1: float) -> np.ndarray:
  idx = np.nonzero((s >= s0) & (s <= s1))[0]
  if idx.size < 2:
    idx = np.array([max(0, np.searchsorted(s, s0) - 1), min(len(s) - 1, np.searchsorted(s, s1))])
  return curve[idx]


def _band_polygon(sub: np.ndarray, half_w: float) -> np.ndarray:
  """Polygon of a band of half-width half_w around a short curve piece (world)."""
  tang = np.gradient(sub, axis=0)
  tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
  nrm = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
  return np.concatenate([sub + half_w * nrm, (sub - half_w * nrm)[::-1]])


@dataclasses.dataclass(frozen=True)
class CatheterImage:
  """The catheter layer of one frame within a region of interest.

  Attributes:
    box: (x0, y0, x1, y1) pixel bounds of the ROI in the image.
    rgb: (h, w, 3) float32 colour (not premultiplied); alpha: (h, w) float32 coverage.
    electrode: (h, w) float32 tip-electrode coverage.
  """
  box: tuple[int, int, int, int]
  rgb: np.ndarray
  alpha: np.ndarray
  electrode: np.ndarray


def render_catheter(joints: np.ndarray, shaft_angle_deg: float, mm_per_px: float,
                    rig: rig_lib.Rig = rig_lib.NOMINAL) -> CatheterImage:
  """Renders the catheter from its joint chain.

  Args:
    joints: (6, 2) world mm from mechanics.chain: sheath exit, section base, J1, J2, J3, tip end.
    shaft_angle_deg: sheath axis orientation (the tube starts inside the sheath along it).
    mm_per_px: camera scale.
    rig: the catheter's look (tube colour, ring electrodes, tip electrode length).
  """
  tip_mm = float(rig.tip_electrode_mm)
  a = math.radians(shaft_angle_deg)
  d = np.array([math.cos(a), math.sin(a)])
  tip = joints[5]
  tip_dir = (joints[5] - joints[4]) / np.linalg.norm(joints[5] - joints[4])
  start = joints[0] - 6.0 * d  # hidden inside the sheath
  # The wire's bending is spread over the flexible parts next to each joint; the tip electrode
  # (last 4 mm) stays straight, hence the short distal tangent at J3.
  poly = np.array([start, joints[1], joints[2], joints[3], joints[4], tip])
  curve = centerline(poly, ((0.0, 0.0), (1.5, 2.5), (3.0, 3.0), (3.0, 0.45 * tip_mm / TIP_ELECTRODE_MM)))
  seglen = np.linalg.norm(np.diff(curve, axis=0), axis=1)
  s = np.concatenate([[0.0], np.cumsum(seglen)])
  s_from_tip = s[-1] - s

  px = to_px(curve, mm_per_px)
  r_px = 0.5 * TUBE_MM / mm_per_px
  margin = int(math.ceil(r_px)) + 4
  x0 = max(0, int(math.floor(px[:, 0].min())) - margin)
  x1 = min(WIDTH, int(math.ceil(px[:, 0].max())) + margin + 1)
  y0 = max(0, int(math.floor(px[:, 1].min())) - margin)
  y1 = min(HEIGHT, int(math.ceil(px[:, 1].max())) + margin + 1)
  h, w = max(1, y1 - y0), max(1, x1 - x0)
  shift = np.array([x0, y0], np.float64)

  def fill(poly_world):
    cov = np.zeros((h, w), np.uint8)
    cv2.fillPoly(cov, [_fixed(to_px(poly_world, mm_per_px) - shift)], 255, cv2.LINE_AA, _SUB)
    return cov

  # Pixel centres of the ROI in px of the image.
  gx, gy = np.meshgrid(np.arange(x0, x0 + w, dtype=np.float64), np.arange(y0, y0 + h, dtype=np.float64))
  # Tube: coverage from each pixel's exact distance to the centreline, clip(r − d + ½, 0, 1), the
  # area of a pixel under a straight edge along an image axis and unbiased at any orientation and
  # sub-pixel phase (OpenCV's antialiased thick lines and fills step with the phase of an edge near
  # an axis, a shape error of a few hundredths of a degree per link that no camera makes). The tube
  # ends inside the tip electrode (its cap is hidden there).
  tube_px = _densify(to_px(curve[s_from_tip >= 0.65 * tip_mm], mm_per_px), 0.15)
  near = np.zeros((h, w), np.uint8)  # only pixels near the tube are queried
  cv2.polylines(near, [_fixed(tube_px - shift)], False, 1, int(math.ceil(2 * r_px)) + 5, cv2.LINE_8, _SUB)
  iy, ix = np.nonzero(near)
  d_tube = np.full((h, w), r_px + 2.0)
  if len(iy):
    d, _ = scipy.spatial.cKDTree(tube_px).query(np.stack([ix + x0, iy + y0], 1).astype(np.float64),
                                                distance_upper_bound=r_px + 2.0)
    d_tube[iy, ix] = np.minimum(d, r_px + 2.0)
  tube = np.clip(r_px - d_tube + 0.5, 0.0, 1.0)
  # Tip electrode: 4 mm × 2 mm with slightly rounded distal corners, coverage from its signed
  # distance in the same way; u along the tip's axis from the electrode's centre, v across it.
  centre = to_px(tip - 0.5 * tip_mm * tip_dir, mm_per_px)
  axis = np.array([tip_dir[0], -tip_dir[1]])  # world y up -> image y down
  u = ((gx - centre[0]) * axis[0] + (gy - centre[1]) * axis[1]) * mm_per_px
  v = np.abs(-(gx - centre[0]) * axis[1] + (gy - centre[1]) * axis[0]) * mm_per_px
  half_l, half_w, rc = 0.5 * tip_mm, 0.5 * TUBE_MM, 0.35
  box = np.maximum(np.abs(u) - half_l, v - half_w)
  corner = (u > half_l - rc) & (v > half_w - rc)
  sdf = np.where(corner, np.hypot(u - (half_l - rc), v - (half_w - rc)) - rc, box)
  electrode = np.clip(0.5 - sdf / mm_per_px, 0.0, 1.0)
  rings = np.zeros((h, w), np.float32)  # the fraction of the tube's cover that is ring metal
  for r0, r1 in rig.rings_from_tip_mm:
    sub = _arc_slice(curve, s_from_tip, r0, r1)[::-1]
    rings = np.maximum(rings, fill(_band_polygon(sub, 0.5 * TUBE_MM + 0.02)).astype(np.float32) / 255.0)

  # Cylindrical shading from the distance to the tube's axis, and to the electrode's.
  def normal_z(dist_px):
    off = np.clip(dist_px / r_px, 0.0, 1.0)
    return np.sqrt(1.0 - off * off)[..., None]

  nz_tube, nz_electrode = normal_z(d_tube), normal_z(v / mm_per_px)
  tube_rgb = np.asarray(rig.tube_rgb, np.float32) * (0.55 + 0.45 * nz_tube) + _TUBE_SPEC * nz_tube ** 10
  ring = rings[..., None]
  tube_rgb = tube_rgb * (1 - ring) + (_METAL_RGB + _METAL_SPEC * nz_tube ** 3) * ring
  electrode_rgb = _METAL_RGB + _METAL_SPEC * nz_electrode ** 3
  # Each pixel shows the electrode over the part e of it that the electrode covers and the tube over
  # the part of the tube's cover t beyond that (the tube runs into the electrode: near their shared
  # edges the one footprint holds the other), so that a pixel on any edge is linear in the coverage,
  # as a camera integrates it. Mixing the two colours by coverage instead darkens the electrode's rim
  # by the square of its coverage and locks its edges to the pixel grid (tenths of a degree of axis
  # near the image axes).
  e, t = electrode[..., None], tube[..., None]
  premultiplied = e * electrode_rgb + np.maximum(t - e, 0.0) * tube_rgb
  alpha = np.maximum(e, t)[..., 0].astype(np.float32)
  rgb = premultiplied / np.maximum(alpha, 1e-6)[..., None]
  return CatheterImage(box=(x0, y0, x1, y1), rgb=rgb.astype(np.float32), alpha=alpha,
                       electrode=electrode.astype(np.float32))


def stage_view(scene: Scene, stage_mm: float) -> tuple[np.ndarray, np.ndarray]:
  """The stage layer translated up by the stage rise: (rgb premult. (H,W,3), alpha (H,W))."""
  m = np.float32([[1, 0, 0], [0, 1, -stage_mm / scene.mm_per_px]])
  rgb = cv2.warpAffine(scene.stage_rgb, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
  alpha = cv2.warpAffine(scene.stage_alpha, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
  return rgb, alpha


def compose_empty(scene: Scene, stage_mm: float) -> np.ndarray:
  """The scene without the catheter: (H, W, 3) float32 RGB levels before gain and noise."""
  srgb, salpha = stage_view(scene, stage_mm)
  img = scene.backdrop * (1 - salpha[..., None]) + srgb
  return img * (1 - scene.sheath_alpha[..., None]) + scene.sheath_rgb


def gain_at(scene: Scene, t: float) -> float:
  return scene.gain * (1.0 + scene.drift_amp * math.sin(2 * math.pi * scene.drift_hz * t + scene.drift_phase))


def render_frame(scene: Scene, empty: np.ndarray, cath: CatheterImage, t: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """One camera frame.

  Args:
    scene: the sequence's scene.
    empty: compose_empty(scene, stage) for this frame's stage position.
    cath: the catheter layer.
    t: frame time (s), for the illumination drift.
    rng: source of the sensor noise (and of the flicker, where the rig has one).

  Returns:
    (frame (H,W,3) uint8 RGB, mask (H,W) bool catheter pixels, electrode (H,W) bool), in the rig's
    camera (scene.camera).
  """
  gain = gain_at(scene, t)
  if scene.flicker > 0:
    gain *= 1.0 + scene.flicker * float(rng.standard_normal())
  gain = np.float32(gain)
  img = empty * gain
  x0, y0, x1, y1 = cath.box
  # The sheath is in front of the catheter.
  sheath_a = scene.sheath_alpha[y0:y1, x0:x1, None]
  vis = cath.alpha[..., None] * (1 - sheath_a)
  img[y0:y1, x0:x1] = (empty[y0:y1, x0:x1] * (1 - vis) + cath.rgb * vis) * gain
  vis_full = np.zeros((HEIGHT, WIDTH), np.float32)
  vis_full[y0:y1, x0:x1] = vis[..., 0]
  electrode_full = np.zeros((HEIGHT, WIDTH), np.float32)
  electrode_full[y0:y1, x0:x1] = cath.electrode * (1 - sheath_a[..., 0])
  img, (vis_full, electrode_full) = _camera(scene, img, vis_full, electrode_full)
  img += sensor_noise(rng, img.shape, scene.noise_sigma)
  np.rint(img, out=img)
  np.clip(img, 0, 255, out=img)
  return img.astype(np.uint8), vis_full >= 0.5, electrode_full >= 0.5


def _camera(scene: Scene, img: np.ndarray, *layers: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
  """The rig's illumination field, camera pose and optics on a composed image (float32 levels), and
  its pose on coverage layers (the truth masks stay geometric: no blur)."""
  if scene.light is not None:
    img = img * scene.light[..., None]
  layers = list(layers)
  if scene.camera is not None:
    m = np.asarray(scene.camera, np.float64)
    img = cv2.warpAffine(img, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    layers = [cv2.warpAffine(a, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
              for a in layers]
  kernel, defocus = scene.blur
  if kernel is not None:
    img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT_101)
  if defocus > 0:
    img = cv2.GaussianBlur(img, (0, 0), defocus, borderType=cv2.BORDER_REFLECT_101)
  return np.ascontiguousarray(img, np.float32), layers


def render_plate(scene: Scene, empty: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """The background plate: the empty scene at base gain with sensor noise, (H, W, 3) uint8, through
  the same camera and optics as the frames."""
  img, _ = _camera(scene, empty * np.float32(scene.gain))
  img = img + sensor_noise(rng, empty.shape, scene.noise_sigma)
  return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def illumination(rng: np.random.Generator, gradient: float) -> np.ndarray | None:
  """A linear illumination field of `gradient` peak-to-peak across the frame along a random
  direction, (H, W) float32 about 1; None when gradient is 0 (nothing is drawn)."""
  if gradient <= 0:
    return None
  a = rng.uniform(0.0, 2 * math.pi)
  yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
  u = (xx - WIDTH / 2) * math.cos(a) + (yy - HEIGHT / 2) * math.sin(a)
  span = abs(WIDTH * math.cos(a)) + abs(HEIGHT * math.sin(a))
  return (1.0 + gradient * u / span).astype(np.float32)


def motion_kernel(rng: np.random.Generator, length_px: float) -> np.ndarray | None:
  """A normalised linear blur kernel of `length_px` along a random direction; None when 0."""
  if length_px <= 0:
    return None
  size = int(math.ceil(length_px)) | 1
  size = max(size, 3)
  k = np.zeros((size * 4, size * 4), np.uint8)
  a = rng.uniform(0.0, math.pi)
  c = (size * 4 - 1) / 2.0
  d = 2.0 * length_px * np.array([math.cos(a), math.sin(a)])  # half the length, at 4x
  p0, p1 = np.array([c, c]) - d, np.array([c, c]) + d
  cv2.line(k, tuple(_fixed(p0)), tuple(_fixed(p1)), 255, 1, cv2.LINE_AA, _SUB)
  k = cv2.resize(k.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
  return (k / k.sum()).astype(np.float32)
