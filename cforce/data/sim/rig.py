"""The rig the simulator films: camera, lighting, scene, optics, the catheter's look and the mechanics.

`Rig()` is the nominal rig every dataset used before rigs could vary; a sequence simulated on it is
byte-identical to one simulated without a rig. `NAMED` holds fixed shifts, each changing one aspect
of the nominal rig, as held-out test rigs; `randomize(rng)` draws a rig from wide ranges of the
render aspects (domain randomisation), one per sequence.

Render shifts change how the rig looks and leave the force for a given shape as it was; mechanics
shifts (`MECHANICS_SHIFTS`) change the force a given shape means: a stiffer catheter deflects less
for the same force, so no image-level robustness can absorb them, only data from that rig can.
`randomize` therefore leaves the mechanics nominal: randomising them would make the shape an
ambiguous reading of the force.

Ranges keep the renderer's brightness budget (render.py), on which the paper's fixed tip-electrode
threshold (0.6 · 255) relies: the scene stays below it and the fully covered electrode above it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

BACKDROPS = ('card', 'cloth')  # the printed card of the nominal rig; a woven green drape


@dataclasses.dataclass(frozen=True)
class Rig:
  """One rig.

  Attributes:
    name: what it is called (recorded in the recordings' meta.json).
    scale_mm_per_px: (lo, hi) range the camera scale of a sequence is drawn from (zoom, distance).
    offset_px: (x, y) shift of the whole image (x right, y down), px; the camera's position.
    roll_deg: rotation of the image about its centre, counter-clockwise on screen; the tissue angle
      written to meta.json is the one in the image (the physical one plus the roll), as a lab
      measures it on its own frames.
    exposure: gain on every level; gradient: peak-to-peak fractional illumination change across the
      frame, along a direction drawn per sequence; flicker: STD of a per-frame gain factor.
    backdrop: one of BACKDROPS; backdrop_tint: RGB added to the card's base colour; backdrop_texture:
      factor on the card's blotches and grain; grid: whether the card's 5 mm grid is printed.
    motion_blur_px: length of a linear blur kernel (camera vibration during the exposure), direction
      drawn per sequence; defocus_px: STD of a Gaussian blur (lens focus). Both blur the plate too.
    noise_sigma: sensor noise STD, grey levels.
    tube_rgb: the tube's base colour; rings_from_tip_mm: ring electrodes, (start, end) mm from the tip;
      tip_electrode_mm: the tip electrode's length (the links reading's `electrode_length_mm` must
      match it).
    bending_stiffness (EI, N·mm²), section_mm, tendon_stiffness (N/mm): the catheter
      (mechanics.Catheter); phantom_stiffness: factor on the tissue's normal and shear stiffness;
      friction: factor on its friction coefficients.
  """
  name: str = 'nominal'
  scale_mm_per_px: tuple[float, float] = (0.085, 0.095)
  offset_px: tuple[float, float] = (0.0, 0.0)
  roll_deg: float = 0.0
  exposure: float = 1.0
  gradient: float = 0.0
  flicker: float = 0.0
  backdrop: str = 'card'
  backdrop_tint: tuple[float, float, float] = (0.0, 0.0, 0.0)
  backdrop_texture: float = 1.0
  grid: bool = True
  motion_blur_px: float = 0.0
  defocus_px: float = 0.0
  noise_sigma: float = 2.0
  tube_rgb: tuple[float, float, float] = (28.0, 32.0, 40.0)
  rings_from_tip_mm: tuple[tuple[float, float], ...] = ((6.0, 7.0), (9.0, 10.0), (12.0, 13.0))
  tip_electrode_mm: float = 4.0
  bending_stiffness: float = 140.0
  section_mm: float = 30.0
  tendon_stiffness: float = 0.95
  phantom_stiffness: float = 1.0
  friction: float = 1.0

  def __post_init__(self):
    if self.backdrop not in BACKDROPS:
      raise ValueError(f'rig {self.name!r}: backdrop must be one of {BACKDROPS}, got {self.backdrop!r}')
    lo, hi = self.scale_mm_per_px
    if not 0 < lo <= hi:
      raise ValueError(f'rig {self.name!r}: scale_mm_per_px needs 0 < lo <= hi, got {self.scale_mm_per_px}')
    if min(self.noise_sigma, self.motion_blur_px, self.defocus_px, self.gradient, self.flicker) < 0:
      raise ValueError(f'rig {self.name!r}: noise, blur, gradient and flicker must be >= 0')

  @property
  def moves_camera(self) -> bool:
    return self.roll_deg != 0.0 or tuple(self.offset_px) != (0.0, 0.0)

  def camera_matrix(self, width: int, height: int) -> np.ndarray | None:
    """(2, 3) float64 affine map of nominal image px to this rig's (x right, y down), or None for
    the identity. The roll turns the content counter-clockwise on screen about the image centre."""
    if not self.moves_camera:
      return None
    a = math.radians(self.roll_deg)
    c, s = math.cos(a), math.sin(a)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    # Counter-clockwise on screen with y down: (x, y) -> (c x + s y, -s x + c y) about the centre.
    m = np.array([[c, s, 0.0], [-s, c, 0.0]])
    m[:, 2] = np.array([cx, cy]) - m[:, :2] @ np.array([cx, cy]) + np.asarray(self.offset_px, np.float64)
    return m

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  def changes(self) -> dict:
    """The fields that differ from the nominal rig's (name aside)."""
    nominal = NOMINAL.to_dict()
    return {k: v for k, v in self.to_dict().items() if k != 'name' and v != nominal[k]}


