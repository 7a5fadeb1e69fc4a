"""Mitsuba 3 renderer of the Cosserat-rod catheter world: a camera filming a catheter bench rig.

The look deliberately rests on a third-party physically based renderer (Mitsuba 3, `scalar_rgb`
variant, CPU path tracing) rather than on cforce's own hand-written renderer (cforce.data.sim.render),
so that no result depends on one renderer's idea of what a catheter looks like.

World frame: millimetres, x right, y up; the catheter bends in the plane z = 0 and the camera looks
along −z from z > 0. At the nominal pose a point (x, y, 0) images exactly at pixel
(x / s, −y / s) (x right, y down, pixel centres at integers; s = mm_per_px), like the other world's
`render.to_px`; the camera is a pinhole at 150–400 mm whose optical axis is parallel to −z and whose
principal point is shifted (a shift lens), so the camera sits a little above the phantom and sees a
sliver of its top face instead of having the phantom's front edge hide the tip. A randomized look
orbits the camera by a small roll/tilt/pan about the field and offsets it, which makes the bending
plane's image a mild homography of `to_px`. `Renderer.project` is exact for the rendered camera.

Scene, per sequence (built once by `Renderer.__init__`):
  * a backdrop wall behind the rig (diffuse, per-sequence colour gradient and blotches);
  * the phantom: a speckled pink tissue slab (rough plastic, numpy speckle bitmap with its own seed)
    whose top face is the line of orientation φ through `surface_origin`, extending in z in front of
    and behind the bending plane, on a grey adapter block that runs off the bottom of the frame; both
    rise with the stage (`stage_mm` along +y), the only static part updated per frame;
  * the sheath: a darker rough-plastic tube along the shaft axis from the exit (closed by a cap)
    out of the frame;
  * lights: a key light (spot, or a rectangular area softbox) from above the front, and the room as
    an environment map: a smooth ambient brighter above than below plus a broad bright region on the
    camera's side (the lit lab, a ring light), which is what the electrodes reflect; intensities are
    irradiances relative to the key's at the field, and `exposure` is relative to that.
Per frame: the catheter's meshes — the polymer tube (rough plastic, 24 facets around, cross sections
every ~0.25 mm along a chord-length cubic spline through the centreline nodes, smooth vertex
normals), the tip electrode (rough conductor with Pt/Ir-like optical constants, a cylinder closed by a
hemispherical cap whose apex is the centreline's last node) and 1 mm ring electrodes (rough
conductor, fainter) — are rewritten in place (fixed topology), then Mitsuba re-builds its BVH.

Image formation: path tracing (`path`, max depth 2 — direct light from the key by light sampling,
the room by BSDF sampling — `look.spp` = 4 stratified samples per pixel, box pixel filter) gives
linear RGB; a light within-surface denoiser removes most of the Monte-Carlo noise a camera does not
have (the image is divided by the surfaces' albedo, smoothed within each surface but not across
silhouettes, and multiplied back); then exposure, vignetting, optional mild defocus (Gaussian, px),
shot noise (Gaussian approximation of Poisson with the look's full-well electrons), read noise (in
12-bit raw levels), the sRGB tone curve and 8-bit quantisation.

Labels and masks come from a second, cheap pass: a twin scene of the same meshes in which every
surface only emits its label (and albedo), rendered with one non-jittered sample per pixel, i.e. the
first surface hit by the ray through each pixel centre — exact and occlusion-aware (the sheath hides
the catheter inside it; the phantom hides whatever it covers). Mitsuba's `aov` integrator with
`shape_index` gives the same labels, but in scalar mode its cost grows with the number of shapes
(≈ 1.6 s instead of ≈ 0.2 s for this scene on the loaded test machine).

Determinism: Mitsuba's scalar renderer splits the image into blocks rendered by a thread pool; each
block's sampler is seeded from (seed, block) and, with the box filter, no pixel receives samples from
two blocks, so the result does not depend on thread scheduling or count (checked: 1, 2 and 4 threads
give identical bytes). The per-frame Mitsuba seed and all the sensor noise come from the caller's
numpy Generator: equal inputs and seeds give byte-identical frames.

Speed, 640×480, whole `frame` (path pass, label pass, denoiser, sensor model), median of 5 frames,
on the 2-core development machine while other jobs loaded it (load average 7–10), so only relative
numbers mean much: 2.2–3.7 s wall, 1.5–2.1 s of CPU (Mitsuba's two passes ≈ 90 % of it, the label
pass ≈ 10 %). The reference scene that the idle machine rendered in 0.3 s (path, depth 4, 4 spp,
point + constant light, a rectangle, a tube and a sphere) took 1.25–2.0 s wall / 0.85–1.05 s CPU under
the same load, which puts a frame at ≈ 0.5–0.6 s on the idle machine. `look.spp` is the knob (the
path pass is ~linear in it). Building a sequence's scene: ≈ 0.3–0.5 s (idle estimate).
Setting the variant: `mitsuba.set_variant('scalar_rgb')` is global; this module (re)sets it before
building or rendering.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import scipy.interpolate

import drjit as dr
import mitsuba as mi

WIDTH, HEIGHT = 640, 480
VARIANT = 'scalar_rgb'
FACETS = 24  # facets around every tube
TUBE_SECTIONS = 240  # cross sections along the free tube (fixed, so the mesh topology never changes)
TIP_SECTIONS = 12  # cross sections along the tip electrode's cylinder
CAP_STEPS = 8  # latitude steps of the hemispherical cap
RING_WIDTH_MM = 1.0
RING_SECTIONS = 4
SHEATH_SECTIONS = 8
DENOISE_PX = 1.2  # STD of the denoiser's within-surface smoothing

# Labels of `Renderer.labels` (what the ray through a pixel centre hits first).
LABEL_NONE, LABEL_TUBE, LABEL_RING, LABEL_TIP, LABEL_SHEATH, LABEL_PHANTOM, LABEL_ADAPTER, LABEL_BACKDROP = range(8)

# Catheter polymer colours (linear RGB albedo) across the range real ablation catheters have.
_CATHETER_COLOURS = {
    'blue': (0.035, 0.09, 0.30),
    'grey': (0.16, 0.16, 0.17),
    'black': (0.018, 0.018, 0.02),
    'white': (0.62, 0.62, 0.58),
    'green': (0.03, 0.16, 0.07),
}
# Complex refractive index of platinum(-iridium) at ~650/550/450 nm (R, G, B).
_PT_ETA = (2.38, 2.05, 1.75)
_PT_K = (4.26, 3.70, 3.13)


def _ensure_variant() -> None:
  if mi.variant() != VARIANT:
    mi.set_variant(VARIANT)


@dataclasses.dataclass(frozen=True)
class Look:
  """Every per-sequence appearance draw (lengths mm, angles deg, colours linear RGB in [0, 1]).

  Attributes:
    rig: which kind of draw: 'nominal', or randomized 'any', 'bright_phantom' (a pale phantom under a
      strong key in a dark room, brighter than the electrode), 'dark' (dark catheter, dark wall).
    mm_per_px: image scale at the bending plane z = 0 (nominal pose).
    cam_distance_mm: camera centre's distance from the bending plane.
    cam_height: how far above the field's centre the camera sits, as a fraction of the image height
      (realised by shifting the principal point, so the nominal mapping of z = 0 stays `to_px`).
    cam_roll_deg, cam_tilt_deg, cam_pan_deg: camera orbit about the field centre (0 nominal).
    cam_offset_mm: (dx, dy) camera translation after the orbit (0 nominal).
    catheter_colour: name of the polymer colour (a key of _CATHETER_COLOURS) for bookkeeping.
    catheter_rgb, catheter_roughness: polymer albedo and GGX roughness (α).
    sheath_rgb, sheath_roughness, sheath_extra_mm: sheath albedo, roughness, and outer diameter minus
      the catheter's.
    electrode_roughness, electrode_tint: tip electrode GGX α and specular tint (RGB multiplier).
    ring_roughness, ring_tint: ring electrodes' (fainter: rougher and tinted darker).
    phantom_rgb, phantom_roughness: tissue base albedo and gloss.
    speckle_mm, speckle_contrast, speckle_density: speckle feature size, contrast in [0, 1], and the
      fraction of the surface covered by dark speckles.
    phantom_front_mm, phantom_back_mm: how far the phantom extends in front of / behind z = 0.
    phantom_thickness_mm: slab thickness below its top face; adapter_rgb: the block under it.
    backdrop_top_rgb, backdrop_bottom_rgb: wall colour gradient; backdrop_blotch: its low-frequency
      non-uniformity (relative); backdrop_distance_mm: wall distance behind z = 0.
    key_area: True for a rectangular softbox key light, False for a spot.
    key_azimuth_deg, key_elevation_deg, key_distance_mm: key light position about the field centre
      (azimuth from +z towards +x, elevation towards +y).
    key_irradiance: key irradiance at the field centre (arbitrary units; exposure is relative).
    key_rgb: key light colour (white balance), key_size_mm: softbox side, key_cutoff_deg: spot cone
      (widened where needed so that the beam's core covers the field).
    fill: irradiance of the room's bright camera-side region relative to the key (on a surface facing
      the camera); ambient: that of the room's smooth ambient.
    exposure: linear gain: a white diffuse surface under the key at normal incidence images at it.
    vignette: relative fall-off at the image corners.
    full_well_e: electrons at full scale (shot noise); read_noise: read noise STD in 12-bit raw levels.
    defocus_px: Gaussian blur STD in px (0: none).
    spp: path-tracing samples per pixel; max_depth: path length.
  """
  rig: str
  mm_per_px: float
  cam_distance_mm: float
  cam_height: float
  cam_roll_deg: float
  cam_tilt_deg: float
  cam_pan_deg: float
  cam_offset_mm: tuple[float, float]
  catheter_colour: str
  catheter_rgb: tuple[float, float, float]
  catheter_roughness: float
  sheath_rgb: tuple[float, float, float]
  sheath_roughness: float
  sheath_extra_mm: float
  electrode_roughness: float
  electrode_tint: tuple[float, float, float]
  ring_roughness: float
  ring_tint: tuple[float, float, float]
  phantom_rgb: tuple[float, float, float]
  phantom_roughness: float
  speckle_mm: float
  speckle_contrast: float
  speckle_density: float
  phantom_front_mm: float
  phantom_back_mm: float
  phantom_thickness_mm: float
  adapter_rgb: tuple[float, float, float]
  backdrop_top_rgb: tuple[float, float, float]
  backdrop_bottom_rgb: tuple[float, float, float]
  backdrop_blotch: float
  backdrop_distance_mm: float
  key_area: bool
  key_azimuth_deg: float
  key_elevation_deg: float
  key_distance_mm: float
  key_irradiance: float
  key_rgb: tuple[float, float, float]
  key_size_mm: float
  key_cutoff_deg: float
  fill: float
  ambient: float
  exposure: float
  vignette: float
  full_well_e: float
  read_noise: float
  defocus_px: float
  spp: int = 4
  max_depth: int = 2


def _rgb(a) -> tuple[float, float, float]:
  a = np.clip(np.asarray(a, np.float64), 0.0, 1.0)
  return (float(a[0]), float(a[1]), float(a[2]))


def _jitter(rng: np.random.Generator, rgb, rel: float) -> tuple[float, float, float]:
  """A colour with a common brightness change and a small per-channel one (relative STDs)."""
  c = np.asarray(rgb, np.float64)
  return _rgb(c * math.exp(rng.normal(0.0, rel)) * np.exp(rng.normal(0.0, rel / 2, 3)))


def draw_look(rng: np.random.Generator, randomize: bool, mm_per_px_range=(0.075, 0.11)) -> Look:
  """One sequence's appearance.

  Args:
    rng: the sequence's generator.
    randomize: False: the nominal rig with mild variation (level camera at the nominal pose, blue
      catheter, pink phantom on a light wall, bright electrodes); True: wide ranges of everything
      (camera pose, every colour and material, light direction/kind/intensities, exposure, noise,
      defocus), including phantoms brighter than the electrode and dark catheters on dark walls.
    mm_per_px_range: (lo, hi) uniform range of the scale at the bending plane.
  """
  u = rng.uniform
  s = float(u(*mm_per_px_range))
  if not randomize:
    return Look(
        rig='nominal', mm_per_px=s, cam_distance_mm=float(u(230.0, 270.0)), cam_height=float(u(0.25, 0.35)),
        cam_roll_deg=0.0, cam_tilt_deg=0.0, cam_pan_deg=0.0, cam_offset_mm=(0.0, 0.0),
        catheter_colour='blue', catheter_rgb=_jitter(rng, _CATHETER_COLOURS['blue'], 0.1),
        catheter_roughness=float(u(0.12, 0.2)),
        sheath_rgb=_jitter(rng, (0.05, 0.07, 0.1), 0.1), sheath_roughness=float(u(0.25, 0.35)),
        sheath_extra_mm=float(u(0.6, 0.8)),
        electrode_roughness=float(u(0.12, 0.2)), electrode_tint=(1.0, 1.0, 1.0),
        ring_roughness=float(u(0.3, 0.4)), ring_tint=_rgb([0.6] * 3),
        phantom_rgb=_jitter(rng, (0.55, 0.2, 0.22), 0.06), phantom_roughness=float(u(0.3, 0.4)),
        speckle_mm=float(u(0.25, 0.35)), speckle_contrast=float(u(0.25, 0.35)), speckle_density=0.3,
        phantom_front_mm=float(u(4.0, 6.0)), phantom_back_mm=float(u(15.0, 20.0)),
        phantom_thickness_mm=float(u(5.0, 7.0)), adapter_rgb=_jitter(rng, (0.2, 0.2, 0.22), 0.05),
        backdrop_top_rgb=_jitter(rng, (0.55, 0.56, 0.58), 0.05),
        backdrop_bottom_rgb=_jitter(rng, (0.42, 0.43, 0.45), 0.05), backdrop_blotch=0.06,
        backdrop_distance_mm=float(u(50.0, 70.0)),
        key_area=False, key_azimuth_deg=float(u(-25.0, -15.0)), key_elevation_deg=float(u(40.0, 50.0)),
        key_distance_mm=float(u(280.0, 320.0)), key_irradiance=1.0, key_rgb=(1.0, 0.97, 0.92),
        key_size_mm=80.0, key_cutoff_deg=35.0, fill=float(u(0.35, 0.45)), ambient=float(u(0.15, 0.2)),
        exposure=float(u(0.75, 0.85)), vignette=float(u(0.08, 0.12)), full_well_e=float(u(9000, 11000)),
        read_noise=float(u(2.0, 3.0)), defocus_px=0.0, spp=4)

  colour = str(rng.choice(list(_CATHETER_COLOURS)))
  # Dark walls (velvet, dark cloth) as often as light ones, some tinted.
  wall_level = float(np.exp(u(np.log(0.02), np.log(0.8))))
  wall_tint = np.exp(rng.normal(0.0, 0.2, 3))
  top = wall_level * wall_tint
  bottom = top * float(u(0.5, 1.3))
  # Tissue phantoms: pink to red silicone, sometimes pale (gel, lightly pigmented silicone), at any
  # brightness; the pale, bright ones under a strong key outshine the electrode.
  red = float(u(0.3, 0.9))
  green = red * float(u(0.15, 0.5)) if rng.random() < 0.8 else red * float(u(0.6, 0.9))
  phantom_base = np.array([red, green, green * u(0.95, 1.4)]) * float(u(0.5, 1.1))
  kw = dict(
      mm_per_px=s, cam_distance_mm=float(u(150.0, 400.0)), cam_height=float(u(0.05, 0.6)),
      cam_roll_deg=float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5)),
      cam_tilt_deg=float(u(-3.0, 3.0)), cam_pan_deg=float(u(-3.0, 3.0)),
      cam_offset_mm=(float(u(-1.5, 1.5)), float(u(-1.5, 1.5))),
      catheter_colour=colour, catheter_rgb=_jitter(rng, _CATHETER_COLOURS[colour], 0.25),
      catheter_roughness=float(u(0.05, 0.45)),
      sheath_rgb=_rgb(np.array(_CATHETER_COLOURS[str(rng.choice(list(_CATHETER_COLOURS)))]) * u(0.3, 1.0)),
      sheath_roughness=float(u(0.1, 0.5)), sheath_extra_mm=float(u(0.4, 1.4)),
      electrode_roughness=float(u(0.05, 0.45)), electrode_tint=_rgb(np.full(3, u(0.5, 1.0)) * rng.uniform(0.9, 1.0, 3)),
      ring_roughness=float(u(0.15, 0.6)), ring_tint=_rgb(np.full(3, u(0.3, 0.9))),
      phantom_rgb=_rgb(phantom_base), phantom_roughness=float(u(0.15, 0.7)),
      speckle_mm=float(u(0.1, 0.8)), speckle_contrast=float(u(0.0, 0.7)), speckle_density=float(u(0.1, 0.5)),
      phantom_front_mm=float(u(3.0, 12.0)), phantom_back_mm=float(u(8.0, 30.0)),
      phantom_thickness_mm=float(u(3.0, 12.0)), adapter_rgb=_rgb(np.full(3, u(0.03, 0.5)) * rng.uniform(0.9, 1.1, 3)),
      backdrop_top_rgb=_rgb(top), backdrop_bottom_rgb=_rgb(bottom), backdrop_blotch=float(u(0.0, 0.2)),
      backdrop_distance_mm=float(u(20.0, 150.0)),
      key_area=bool(rng.random() < 0.4), key_azimuth_deg=float(u(-70.0, 70.0)),
      key_elevation_deg=float(u(5.0, 80.0)), key_distance_mm=float(u(150.0, 500.0)), key_irradiance=1.0,
      key_rgb=_rgb(np.array([1.0, 1.0, 1.0]) * np.exp(rng.normal(0.0, 0.08, 3)) / 1.15),
      key_size_mm=float(u(30.0, 200.0)), key_cutoff_deg=float(u(15.0, 60.0)),
      fill=float(np.exp(u(np.log(0.02), np.log(1.0)))), ambient=float(np.exp(u(np.log(0.02), np.log(0.6)))),
      exposure=float(np.exp(u(np.log(0.35), np.log(1.6)))), vignette=float(u(0.0, 0.35)),
      full_well_e=float(np.exp(u(np.log(1500.0), np.log(30000.0)))), read_noise=float(u(1.0, 8.0)),
      defocus_px=float(u(0.0, 1.0)) if rng.random() < 0.5 else 0.0, spp=4)
  # Two kinds of rig the generic draw reaches too rarely, each a fifth of the draws: a bright, pale
  # phantom well lit in a dark room with a dull electrode (rough, low reflectance: it mostly reflects
  # the dark room), which the phantom outshines; and a dark catheter on a dark wall, under-exposed.
  rig = str(rng.choice(['any', 'bright_phantom', 'dark'], p=[0.6, 0.2, 0.2]))
  if rig == 'bright_phantom':
    red = float(u(0.75, 0.95))
    g = red * float(u(0.55, 0.8))
    kw.update(phantom_rgb=_rgb([red, g, g * u(0.95, 1.1)]), fill=float(u(0.01, 0.05)), ambient=float(u(0.02, 0.06)),
              electrode_tint=_rgb(np.full(3, u(0.25, 0.45))), electrode_roughness=float(u(0.35, 0.55)),
              key_elevation_deg=float(u(15.0, 45.0)), key_azimuth_deg=float(u(-30.0, 30.0)), key_area=False,
              key_cutoff_deg=float(u(35.0, 60.0)), exposure=float(u(1.1, 1.5)))
  elif rig == 'dark':
    colour = str(rng.choice(['black', 'grey', 'blue']))
    level = float(u(0.01, 0.04))
    kw.update(catheter_colour=colour, catheter_rgb=_rgb(np.asarray(_CATHETER_COLOURS[colour]) * u(0.3, 0.7)),
              backdrop_top_rgb=_rgb(np.full(3, level) * rng.uniform(0.9, 1.1, 3)),
              backdrop_bottom_rgb=_rgb(np.full(3, level * u(0.6, 1.0))), fill=float(u(0.02, 0.15)),
              exposure=float(u(0.35, 0.6)))
  return Look(rig=rig, **kw)


@dataclasses.dataclass(frozen=True)
class Geometry:
  """What the physics fixes per sequence (mm, deg, world frame).

  Attributes:
    diameter_mm: catheter outer diameter.
    tip_mm: tip electrode length, hemispherical cap included (its apex is the centreline's end).
    rings_mm: ring electrode centres, arc length back from the tip end.
    exit_xy: sheath exit point; shaft_angle_deg: the direction the catheter leaves the sheath along
      (CCW from +x); the sheath runs from the exit towards the opposite direction.
    tissue_angle_deg: phantom surface orientation φ; surface_origin: a point of its top face line at
      stage 0.
    phantom_left_mm: how far the phantom's top face extends from surface_origin towards −(cos φ, sin φ)
      (its left end); it runs out of the frame the other way.
  """
  diameter_mm: float
  tip_mm: float
  rings_mm: tuple[float, ...]
  exit_xy: tuple[float, float]
  shaft_angle_deg: float
  tissue_angle_deg: float
  surface_origin: tuple[float, float]
  phantom_left_mm: float = 30.0


# ----------------------------------------------------------------------------------------------
# Geometry helpers (numpy).


class _Curve:
  """A smooth planar curve through centreline nodes, parametrised by arc length.

  A cubic spline in the nodes' cumulative chord length (natural end conditions) is sampled densely
  and re-parametrised by its arc length; beyond either end the curve continues straight along the end
  tangent (the tube starts a little inside the sheath even if the first node is at its exit).
  """

  def __init__(self, nodes: np.ndarray):
    p = np.asarray(nodes, np.float64)[:, :2]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6])
    p = p[keep]
    if len(p) < 2:
      raise ValueError('centreline needs at least two distinct nodes')
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if len(p) >= 3:
      self._spline = scipy.interpolate.CubicSpline(chord, p, bc_type='natural')
    else:
      self._spline = scipy.interpolate.make_interp_spline(chord, p, k=1)
    ud = np.linspace(0.0, chord[-1], 16 * len(p) + 1)
    pd = self._spline(ud)
    self._u = ud
    self._s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pd, axis=0), axis=1))])
    self.length = float(self._s[-1])

  def __call__(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) and unit tangents (n, 2) at arc lengths s (n,) mm."""
    s = np.asarray(s, np.float64)
    sc = np.clip(s, 0.0, self.length)
    u = np.interp(sc, self._s, self._u)
    p = self._spline(u)
    t = self._spline.derivative()(u)
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    p = p + (s - sc)[:, None] * t  # straight continuation beyond the ends
    return p, t


def _sections(p: np.ndarray, t: np.ndarray, radius: np.ndarray, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
  """Ring vertices around planar curve points.

  Args:
    p, t: (n, 2) points and unit tangents in the plane z; radius: (n,) ring radii mm.

  Returns:
    vertices (n, FACETS, 3) and outward unit normals (n, FACETS, 3).
  """
  th = 2 * np.pi * np.arange(FACETS) / FACETS
  nrm = np.stack([-t[:, 1], t[:, 0], np.zeros(len(t))], axis=1)  # in-plane normal
  bz = np.array([0.0, 0.0, 1.0])
  dirs = np.cos(th)[None, :, None] * nrm[:, None, :] + np.sin(th)[None, :, None] * bz
  base = np.concatenate([p, np.full((len(p), 1), z)], axis=1)
  return base[:, None, :] + radius[:, None, None] * dirs, dirs


def _tube_faces(n: int) -> np.ndarray:
  """Faces (2·(n−1)·FACETS, 3) joining n consecutive rings of FACETS vertices, wound outwards."""
  i, k = np.meshgrid(np.arange(n - 1), np.arange(FACETS), indexing='ij')
  a = i * FACETS + k
  b = (i + 1) * FACETS + k
  c = i * FACETS + (k + 1) % FACETS
  d = (i + 1) * FACETS + (k + 1) % FACETS
  # (a, c, b) has its normal outwards for rings advancing along the tangent (checked in the tests).
  return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([c, d, b], -1).reshape(-1, 3)])


