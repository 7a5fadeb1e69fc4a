"""Dataset presets and the distribution every sequence's random draws come from.

The ranges follow the paper's protocol (§III-B): knob stroke U(0, 12.5) mm at one of six
frequencies, tissue angle U(−37°, −10°), a stage that rises until the net force exceeds 0.03 N.
The ones the paper does not give (friction, tissue stiffness and dissipation, stage speed and
controller latency, knob pre-pull) were calibrated so the `paper` preset's force statistics match
Table I within a factor of 1.5 (seed 0; other seeds scatter around it, mostly in the X extremes).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cforce.data.sim import mechanics
from cforce.data.sim import render
from cforce.data.sim import rig as rig_lib

FREQUENCIES_HZ = (0.02, 0.05, 0.1, 0.15, 0.2, 0.25)
MAX_STROKE_MM = 12.5
MAX_PREPULL_MM = 4.0  # knob rest position: wire slack taken up before the stroke
TISSUE_ANGLE_RANGE_DEG = (-37.0, -10.0)
FRAME_PERIOD_S = 0.1
FRAME_JITTER_S = 0.0015  # STD of the camera timestamp jitter
PAPER_FRAMES = 3848
PAPER_SEQUENCES = 28
PAPER_LENGTHS = (20, 250)


@dataclasses.dataclass(frozen=True)
class Preset:
  """A dataset size.

  Attributes:
    name: 'paper', 'small' or 'tiny'.
    num_sequences: default number of sequences.
    min_frames, max_frames: sequence length range.
  """
  name: str
  num_sequences: int
  min_frames: int
  max_frames: int

  def lengths(self, rng: np.random.Generator, num_sequences: int) -> np.ndarray:
    """Frames per sequence, (num_sequences,) int.

    'paper' spreads lengths evenly over 20–250 (both ends included) and tops up the middle ones so
    the default 28 sequences hold 3848 frames as in the paper; the order is shuffled. 'small' draws
    lengths uniformly.
    """
    if self.name != "paper":
      return rng.integers(self.min_frames, self.max_frames + 1, num_sequences)
    n = num_sequences
    lengths = np.rint(np.linspace(self.min_frames, self.max_frames, n)).astype(int)
    target = int(round(PAPER_FRAMES * n / PAPER_SEQUENCES))
    inner = np.arange(1, n - 1) if n > 2 else np.arange(n)
    deficit = target - int(lengths.sum())
    if inner.size:
      lengths[inner] += deficit // inner.size
      lengths[inner[: deficit % inner.size]] += 1
    lengths = np.clip(lengths, self.min_frames, self.max_frames)
    return rng.permutation(lengths)


PRESETS = {
    "paper": Preset("paper", PAPER_SEQUENCES, *PAPER_LENGTHS),
    "small": Preset("small", 8, 20, 40),
    "tiny": Preset("tiny", 2, 4, 6),  # for tests: a whole dataset in seconds
}


@dataclasses.dataclass(frozen=True)
class Draw:
  """One sequence's random draws.

  Attributes:
    mech: the mechanics draws.
    mm_per_px: camera scale.
    frame_times: (T,) float64 s.
    slab_left_mm: phantom slab extent up-slope of the landing point.
  """
  mech: mechanics.Sequence
  mm_per_px: float
  frame_times: np.ndarray
  slab_left_mm: float


def draw_sequence(rng: np.random.Generator, num_frames: int, rig: rig_lib.Rig = rig_lib.NOMINAL) -> Draw:
  """Draws one sequence: rig set-up, actuation, tissue, stage, sensor and camera timing.

  The rig sets the camera scale's range and scales the phantom's stiffness and friction draws; the
  generator is consumed the same way on every rig.
  """
  mm_per_px = rng.uniform(*rig.scale_mm_per_px)
  width_mm = render.WIDTH * mm_per_px
  t0 = rng.uniform(0.02, 0.08)
  jitter = np.clip(rng.normal(0.0, FRAME_JITTER_S, num_frames), -3 * FRAME_JITTER_S, 3 * FRAME_JITTER_S)
  frame_times = t0 + FRAME_PERIOD_S * np.arange(num_frames) + jitter
  duration = float(frame_times[-1]) + 0.05
  amplitude = rng.uniform(0.0, MAX_STROKE_MM)
  mu_s = rng.uniform(0.55, 0.85)
  tissue = rng.uniform(*TISSUE_ANGLE_RANGE_DEG)
  # The sheath leads the catheter in from the right roughly along the phantom surface, a little
  # steeper, so pulling the wire curls the tip down onto the tissue (tip-on contact).
  shaft_angle = 180.0 + tissue + rng.uniform(0.0, 25.0)
  exit_x = width_mm - rng.uniform(5.0, 8.0)
  height_mm = render.HEIGHT * mm_per_px
  tip_y = -rng.uniform(0.45, 0.6) * height_mm
  exit_y = tip_y - 33.0 * math.sin(math.radians(shaft_angle)) + 3.0
  mech = mechanics.Sequence(
      duration_s=duration,
      exit_xy=(exit_x, min(exit_y, -4.0)),
      shaft_angle_deg=shaft_angle,
      shaft_mm=rng.uniform(2.0, 4.0),
      tissue_angle_deg=tissue,
      amplitude_mm=amplitude,
      frequency_hz=float(rng.choice(FREQUENCIES_HZ)),
      knob_offset_mm=rng.uniform(0.0, min(MAX_STROKE_MM - amplitude, MAX_PREPULL_MM)),
      insertion_mm=rng.uniform(0.0, 0.4),
      insertion_hz=rng.uniform(0.02, 0.1),
      insertion_phase=rng.uniform(0.0, 2 * math.pi),
      actuator_lag_s=rng.uniform(0.05, 0.15),
      dead_zone_mm=rng.uniform(0.01, 0.04),
      backlash_mm=rng.uniform(0.1, 0.4),
      gap_mm=rng.uniform(0.1, 1.0),
      stage_speed_mm_s=rng.uniform(3.5, 4.5),
      stage_latency_s=rng.uniform(0.3, 0.55),
      contact_along_mm=0.0,
      k_n=rig.phantom_stiffness * rng.uniform(0.12, 0.2),
      hc_damping=rng.uniform(0.4, 1.2),
      k_t=rig.phantom_stiffness * rng.uniform(1.5, 3.0),
      mu_s=rig.friction * mu_s,
      mu_k=rig.friction * mu_s * rng.uniform(0.8, 0.95),
      noise_n=rng.uniform(0.003, 0.004),
      bias_n=tuple(rng.normal(0.0, 0.001, 2)),
  )
  return Draw(mech=mech, mm_per_px=mm_per_px, frame_times=frame_times,
              slab_left_mm=rng.uniform(6.0, 14.0))
