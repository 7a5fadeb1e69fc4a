"""The second simulated world: a continuously bending catheter on the field's engines.

cforce.data.sim films a pseudo-rigid-body catheter (three rigid links) with cforce's own renderer;
every reading and network was developed there. This world is built apart from it, so that no result
rests on one world's particulars: the deflectable section is a Cosserat rod integrated by PyElastica
(mechanics.py: tendon couple through a lag, the shaft sliding in its sheath, penalty contact with
stick/slip friction on a tilted phantom, quasi-static at the camera's rate), filmed by Mitsuba 3
(render.py: a shaded tube, a metal tip electrode with a rounded cap, ring electrodes, a speckled
phantom under a key light, a backdrop, shot and read noise). With `randomize` the catheter's length,
diameter, stiffness and electrodes, the phantom, lighting, backdrop and camera are drawn from wide
ranges per sequence, so that a dataset stands for many rigs rather than one.

`simulate_sequence` writes the same recording format as cforce.data.sim (cforce.data.recording), and
the same ground truth where the two worlds share it (`mask`, `electrode_mask`, `tip_angle_deg`,
`tip_axis_deg`, `tip_xy_px`, `contact`, `force_true`), plus the true centerline: `centerline_mm`
(T, N+1, 2) float64, the rod's nodes from its base inside the sheath to the tip in the bending plane
(world mm, x right, y up) and `centerline_px` (T, N+1, 2) float32, the same points in the image (x
right, y down). It has no `q` (no joints): its oracle is the centerline's (cforce.baselines).
The force is the rod's contact force on the phantom summed over its contact nodes, in the phantom's
frame, with cforce.data.sim's signs (meta.json `force_frame`).

Its engines are an extra: `pip install -e '.[rod]'` (pyelastica, mitsuba).
"""

from __future__ import annotations

import math

import numpy as np

from cforce.data import sim as prb
from cforce.data.rod import mechanics
from cforce.data.rod import render
from cforce.data.sim import presets

SOURCE = "cforce.data.rod"
# Bumped whenever a seed's recordings change (meta.json 'simulator_version').
VERSION = 1
_MAX_TRIES = 20
_MARGIN_PX = 40.0


def _image_angle_deg(direction_px: np.ndarray) -> float:
  """Orientation of an image direction (x right, y down), CCW on screen, folded into (−90, 90]."""
  return prb.render.axis_deg(math.atan2(-float(direction_px[1]), float(direction_px[0])))


def _frame_times(rng: np.random.Generator, num_frames: int) -> np.ndarray:
  t0 = rng.uniform(0.02, 0.08)
  jitter = np.clip(rng.normal(0.0, presets.FRAME_JITTER_S, num_frames), -3 * presets.FRAME_JITTER_S,
                   3 * presets.FRAME_JITTER_S)
  return t0 + presets.FRAME_PERIOD_S * np.arange(num_frames) + jitter


def draw_rings(rng: np.random.Generator, tip_mm: float, randomize: bool) -> tuple[float, ...]:
  """Ring electrodes' centres (mm back from the tip's apex): 3 at 2.5 mm spacing on the nominal
  catheter (a common ablation-catheter layout), 2–4 at 2–5 mm when randomized."""
  if not randomize:
    first, spacing, count = tip_mm + 2.0, 2.5, 3
  else:
    first, spacing, count = tip_mm + rng.uniform(1.0, 3.0), rng.uniform(2.0, 5.0), int(rng.integers(2, 5))
  return tuple(float(first + k * spacing) for k in range(count))