NOMINAL = Rig()

_RENDER = {
    'zoom': dict(scale_mm_per_px=(0.074, 0.079)),
    'camera': dict(offset_px=(-24.0, 16.0), roll_deg=3.0),
    'lighting': dict(exposure=0.93, gradient=0.08, flicker=0.015),
    'backdrop': dict(backdrop='cloth', grid=False),
    'blur': dict(motion_blur_px=2.5, defocus_px=0.8),
    'noise': dict(noise_sigma=4.5),
    'catheter': dict(tube_rgb=(46.0, 30.0, 26.0), rings_from_tip_mm=((5.5, 6.5), (8.5, 9.5))),
}
_MECHANICS = {
    'stiff': dict(bending_stiffness=210.0),
    'phantom': dict(phantom_stiffness=2.0, friction=0.7),
}
RENDER_SHIFTS = tuple(_RENDER)
MECHANICS_SHIFTS = tuple(_MECHANICS)
NAMED = {'nominal': NOMINAL,
         **{k: dataclasses.replace(NOMINAL, name=k, **v) for k, v in {**_RENDER, **_MECHANICS}.items()}}
RANDOMIZED = 'randomized'  # the name a drawn rig carries


def named(name: str) -> Rig:
  """The named rig; ValueError naming the choices otherwise."""
  if name not in NAMED:
    raise ValueError(f'unknown rig {name!r}; choose from {", ".join(NAMED)}')
  return NAMED[name]


def randomize(rng: np.random.Generator) -> Rig:
  """A rig drawn from wide ranges of every render aspect (mechanics nominal; module doc).

  The ranges span the named render shifts except the woven backdrop, which no draw produces: the
  cards drawn here vary in tint, texture and grid, so `NAMED['backdrop']` stays a held-out scene.
  """
  lo = rng.uniform(0.072, 0.095)
  tint = rng.uniform(-10.0, 10.0, 3)
  tube = np.array(NOMINAL.tube_rgb) + rng.uniform(-8.0, 18.0, 3)
  first = rng.uniform(5.0, 6.5)
  pitch = rng.uniform(2.5, 3.5)
  rings = tuple((first + k * pitch, first + k * pitch + 1.0) for k in range(int(rng.integers(1, 4))))
  return Rig(
      name=RANDOMIZED,
      scale_mm_per_px=(lo, lo + 0.006),
      offset_px=(float(rng.uniform(-30.0, 30.0)), float(rng.uniform(-20.0, 20.0))),
      roll_deg=float(rng.uniform(-4.0, 4.0)),
      exposure=float(rng.uniform(0.92, 1.03)),
      gradient=float(rng.uniform(0.0, 0.1)),
      flicker=float(rng.uniform(0.0, 0.02)),
      backdrop='card',
      backdrop_tint=tuple(float(v) for v in tint),
      backdrop_texture=float(rng.uniform(0.5, 2.0)),
      grid=bool(rng.random() < 0.5),
      motion_blur_px=float(rng.uniform(0.0, 3.0)),
      defocus_px=float(rng.uniform(0.0, 1.0)),
      noise_sigma=float(rng.uniform(1.0, 5.0)),
      tube_rgb=tuple(float(v) for v in tube),
      rings_from_tip_mm=rings,
  )