def _fan_faces(ring0: int, apex: int, outward_is_ccw: bool) -> np.ndarray:
  """Triangles (FACETS, 3) closing a ring (first vertex index ring0) at an apex vertex."""
  k = np.arange(FACETS)
  a = ring0 + k
  b = ring0 + (k + 1) % FACETS
  ap = np.full(FACETS, apex)
  return np.stack([a, b, ap] if outward_is_ccw else [b, a, ap], -1)


def _prism(poly: np.ndarray, z0: float, z1: float, tex_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """A convex CCW polygon (n, 2) extruded over z ∈ [z0, z1], with flat faces wound outwards.

  Returns vertices (m, 3), faces (k, 3) uint32 and texture coordinates (m, 2): (x, y)/tex_mm on the
  front and back faces, (distance along the edge, z)/tex_mm on the sides.
  """
  n = len(poly)
  verts, faces, uvs = [], [], []

  def add(v, uv, f):
    off = sum(len(x) for x in verts)
    verts.append(np.asarray(v, np.float64))
    uvs.append(np.asarray(uv, np.float64))
    faces.append(np.asarray(f, np.int64) + off)

  fan = np.array([[0, i, i + 1] for i in range(1, n - 1)])
  add(np.c_[poly, np.full(n, z1)], poly / tex_mm, fan)
  add(np.c_[poly, np.full(n, z0)], poly / tex_mm, fan[:, ::-1])
  for i in range(n):
    a, b = poly[i], poly[(i + 1) % n]
    ln = float(np.linalg.norm(b - a))
    add([[*a, z0], [*b, z0], [*b, z1], [*a, z1]],
        [[0, z0 / tex_mm], [ln / tex_mm, z0 / tex_mm], [ln / tex_mm, z1 / tex_mm], [0, z1 / tex_mm]],
        [[0, 1, 2], [0, 2, 3]])
  return np.concatenate(verts), np.concatenate(faces).astype(np.uint32), np.concatenate(uvs)


def _mesh(name: str, v: np.ndarray, f: np.ndarray, bsdf: mi.BSDF, n: np.ndarray | None = None,
          uv: np.ndarray | None = None) -> mi.Mesh:
  props = mi.Properties()
  props['bsdf'] = bsdf
  m = mi.Mesh(name, len(v), len(f), props=props, has_vertex_normals=n is not None,
              has_vertex_texcoords=uv is not None)
  p = mi.traverse(m)
  p['vertex_positions'] = dr.scalar.ArrayXf(np.ascontiguousarray(v, np.float32).ravel())
  p['faces'] = dr.scalar.ArrayXu(np.ascontiguousarray(f, np.uint32).ravel())
  if n is not None:
    p['vertex_normals'] = dr.scalar.ArrayXf(np.ascontiguousarray(n, np.float32).ravel())
  if uv is not None:
    p['vertex_texcoords'] = dr.scalar.ArrayXf(np.ascontiguousarray(uv, np.float32).ravel())
  p.update()
  return m


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
  """Zero-mean unit-STD Gaussian-filtered white noise (h, w) float32."""
  n = rng.standard_normal(shape).astype(np.float32)
  if sigma_px > 0:
    n = cv2.GaussianBlur(n, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
  return (n - n.mean()) / max(float(n.std()), 1e-6)


def _speckle_texture(rng: np.random.Generator, look: Look, size: int = 1024) -> tuple[np.ndarray, float]:
  """The phantom's albedo bitmap (size, size, 3) float32 linear RGB and its texel size (mm).

  Tissue-like: the base colour with a low-frequency mottle, fine grain, and a sparse population of
  darker speckles of about `speckle_mm` (thresholded smooth noise, soft-edged).
  """
  texel = look.speckle_mm / 3.0
  base = np.asarray(look.phantom_rgb, np.float32)
  mottle = 0.06 * _smooth_noise(rng, (size, size), 40.0)
  grain = 0.03 * _smooth_noise(rng, (size, size), 0.7)
  blobs = _smooth_noise(rng, (size, size), 1.5)
  thr = float(np.quantile(blobs, 1.0 - look.speckle_density))
  spots = np.clip((blobs - thr) / 0.4, 0.0, 1.0)
  light = 1.0 + mottle + grain - look.speckle_contrast * spots
  # Dark speckles are a deeper red rather than grey (pigment in silicone).
  tint = np.array([1.0, 0.8, 0.85], np.float32)
  img = base[None, None, :] * (light[..., None] * (1.0 - (1.0 - tint) * look.speckle_contrast * spots[..., None]))
  return np.clip(img, 0.0, 1.0).astype(np.float32), texel


def _backdrop_texture(rng: np.random.Generator, look: Look, size: int = 256) -> np.ndarray:
  """The wall's albedo (size, size, 3) float32: a vertical gradient with blotches and grain."""
  y = np.linspace(0.0, 1.0, size, dtype=np.float32)[:, None, None]  # row 0 = top of the wall
  top = np.asarray(look.backdrop_top_rgb, np.float32)
  bottom = np.asarray(look.backdrop_bottom_rgb, np.float32)
  grad = top * (1 - y) + bottom * y
  blotch = 1.0 + look.backdrop_blotch * _smooth_noise(rng, (size, size), 20.0)
  grain = 1.0 + 0.02 * _smooth_noise(rng, (size, size), 0.6)
  return np.clip(grad * (blotch * grain)[..., None], 0.0, 1.0).astype(np.float32)


def _ambient_map(ambient: float, fill: float, rows: int = 32) -> np.ndarray:
  """The room as a latitude–longitude environment (rows, 2·rows, 3) float32 of radiance.

  Two parts: a smooth ambient, brighter above (ceiling lights) than below (bench), and a broad bright
  region on the camera's side, a little above it (the lit lab behind the camera, a ring light), which
  is what makes metal that faces the camera shine. Scaled so that a surface facing the camera (+z)
  receives irradiance `ambient` from the first and `fill` from the second. Mitsuba's envmap puts +y at
  row 0 and +z at the middle column (u = 0.5).
  """
  lat = (np.arange(rows) + 0.5) / rows * np.pi  # polar angle from +y
  ph = ((np.arange(2 * rows) + 0.5) / (2 * rows) - 0.5) * 2 * np.pi  # azimuth from +z
  st = np.sin(lat)[:, None]
  d = np.stack(np.broadcast_arrays(st * np.sin(ph)[None, :], np.cos(lat)[:, None], st * np.cos(ph)[None, :]), -1)
  dw = (np.pi / rows) * (2 * np.pi / (2 * rows)) * st  # solid angle per texel
  cos_z = np.maximum(d[..., 2], 0.0)
  room = np.broadcast_to(0.3 + 0.7 * ((d[..., 1] + 1) / 2) ** 1.5, cos_z.shape)
  c = np.array([0.0, 0.3, 1.0]) / math.hypot(0.3, 1.0)
  lobe = np.maximum(d @ c, 0.0) ** 6
  img = np.zeros(cos_z.shape)
  for part, e in [(room, ambient), (lobe, fill)]:
    if e > 0:
      img += part * e / float((part * cos_z * dw).sum())
  return np.repeat(img[..., None], 3, axis=2).astype(np.float32)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
  """Rotation matrix (3, 3) about a unit axis (Rodrigues)."""
  a = math.radians(deg)
  k = np.asarray(axis, np.float64)
  kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


# ----------------------------------------------------------------------------------------------


class Renderer:
  """One sequence's scene: static parts built once, the catheter and stage updated per frame."""

  def __init__(self, look: Look, geometry: Geometry, rng: np.random.Generator, width: int = WIDTH,
               height: int = HEIGHT):
    """Builds the static scene.

    Args:
      look: appearance (draw_look); geometry: what the physics fixes; rng: draws the textures.
      width, height: image size px (the field is width·s × height·s mm; small sizes make tiny,
        fast scenes for tests).
    """
    _ensure_variant()
    self.look, self.geometry = look, geometry
    self.width, self.height = int(width), int(height)
    w, h, s = self.width, self.height, look.mm_per_px
    self.radius = geometry.diameter_mm / 2
    self._camera()

    # Field centre (world mm at z = 0) for aiming lights.
    fc = np.array([(w - 1) / 2 * s, -(h - 1) / 2 * s, 0.0])
    field = max(w, h) * s
    big = 4.0 * field + 100.0

    def plastic(rgb, alpha, ior=1.49):
      return mi.load_dict({'type': 'roughplastic', 'distribution': 'ggx', 'alpha': float(alpha),
                           'int_ior': float(ior), 'nonlinear': True,
                           'diffuse_reflectance': {'type': 'rgb', 'value': list(rgb)}})

    def metal(alpha, tint):
      return mi.load_dict({'type': 'roughconductor', 'distribution': 'ggx', 'alpha': float(alpha),
                           'eta': {'type': 'rgb', 'value': list(_PT_ETA)},
                           'k': {'type': 'rgb', 'value': list(_PT_K)},
                           'specular_reflectance': {'type': 'rgb', 'value': list(tint)}})

    shapes: dict[str, object] = {}
    # The catheter's meshes, with a placeholder straight centreline (rewritten by every frame).
    self._tube_faces = _tube_faces(TUBE_SECTIONS)
    n_tip = TIP_SECTIONS + CAP_STEPS - 1
    tip_f = np.concatenate([_tube_faces(n_tip), _fan_faces((n_tip - 1) * FACETS, n_tip * FACETS, True)])
    self._tip_faces = tip_f
    ring_f = _tube_faces(RING_SECTIONS)
    placeholder = np.stack([np.linspace(0, 60, 8), np.zeros(8)], axis=1)
    tv, tn, iv, inn, rv, rn = self._catheter_mesh(placeholder)
    shapes['tube'] = _mesh('tube', tv, self._tube_faces, plastic(look.catheter_rgb, look.catheter_roughness), tn)
    shapes['tip'] = _mesh('tip', iv, tip_f, metal(look.electrode_roughness, look.electrode_tint), inn)
    self._ring_names = [f'ring{i}' for i in range(len(geometry.rings_mm))]
    for name, v, n in zip(self._ring_names, rv, rn):
      shapes[name] = _mesh(name, v, ring_f, metal(look.ring_roughness, look.ring_tint), n)

    # The sheath: straight tube from the exit out of the frame, closed at the exit.
    a = math.radians(geometry.shaft_angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    e = np.asarray(geometry.exit_xy, np.float64)
    ss = np.linspace(-big, 0.0, SHEATH_SECTIONS)
    sp = e[None, :] + ss[:, None] * d[None, :]
    r_sh = self.radius + look.sheath_extra_mm / 2
    sv, sn = _sections(sp, np.tile(d, (len(ss), 1)), np.full(len(ss), r_sh))
    sv = np.concatenate([sv.reshape(-1, 3), [[*e, 0.0]]])
    sn = np.concatenate([sn.reshape(-1, 3), [[*d, 0.0]]])
    sf = np.concatenate([_tube_faces(SHEATH_SECTIONS), _fan_faces((SHEATH_SECTIONS - 1) * FACETS, len(sv) - 1, True)])
    # The cap's vertices share the rim's radial normals; a separate flat cap would need its own
    # vertices, which is not worth it for a face seen edge-on.
    shapes['sheath'] = _mesh('sheath', sv, sf, plastic(look.sheath_rgb, look.sheath_roughness), sn)

    # Phantom slab and adapter at stage 0.
    phi = math.radians(geometry.tissue_angle_deg)
    t = np.array([math.cos(phi), math.sin(phi)])
    nrm = np.array([-math.sin(phi), math.cos(phi)])
    o = np.asarray(geometry.surface_origin, np.float64)
    pa = o - geometry.phantom_left_mm * t
    pb = o + big * t
    th = look.phantom_thickness_mm
    slab = np.array([pa - th * nrm, pb - th * nrm, pb, pa])
    bottom_y = min(pa[1], pb[1]) - big
    adapter = np.array([[pa[0] - th * nrm[0] + 0.0, bottom_y], [pb[0] - th * nrm[0], bottom_y],
                        pb - th * nrm, pa - th * nrm])
    tex, texel = _speckle_texture(rng, look)
    tex_mm = texel * tex.shape[0]
    pv, pf, puv = _prism(slab, -look.phantom_back_mm, look.phantom_front_mm, tex_mm)
    phantom_bsdf = mi.load_dict({
        'type': 'roughplastic', 'distribution': 'ggx', 'alpha': float(look.phantom_roughness),
        'int_ior': 1.41, 'nonlinear': True,
        'diffuse_reflectance': {'type': 'bitmap', 'bitmap': mi.Bitmap(tex), 'raw': True,
                                'filter_type': 'bilinear', 'wrap_mode': 'repeat'}})
    shapes['phantom'] = _mesh('phantom', pv, pf, phantom_bsdf, uv=puv)
    av, af, auv = _prism(adapter, -look.phantom_back_mm - 5.0, look.phantom_front_mm, 50.0)
    shapes['adapter'] = _mesh('adapter', av, af, plastic(look.adapter_rgb, 0.4), uv=auv)
    self._label_of = {'tube': LABEL_TUBE, 'tip': LABEL_TIP, **{r: LABEL_RING for r in self._ring_names},
                      'sheath': LABEL_SHEATH, 'phantom': LABEL_PHANTOM, 'adapter': LABEL_ADAPTER}
    self._phantom_v = pv.astype(np.float32)
    self._adapter_v = av.astype(np.float32)
    self._stage = 0.0

    # Backdrop wall.
    wall_z = -look.backdrop_distance_mm
    wall_half = 0.5 * field * (look.cam_distance_mm + look.backdrop_distance_mm) / look.cam_distance_mm * 3.0 + 20.0
    wall_tex = _backdrop_texture(rng, look)
    shapes['backdrop'] = {
        'type': 'rectangle',
        'to_world': mi.ScalarTransform4f().translate([float(fc[0]), float(fc[1]), wall_z]).scale(wall_half),
        'bsdf': {'type': 'diffuse', 'reflectance': {'type': 'bitmap', 'bitmap': mi.Bitmap(wall_tex),
                                                     'raw': True, 'filter_type': 'bilinear'}}}

    # Lights. Irradiances are relative to the key's at the field centre (1.0).
    az, el = math.radians(look.key_azimuth_deg), math.radians(look.key_elevation_deg)
    kdir = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    kpos = fc + look.key_distance_mm * kdir
    if look.key_area:
      # A softbox is a surface: keep it out of the camera's view (it would hide the rig, and the label
      # pass does not contain it) by raising it until its angular extent clears the image's.
      axis = self.cam_rot[:, 2]
      half_diag = math.atan(0.5 * math.hypot(w, h) / self.focal_px)
      while True:
        v = kpos - self.cam_center
        dist_c = float(np.linalg.norm(v))
        off_axis = math.acos(float(np.clip(v @ axis / dist_c, -1.0, 1.0)))
        if off_axis > half_diag + math.atan(0.75 * look.key_size_mm / dist_c) + math.radians(2.0) or el > 1.55:
          break
        el = min(el + math.radians(3.0), math.pi / 2)
        kdir = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        kpos = fc + look.key_distance_mm * kdir
    e_key = look.key_irradiance
    key_rgb = np.asarray(look.key_rgb)
    emitters: dict[str, dict] = {}
    if look.key_area:
      area = look.key_size_mm ** 2
      radiance = e_key * look.key_distance_mm ** 2 / area * key_rgb
      emitters['key'] = {
          'type': 'rectangle',
          'to_world': mi.ScalarTransform4f().look_at(origin=kpos.tolist(), target=fc.tolist(), up=[0, 1, 0])
          .scale([look.key_size_mm / 2, look.key_size_mm / 2, 1.0]),
          'emitter': {'type': 'area', 'radiance': {'type': 'rgb', 'value': radiance.tolist()}}}
    else:
      # The beam's full-intensity core covers the whole field (a spot's edge across the catheter would
      # be a rig nobody films with); the fall-off towards the cutoff lands on the wall and phantom.
      half_field = math.degrees(math.atan(0.5 * math.hypot(w, h) * s / look.key_distance_mm))
      beam = max(0.6 * look.key_cutoff_deg, half_field + 3.0)
      cutoff = max(look.key_cutoff_deg, beam + 5.0)
      emitters['key'] = {
          'type': 'spot', 'cutoff_angle': float(cutoff), 'beam_width': float(beam),
          'to_world': mi.ScalarTransform4f().look_at(origin=kpos.tolist(), target=fc.tolist(), up=[0, 1, 0]),
          'intensity': {'type': 'rgb', 'value': (e_key * look.key_distance_mm ** 2 * key_rgb).tolist()}}
    emitters['ambient'] = {'type': 'envmap', 'bitmap': mi.Bitmap(_ambient_map(look.ambient * e_key, look.fill * e_key)),
                           # Almost never chosen for emitter sampling: the path tracer then estimates the
                           # smooth room light by BSDF sampling (multiple importance sampling), nearly
                           # noise-free on metal and on unoccluded surfaces, and never trades a key-light
                           # sample for a room-light one.
                           'sampling_weight': 1e-3}
    if look.key_area:
      emitters['key']['emitter']['sampling_weight'] = 1.0
    else:
      emitters['key']['sampling_weight'] = 1.0

    to_world = mi.ScalarTransform4f(self._cam_to_world)
    sensor_common = {'type': 'perspective', 'fov_axis': 'x', 'fov': self._fov_deg,
                     'principal_point_offset_x': self._ppx, 'principal_point_offset_y': self._ppy,
                     'near_clip': 1.0, 'far_clip': 1e5, 'to_world': to_world}
    film = {'type': 'hdrfilm', 'width': w, 'height': h, 'pixel_format': 'rgb', 'rfilter': {'type': 'box'}}
    self.scene = mi.load_dict({
        'type': 'scene', 'integrator': {'type': 'path', 'max_depth': int(look.max_depth), 'rr_depth': 100},
        'sensor': {**sensor_common, 'film': film, 'sampler': {'type': 'stratified', 'sample_count': int(look.spp)}},
        **shapes, **emitters})
    self._params = mi.traverse(self.scene)

    # The label pass: a twin scene of the same meshes in which every surface emits its label plus 0.9×
    # its albedo (one-sided emitters on outward-wound faces) and nothing lights anything, path-traced at
    # one bounce with one non-jittered stratified sample per pixel: the first surface hit by the ray
    # through each pixel centre, exactly. (Mitsuba's `aov` integrator with `shape_index` gives the
    # label too, but in scalar mode its cost grows with the number of shapes: ~4× this pass here.)
    black = mi.load_dict({'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.0, 0.0, 0.0]}})
    metal_albedo = 0.7 * np.asarray(look.electrode_tint)
    albedo = {'tube': look.catheter_rgb, 'tip': metal_albedo, 'sheath': look.sheath_rgb, 'adapter': look.adapter_rgb,
              **{r: 0.7 * np.asarray(look.ring_tint) for r in self._ring_names}}
    lab_shapes = {}
    for name, label in self._label_of.items():
      if name == 'phantom':
        radiance = {'type': 'bitmap', 'bitmap': mi.Bitmap((label + 0.9 * tex).astype(np.float32)), 'raw': True,
                    'filter_type': 'bilinear', 'wrap_mode': 'repeat'}
      else:
        radiance = {'type': 'rgb', 'value': (label + 0.9 * np.asarray(albedo[name], np.float64)).tolist()}
      props = mi.Properties()
      props['bsdf'] = black
      props['emitter'] = mi.load_dict({'type': 'area', 'radiance': radiance})
      src = mi.traverse(shapes[name])
      uv = name in ('phantom', 'adapter')
      m = mi.Mesh(name, len(src['vertex_positions']) // 3, len(src['faces']) // 3, props=props,
                  has_vertex_texcoords=uv)
      p = mi.traverse(m)
      p['vertex_positions'] = src['vertex_positions']
      p['faces'] = src['faces']
      if uv:
        p['vertex_texcoords'] = src['vertex_texcoords']
      p.update()
      lab_shapes[name] = m
    wall = dict(shapes['backdrop'])
    wall['bsdf'] = black
    wall['emitter'] = {'type': 'area', 'radiance': {'type': 'bitmap', 'bitmap': mi.Bitmap((LABEL_BACKDROP + 0.9 * wall_tex).astype(np.float32)),
                                                    'raw': True, 'filter_type': 'bilinear'}}
    lab_shapes['backdrop'] = wall
    self._label_scene = mi.load_dict({
        'type': 'scene', 'integrator': {'type': 'path', 'max_depth': 1},
        'sensor': {**sensor_common, 'film': film,
                   'sampler': {'type': 'stratified', 'sample_count': 1, 'jitter': False}},
        **lab_shapes})
    self._label_params = mi.traverse(self._label_scene)
    # Vignetting: cos⁴-like fall-off, `vignette` at the corners.
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rr = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    self._gain = (look.exposure * math.pi / look.key_irradiance * (1.0 - look.vignette * rr))[..., None].astype(np.float32)

  # -- camera ------------------------------------------------------------------------------------

  def _camera(self) -> None:
    """Pinhole intrinsics and pose; Mitsuba's sensor is built from exactly these numbers.

    Mitsuba's perspective camera looks along its local +z with local +x to the image's left and +y up;
    a local point q images at u = cx − f·qx/qz, v = cy − f·qy/qz, with f = (w/2)/tan(fov_x/2),
    cx = (w−1)/2 − ppx·w and cy = (h−1)/2 − ppy·h (pixel centres at integers; ppx, ppy the principal
    point offsets as fractions of the film).
    """
    lk = self.look
    w, h, s, dist = self.width, self.height, lk.mm_per_px, lk.cam_distance_mm
    self.focal_px = dist / s  # z = 0 images at s mm/px at the nominal pose
    self._fov_deg = math.degrees(2 * math.atan((w / 2) / self.focal_px))
    height_mm = lk.cam_height * h * s
    self._ppx = 0.0
    self._ppy = lk.cam_height  # cy = (h−1)/2 − height_mm/s keeps (0, 0, 0) at pixel (0, 0)
    self.cx = (w - 1) / 2
    self.cy = (h - 1) / 2 - self._ppy * h
    # Nominal: centre above the field centre, axes (left, up, forward) = (−x, +y, −z).
    pivot = np.array([(w - 1) / 2 * s, -(h - 1) / 2 * s + height_mm, 0.0])
    c0 = pivot + np.array([0.0, 0.0, dist])
    r0 = np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]).T  # columns: local axes in world
    # Orbit about the pivot: roll about the optical axis, tilt about the image's horizontal, pan
    # about its vertical (camera-local axes), then offset.
    rl = _rot([0, 0, 1], lk.cam_roll_deg) @ _rot([1, 0, 0], lk.cam_tilt_deg) @ _rot([0, 1, 0], lk.cam_pan_deg)
    rw = r0 @ rl @ r0.T
    self.cam_center = pivot + rw @ (c0 - pivot) + np.array([*lk.cam_offset_mm, 0.0])
    self.cam_rot = rw @ r0
    m = np.eye(4)
    m[:3, :3] = self.cam_rot
    m[:3, 3] = self.cam_center
    self._cam_to_world = m

  def project(self, points_mm) -> np.ndarray:
    """World points (…, 3) or in-plane points (…, 2) (z = 0), mm, to image px (…, 2), x right, y down."""
    p = np.asarray(points_mm, np.float64)
    if p.shape[-1] == 2:
      p = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
    q = (p - self.cam_center) @ self.cam_rot  # local coordinates: q = Rᵀ (p − c)
    u = self.cx - self.focal_px * q[..., 0] / q[..., 2]
    v = self.cy - self.focal_px * q[..., 1] / q[..., 2]
    return np.stack([u, v], axis=-1)

  # -- catheter ----------------------------------------------------------------------------------

  def _catheter_mesh(self, centerline_mm: np.ndarray):
    """Vertices and normals of the tube (TUBE_SECTIONS·FACETS), tip electrode and rings.

    Returns (tube_v, tube_n, tip_v, tip_n, [ring_v], [ring_n]), arrays (m, 3) float32.
    """
    g = self.geometry
    r = self.radius
    cv = _Curve(centerline_mm)
    big_l = cv.length
    # Where the curve leaves the sheath: the tube needs to start only a little inside it.
    a = math.radians(g.shaft_angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    sd = np.linspace(0.0, big_l, 400)
    pd, _ = cv(sd)
    outside = (pd - np.asarray(g.exit_xy)) @ d >= 0.0
    s_exit = float(sd[np.argmax(outside)]) if outside.any() else 0.0
    s_tip0 = big_l - g.tip_mm
    s0 = min(s_exit, s_tip0) - 1.5 * g.diameter_mm - 0.5
    # The tube runs a hair under the electrode (slightly larger radius) so no gap opens between them.
    st = np.linspace(s0, s_tip0 + 0.05, TUBE_SECTIONS)
    p, t = cv(st)
    tv, tn = _sections(p, t, np.full(len(st), r))
    # Tip electrode: cylinder to the cap's centre (one radius before the end), then the hemisphere.
    r_e = r * 1.004
    sc = np.linspace(s_tip0, big_l - r, TIP_SECTIONS)
    p, t = cv(sc)
    cyl_v, cyl_n = _sections(p, t, np.full(len(sc), r_e))
    c, tc = p[-1], t[-1]
    al = np.linspace(0.0, np.pi / 2, CAP_STEPS + 1)[1:-1]
    cap_p = c[None, :] + r_e * np.sin(al)[:, None] * tc[None, :]
    cap_v, dirs = _sections(cap_p, np.tile(tc, (len(al), 1)), r_e * np.cos(al))
    t3 = np.array([tc[0], tc[1], 0.0])
    cap_n = np.cos(al)[:, None, None] * dirs + np.sin(al)[:, None, None] * t3  # sphere normals
    apex = np.array([[*(c + r_e * tc), 0.0]])
    iv = np.concatenate([cyl_v.reshape(-1, 3), cap_v.reshape(-1, 3), apex])
    inn = np.concatenate([cyl_n.reshape(-1, 3), cap_n.reshape(-1, 3), [t3]])
    rv, rn = [], []
    for ring in g.rings_mm:
      s_r = big_l - ring
      sr = np.linspace(s_r - RING_WIDTH_MM / 2, s_r + RING_WIDTH_MM / 2, RING_SECTIONS)
      p, t = cv(sr)
      v, n = _sections(p, t, np.full(len(sr), r * 1.012))
      rv.append(v.reshape(-1, 3))
      rn.append(n.reshape(-1, 3))
    return (tv.reshape(-1, 3), tn.reshape(-1, 3), iv, inn, rv, rn)

  def _set(self, name: str, field: str, a: np.ndarray) -> None:
    """Writes one mesh buffer (float32, flattened) into the shading scene and, for positions, the
    label scene."""
    buf = dr.scalar.ArrayXf(np.ascontiguousarray(a, np.float32).ravel())
    self._params[f'{name}.{field}'] = buf
    if field == 'vertex_positions':
      self._label_params[f'{name}.{field}'] = buf

  def _update(self, centerline_mm: np.ndarray | None, stage_mm: float) -> None:
    if centerline_mm is None:
      # No catheter: park its meshes (shape kept, so no degenerate normals) far behind the wall, out
      # of every light's and the camera's way.
      for name in ['tube', 'tip', *self._ring_names]:
        v = np.array(self._params[f'{name}.vertex_positions'], np.float32).reshape(-1, 3)
        self._set(name, 'vertex_positions', v - np.array([0.0, 0.0, 1e4], np.float32))
        self._set(name, 'vertex_normals', np.array(self._params[f'{name}.vertex_normals'], np.float32))
    else:
      tv, tn, iv, inn, rv, rn = self._catheter_mesh(centerline_mm)
      self._set('tube', 'vertex_positions', tv)
      self._set('tube', 'vertex_normals', tn)
      self._set('tip', 'vertex_positions', iv)
      self._set('tip', 'vertex_normals', inn)
      for name, v, n in zip(self._ring_names, rv, rn):
        self._set(name, 'vertex_positions', v)
        self._set(name, 'vertex_normals', n)
    if stage_mm != self._stage:
      off = np.array([0.0, stage_mm, 0.0], np.float32)
      self._set('phantom', 'vertex_positions', self._phantom_v + off)
      self._set('adapter', 'vertex_positions', self._adapter_v + off)
      self._stage = float(stage_mm)
    self._params.update()
    self._label_params.update()

  # -- rendering ---------------------------------------------------------------------------------

  def _label_pass(self) -> tuple[np.ndarray, np.ndarray]:
    """Labels (h, w) uint8 LABEL_* and albedo (h, w, 3) float32 of the first surface hit through each
    pixel centre (LABEL_NONE and albedo 0 where the ray escapes)."""
    v = np.array(mi.render(self._label_scene, seed=0), np.float32)[..., :3]
    lab = np.floor(v[..., 0] + 1e-3).astype(np.uint8)
    return lab, np.clip((v - lab[..., None]) / 0.9, 0.0, 1.0)

  def labels(self) -> np.ndarray:
    """What the ray through each pixel centre hits first in the scene as last rendered (frame or
    background): (h, w) uint8 LABEL_*."""
    return self._label_pass()[0]

  def _denoise(self, lin: np.ndarray, lab: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Removes most of the path tracer's Monte-Carlo noise (which a camera does not have).

    The image is divided by the surfaces' albedo (so texture is kept), smoothed by a normalised Gaussian
    (σ = DENOISE_PX) within each surface's region only, and multiplied back; pixels on a region's
    boundary keep their path-traced value, so silhouettes stay exactly as rendered.
    """
    a = np.maximum(albedo, 0.02)
    irr = lin / a
    out = lin.copy()
    kernel = np.ones((3, 3), np.uint8)
    pad = int(math.ceil(3 * DENOISE_PX)) + 1
    h, w = lab.shape
    for k in np.unique(lab):
      region = lab == k
      rows, cols = np.nonzero(region.any(axis=1))[0], np.nonzero(region.any(axis=0))[0]
      # Work on the region's bounding box (the catheter's parts are small).
      y0, y1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, h)
      x0, x1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, w)
      m = region[y0:y1, x0:x1].astype(np.float32)
      inner = cv2.erode(m, kernel, borderType=cv2.BORDER_REPLICATE) > 0.5
      if not inner.any():
        continue
      num = cv2.GaussianBlur(irr[y0:y1, x0:x1] * m[..., None], (0, 0), DENOISE_PX)
      den = cv2.GaussianBlur(m, (0, 0), DENOISE_PX)
      sm = num / np.maximum(den, 1e-6)[..., None] * a[y0:y1, x0:x1]
      box = out[y0:y1, x0:x1]
      box[inner] = sm[inner]
    return out

  def _shade(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Path-traced frame through the denoiser and the sensor model: (rgb (h, w, 3) uint8, labels)."""
    seed = int(rng.integers(0, 2 ** 31))
    lin = np.array(mi.render(self.scene, seed=seed), np.float32)[..., :3]
    lab, albedo = self._label_pass()
    lin = self._denoise(lin, lab, albedo)
    lin *= self._gain
    if self.look.defocus_px > 0.05:
      lin = cv2.GaussianBlur(lin, (0, 0), self.look.defocus_px)
    np.maximum(lin, 0.0, out=lin)
    sd = np.sqrt(lin / self.look.full_well_e)
    lin += sd * rng.standard_normal(lin.shape, dtype=np.float32)
    lin += (self.look.read_noise / 4095.0) * rng.standard_normal(lin.shape, dtype=np.float32)
    np.clip(lin, 0.0, 1.0, out=lin)
    # sRGB encoding (its linear toe keeps the dark noise finite, as a camera's tone curve does).
    enc = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return np.rint(255.0 * enc).astype(np.uint8), lab

  def frame(self, centerline_mm: np.ndarray, stage_mm: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One video frame.

    Args:
      centerline_mm: (N+1, 2) catheter centreline in z = 0, base to tip end, mm (nodes inside the
        sheath are hidden by it).
      stage_mm: the phantom's rise along +y.
      rng: draws the path tracer's seed and the sensor noise.

    Returns:
      rgb (h, w, 3) uint8, mask (h, w) bool (tube, rings and tip electrode, not the sheath),
      electrode_mask (h, w) bool (tip electrode).
    """
    _ensure_variant()
    self._update(np.asarray(centerline_mm, np.float64), float(stage_mm))
    rgb, lab = self._shade(rng)
    mask = (lab == LABEL_TUBE) | (lab == LABEL_RING) | (lab == LABEL_TIP)
    return rgb, mask, lab == LABEL_TIP

  def background(self, stage_mm: float, rng: np.random.Generator) -> np.ndarray:
    """The empty scene (no catheter; sheath present) with the phantom at stage_mm: (h, w, 3) uint8."""
    _ensure_variant()
    self._update(None, float(stage_mm))
    return self._shade(rng)[0]