def simulate_sequence(rng: np.random.Generator, num_frames: int, randomize: bool = False) -> prb.SimulatedSequence:
  """Simulates and renders one sequence of the rod world.

  Args:
    rng: the sequence's generator (consumed).
    num_frames: T, frames at 10 Hz.
    randomize: draw the catheter and the look from wide ranges (module doc) instead of the nominal
      rig's mild variation.

  Returns:
    Frames (T, 480, 640, 3) uint8 RGB, frame times, the 100 Hz force log (Fx, Fz) N of the catheter
    on the phantom in the phantom frame, metadata, background plate and ground truth (module doc).
  """
  cath = mechanics.draw_catheter(rng, randomize)
  look = render.draw_look(rng, randomize)
  rings = draw_rings(rng, float(cath.tip_mm), randomize)
  s_px = float(look.mm_per_px)
  view = (render.WIDTH * s_px, render.HEIGHT * s_px)
  frame_times = _frame_times(rng, num_frames)
  duration = float(frame_times[-1]) + 0.05
  for _ in range(_MAX_TRIES):
    setup = mechanics.draw_setup(rng, cath, duration, view)
    traj = mechanics.simulate(cath, setup, frame_times, rng)
    if mechanics.valid(traj, view, _MARGIN_PX * s_px):
      break
  else:
    raise RuntimeError(f"no valid rod-world set-up in {_MAX_TRIES} draws")
  geometry = render.Geometry(
      diameter_mm=float(cath.diameter_mm), tip_mm=float(cath.tip_mm), rings_mm=rings,
      exit_xy=tuple(float(v) for v in setup.exit_xy), shaft_angle_deg=float(setup.shaft_angle_deg),
      tissue_angle_deg=float(setup.tissue_angle_deg), surface_origin=tuple(float(v) for v in traj.surface_origin))
  renderer = render.Renderer(look, geometry, rng)

  T = num_frames
  frames = np.empty((T, render.HEIGHT, render.WIDTH, 3), np.uint8)
  mask = np.empty((T, render.HEIGHT, render.WIDTH), bool)
  electrode = np.empty((T, render.HEIGHT, render.WIDTH), bool)
  centerline = np.asarray(traj.centerline_mm, np.float64)
  centerline_px = renderer.project(centerline).astype(np.float32)
  for k in range(T):
    frames[k], mask[k], electrode[k] = renderer.frame(centerline[k], float(traj.stage_mm[k]), rng)
  tip = centerline[:, -1]
  tip_px = renderer.project(tip)
  back_px = renderer.project(tip - float(cath.tip_mm) * np.asarray(traj.tip_dir, np.float64))
  tip_axis = np.array([_image_angle_deg(d) for d in tip_px - back_px], np.float32)
  # The tissue line as the camera sees it (the camera's pose turns it a little).
  phi = math.radians(setup.tissue_angle_deg)
  o = np.asarray(traj.surface_origin, np.float64)
  line_px = renderer.project(np.stack([o, o + 10.0 * np.array([math.cos(phi), math.sin(phi)])]))
  tissue_image = _image_angle_deg(line_px[1] - line_px[0])
  tip_angle = np.array([prb.render.fold_deg(a - tissue_image) for a in tip_axis], np.float32)
  background = renderer.background(float(traj.held_stage_mm), rng)

  meta = {
      "tissue_angle_deg": float(tissue_image),
      "tissue_angle_physical_deg": float(setup.tissue_angle_deg),
      "amplitude_mm": float(setup.amplitude_mm),
      "frequency_hz": float(setup.frequency_hz),
      "mm_per_px": s_px,
      "world": "rod",
      "catheter": {"length_mm": float(cath.length_mm), "deflectable_mm": float(cath.deflect_mm),
                   "diameter_mm": float(cath.diameter_mm), "electrode_length_mm": float(cath.tip_mm),
                   "rings_mm": list(rings)},
      "diameter_mm": float(cath.diameter_mm),
      "electrode_length_mm": float(cath.tip_mm),
      "randomized": bool(randomize),
      "stage_held_mm": float(traj.held_stage_mm),
      "contact_detect_time_s": None if math.isnan(traj.detect_time_s) else float(traj.detect_time_s),
      "stage_stop_time_s": float(traj.stop_time_s),
      "force_frame": ("force of the catheter on the phantom (summed over its contact nodes) in the phantom "
                      "frame: Z = surface normal out of the tissue towards the catheter (pressing gives Fz < 0), "
                      "X = surface tangent towards increasing image x"),
      "background": "empty scene with the stage at its held position",
      "source": SOURCE,
      "simulator_version": VERSION,
  }
  truth = {
      "mask": mask,
      "electrode_mask": electrode,
      "tip_angle_deg": tip_angle,
      "tip_axis_deg": tip_axis,
      "tip_xy_px": tip_px.astype(np.float32),
      "contact": np.asarray(traj.contact, bool),
      "centerline_mm": centerline,
      "centerline_px": centerline_px,
      "force_true": np.asarray(traj.force_true, np.float64),
  }
  return prb.SimulatedSequence(frames=frames, frame_times=frame_times, force_log_times=np.asarray(traj.log_t),
                               force_log=np.asarray(traj.log_force), meta=meta, background=background, truth=truth)
