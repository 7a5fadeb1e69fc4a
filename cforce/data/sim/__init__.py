"""Simulated catheter rig: physics (mechanics.py), camera and renderer (render.py), presets, and
the rig itself (rig.py: camera, lighting, scene, optics, catheter look and mechanics; named shifts
and randomized rigs).

`simulate_sequence` produces one recording's arrays; `simulate_dataset` writes a folder of
recordings (cforce.data.recording format) plus `stats.json` with Table-I-style force statistics.
A sequence filmed on a rig other than the nominal one records it in meta.json (`rig`, and the
physical tissue angle beside the one in the image, `tissue_angle_physical_deg`); its ground truth is
in the rig's image (joints_px, tip_xy_px and the masks moved with the camera).

Each sequence is deterministic given its numpy Generator; `simulate_dataset` derives one per
sequence from the seed (`SeedSequence(seed).spawn`), so equal seeds write byte-identical files.

The background plate of a sequence is the empty scene (no catheter) with the stage at its held
position, i.e. where the phantom sits in every frame after `meta['stage_stop_time_s']` (at most
0.55 s after `meta['contact_detect_time_s']`); the phantom's rise is short (a gap of 0.1–1 mm
closed at 3.5–4.5 mm/s, plus the overshoot) and happens at the start of the sequence.

Ground truth (truth.npz), per frame: `mask` (catheter pixels: tube and electrodes, not the sheath),
`electrode_mask` (tip electrode), `tip_axis_deg` (orientation of the tip link in the image,
(−90, 90], CCW on screen), `tip_angle_deg` (tip axis relative to the tissue line, folded into
(−90, 90]), `tip_xy_px` (distal end of the tip, x right, y down) and `contact`; the catheter's true
configuration `q` (T, 4) float64 (the three joint angles θ1..θ3 in rad of the pseudo-rigid-body
model and the shaft's slide s in mm, `mechanics.Trajectory.q` at the frame times), its joint chain in
image px `joints_px` (T, 6, 2) float32 (sheath exit, section base, J1, J2, J3, tip end; x right, y
down), and the noise-free force `force_true` (T, 2) float64 N at the frame times (what the logged
label would be without the sensor's noise and offset).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import shutil
from typing import Callable

import numpy as np

from cforce.data.sim import mechanics
from cforce.data.sim import presets
from cforce.data.sim import render
from cforce.data.sim import rig as rig_lib
from cforce.io import atomic_write_text

# Bumped whenever a seed's recordings change (frames, forces or truth), so that recordings an earlier
# cforce simulated are told apart (meta.json 'simulator_version'; none before version 2).
# 2: the tip electrode's rim is composited linearly in its coverage.
VERSION = 2
SOURCE = "cforce.data.sim"
_MAX_TRIES = 50
_CLEARANCE_MM = 1.1  # the tube's radius plus a margin, for parts other than the tip


@dataclasses.dataclass(frozen=True)
class SimulatedSequence:
  """One sequence, in the arguments of cforce.data.recording.write_recording."""
  frames: np.ndarray
  frame_times: np.ndarray
  force_log_times: np.ndarray
  force_log: np.ndarray
  meta: dict
  background: np.ndarray
  truth: dict[str, np.ndarray]

  def as_kwargs(self) -> dict:
    return dataclasses.asdict(self)


def _valid(cath: mechanics.Catheter, draw: presets.Draw, traj: mechanics.Trajectory,
           camera: np.ndarray | None = None) -> bool:
  """Rejects set-ups the point-contact model cannot represent or the camera would not see.

  The shaft and the first links must clear the phantom (only the tip touches it), and the tip must
  stay well inside the image (of the rig's camera pose `camera`, rig.Rig.camera_matrix).
  """
  seq = draw.mech
  phi = math.radians(seq.tissue_angle_deg)
  t = np.array([math.cos(phi), math.sin(phi)])
  n = np.array([-math.sin(phi), math.cos(phi)])
  idx = np.round(draw.frame_times / mechanics.STEP_S).astype(int)
  s_px = draw.mm_per_px
  for i in idx:
    pts = mechanics.chain(cath, seq, traj.q[i])
    # Points along the chain up to 3 mm short of the tip.
    samples = []
    for a, b in zip(pts[:-2], pts[1:-1]):
      u = np.linspace(0, 1, 8)[:, None]
      samples.append(a + u * (b - a))
    j3, tip = pts[-2], pts[-1]
    u = np.linspace(0, 1, 8)[:, None]
    samples.append(j3 + u * (tip - 3.0 * (tip - j3) / np.linalg.norm(tip - j3) - j3))
    p = np.concatenate(samples) - (traj.surface_origin + np.array([0.0, traj.stage_mm[i]]))
    along = p @ t
    height = p @ n
    on_slab = along > -draw.slab_left_mm - _CLEARANCE_MM
    if np.any(on_slab & (height < _CLEARANCE_MM)):
      return False
    tip_px = render.to_px(tip, s_px)
    if camera is not None:
      tip_px = camera[:, :2] @ tip_px + camera[:, 2]
    if not (40 <= tip_px[0] <= render.WIDTH - 40 and 40 <= tip_px[1] <= render.HEIGHT - 40):
      return False
  return True


def catheter(rig: rig_lib.Rig) -> mechanics.Catheter:
  """The rig's catheter (mechanics.Catheter with its stiffnesses and section length)."""
  return dataclasses.replace(mechanics.Catheter(), section_mm=rig.section_mm,
                             bending_stiffness=rig.bending_stiffness, tendon_stiffness=rig.tendon_stiffness)


def simulate_physics(rng: np.random.Generator, num_frames: int, cath: mechanics.Catheter | None = None,
                     rig: rig_lib.Rig = rig_lib.NOMINAL) -> tuple[presets.Draw, mechanics.Trajectory]:
  """Draws a valid rig set-up and integrates its mechanics (the first half of simulate_sequence)."""
  cath = catheter(rig) if cath is None else cath
  camera = rig.camera_matrix(render.WIDTH, render.HEIGHT)
  for _ in range(_MAX_TRIES):
    draw = presets.draw_sequence(rng, num_frames, rig)
    seq = draw.mech
    n_log = int(math.floor(seq.duration_s * mechanics.LOG_RATE_HZ + 1e-9)) + 1
    noise = rng.normal(0.0, seq.noise_n, (n_log, 2))
    traj = mechanics.simulate_mechanics(cath, seq, noise)
    if _valid(cath, draw, traj, camera):
      return draw, traj
  raise RuntimeError(f"no valid rig set-up in {_MAX_TRIES} draws")


def simulate_sequence(rng: np.random.Generator, num_frames: int, cath: mechanics.Catheter | None = None,
                      rig: rig_lib.Rig = rig_lib.NOMINAL) -> SimulatedSequence:
  """Simulates and renders one sequence.

  Args:
    rng: the sequence's generator (consumed).
    num_frames: T, frames at 10 Hz.
    cath: catheter constants; None for the rig's (`catheter(rig)`).
    rig: camera, lighting, scene, optics, catheter look and mechanics (cforce.data.sim.rig); the
      nominal rig reproduces the simulator's data from before rigs could vary, byte for byte.

  Returns:
    Frames (T, 480, 640, 3) uint8 RGB, frame times, the 100 Hz force log (Fx, Fz) N of the tip on
    the phantom in the phantom frame (see mechanics), metadata, background plate and ground truth.
  """
  cath = catheter(rig) if cath is None else cath
  draw, traj = simulate_physics(rng, num_frames, cath, rig)
  seq = draw.mech
  s_px = draw.mm_per_px
  pad = int(math.ceil(4.0 + traj.held_stage_mm / s_px)) + 20  # rows the stage layer rises into view
  backdrop = render.make_backdrop(rng, s_px, rig)
  stage_rgb, stage_alpha = render.make_stage_layer(rng, s_px, traj.surface_origin, seq.tissue_angle_deg,
                                                   draw.slab_left_mm, pad)
  sheath_rgb, sheath_alpha = render.make_sheath_layer(s_px, seq.exit_xy, seq.shaft_angle_deg)
  scene = render.Scene(
      mm_per_px=s_px, backdrop=backdrop, stage_rgb=stage_rgb, stage_alpha=stage_alpha,
      sheath_rgb=sheath_rgb, sheath_alpha=sheath_alpha,
      gain=rng.uniform(0.97, 1.03),
      drift_amp=rng.uniform(0.005, 0.015),
      drift_hz=rng.uniform(0.03, 0.2),
      drift_phase=rng.uniform(0, 2 * math.pi),
  )
  if rig != rig_lib.NOMINAL:  # only what the rig changes draws from rng: the nominal stream is untouched
    scene = dataclasses.replace(
        scene, gain=scene.gain * rig.exposure, light=render.illumination(rng, rig.gradient),
        flicker=rig.flicker, camera=rig.camera_matrix(render.WIDTH, render.HEIGHT),
        blur=(render.motion_kernel(rng, rig.motion_blur_px), rig.defocus_px), noise_sigma=rig.noise_sigma)
  camera = scene.camera

  T = num_frames
  frames = np.empty((T, render.HEIGHT, render.WIDTH, 3), np.uint8)
  mask = np.empty((T, render.HEIGHT, render.WIDTH), bool)
  electrode = np.empty((T, render.HEIGHT, render.WIDTH), bool)
  tip_axis = np.empty(T, np.float32)
  tip_xy = np.empty((T, 2), np.float32)
  joints_px = np.empty((T, 6, 2), np.float32)
  contact = np.empty(T, bool)
  idx = np.round(draw.frame_times / mechanics.STEP_S).astype(int)
  empty_cache: dict[float, np.ndarray] = {}
  for k, i in enumerate(idx):
    joints = mechanics.chain(cath, seq, traj.q[i])
    stage = float(traj.stage_mm[i])
    if stage not in empty_cache:
      empty_cache.clear()
      empty_cache[stage] = render.compose_empty(scene, stage)
    cimg = render.render_catheter(joints, seq.shaft_angle_deg, s_px, rig)
    frames[k], mask[k], electrode[k] = render.render_frame(scene, empty_cache[stage], cimg,
                                                           float(draw.frame_times[k]), rng)
    d = joints[5] - joints[4]
    tip_axis[k] = render.axis_deg(math.atan2(d[1], d[0]) + math.radians(rig.roll_deg))
    px = render.to_px(joints, s_px)
    if camera is not None:
      px = px @ camera[:, :2].T + camera[:, 2]
    tip_xy[k] = px[5]
    joints_px[k] = px
    contact[k] = traj.contact[i]
  # The tissue as the camera sees it: the roll turns the surface line with everything else.
  tissue_image = float(seq.tissue_angle_deg) + rig.roll_deg
  tip_angle = np.array([render.fold_deg(a - tissue_image) for a in tip_axis], np.float32)
  background = render.render_plate(scene, render.compose_empty(scene, traj.held_stage_mm), rng)

  meta = {
      "tissue_angle_deg": tissue_image,
      "amplitude_mm": float(seq.amplitude_mm),
      "frequency_hz": float(seq.frequency_hz),
      "mm_per_px": float(s_px),
      "knob_offset_mm": float(seq.knob_offset_mm),
      "stage_speed_mm_s": float(seq.stage_speed_mm_s),
      "stage_held_mm": float(traj.held_stage_mm),
      "contact_detect_time_s": None if math.isnan(traj.detect_time_s) else float(traj.detect_time_s),
      "stage_stop_time_s": float(traj.stop_time_s),
      "friction_static": float(seq.mu_s),
      "friction_kinetic": float(seq.mu_k),
      "force_frame": ("force of the tip on the phantom in the phantom frame: Z = surface normal out of "
                      "the tissue towards the catheter (pressing gives Fz < 0), X = surface tangent "
                      "towards increasing image x"),
      "background": "empty scene with the stage at its held position",
      "source": SOURCE,
      "simulator_version": VERSION,
  }
  if rig != rig_lib.NOMINAL:
    meta["rig"] = rig.to_dict()
    meta["tissue_angle_physical_deg"] = float(seq.tissue_angle_deg)
  truth = {
      "mask": mask,
      "electrode_mask": electrode,
      "tip_angle_deg": tip_angle,
      "tip_axis_deg": tip_axis,
      "tip_xy_px": tip_xy,
      "contact": contact,
      "q": traj.q[idx].astype(np.float64),
      "joints_px": joints_px,
      "force_true": np.stack([np.interp(draw.frame_times, traj.t, traj.force[:, j]) for j in range(2)],
                             axis=-1),
  }
  return SimulatedSequence(frames=frames, frame_times=draw.frame_times,
                           force_log_times=traj.log_t, force_log=traj.log_force, meta=meta,
                           background=background, truth=truth)


def force_stats(forces: np.ndarray) -> dict[str, dict[str, float]]:
  """Table-I statistics of (N, 2) forces: {'X'|'Z': {'mean','std','min','max'}} in N."""
  forces = np.asarray(forces, np.float64)
  return {axis: {"mean": float(forces[:, k].mean()), "std": float(forces[:, k].std()),
                 "min": float(forces[:, k].min()), "max": float(forces[:, k].max())}
          for k, axis in enumerate(("X", "Z"))}


TABLE_I = {"X": {"mean": 0.0203, "std": 0.0676, "min": -0.1918, "max": 0.1662},
           "Z": {"mean": -0.1094, "std": 0.0468, "min": -0.2488, "max": 0.0076}}


def format_stats(stats: dict, num_frames: int, num_sequences: int) -> str:
  """The statistics as a table beside Table I of the paper."""
  lines = [f"force statistics over {num_frames} frames in {num_sequences} sequences "
           "(frame-synchronised, N; paper's Table I in brackets)",
           f"{'':4}{'mean':>18}{'std':>18}{'min':>18}{'max':>18}"]
  for axis in ("X", "Z"):
    cells = "".join(f"{stats[axis][k]:>+9.4f} [{TABLE_I[axis][k]:+.4f}]" for k in ("mean", "std", "min", "max"))
    lines.append(f"{axis:4}{cells}")
  return "\n".join(lines)


def sequence_rigs(num_sequences: int, seed: int, rig: str = "nominal", randomize: bool = False) -> list[rig_lib.Rig]:
  """The rig of each sequence of a dataset: the named one, or with `randomize` one drawn per
  sequence (rig.randomize) from its own stream of the seed, so the sequences' other draws are those
  of the same seed on the nominal rig."""
  if not randomize:
    return [rig_lib.named(rig)] * num_sequences
  if rig != "nominal":
    raise ValueError(f"randomize draws every rig; it does not combine with the named rig {rig!r}")
  streams = np.random.SeedSequence((seed, 0x726967)).spawn(num_sequences)
  return [rig_lib.randomize(np.random.default_rng(s)) for s in streams]


def simulate_dataset(out, num_sequences: int | None, seed: int, preset: str = "small",
                     progress: bool = True, rig: str = "nominal", randomize: bool = False,
                     sequence: Callable[[np.random.Generator, int], SimulatedSequence] | None = None,
                     world: str = "prb") -> dict:
  """Simulates a dataset of recordings into `out` and writes `out/stats.json`.

  Args:
    out: destination folder (created); sequences go to out/seq_0000, out/seq_0001, ...; recording
      folders named seq_* from an earlier run that this run does not write are removed.
    num_sequences: number of sequences, or None for the preset's default.
    seed: dataset seed.
    preset: 'paper' (≈3848 frames over sequences of 20–250 frames) or 'small' (20–40 frames each).
    progress: show a progress bar over sequences.
    rig: a named rig of cforce.data.sim.rig.NAMED for every sequence.
    randomize: draw a rig per sequence instead (`sequence_rigs`).
    sequence: another world's `simulate_sequence(rng, num_frames)` (cforce.data.worlds) instead of
      this one's; the seed's per-sequence generators and lengths are the same. `rig` must then be
      'nominal' (the world draws its own rigs).
    world: the world's name, recorded in stats.json.

  Returns:
    The statistics dict written to stats.json (Table-I statistics over frame-synchronised forces,
    plus counts).
  """
  from cforce.data import recording  # the format module; imported here to keep sim importable alone

  if preset not in presets.PRESETS:
    raise ValueError(f"unknown preset {preset!r}; choose from {sorted(presets.PRESETS)}")
  p = presets.PRESETS[preset]
  n = p.num_sequences if num_sequences is None else int(num_sequences)
  if n < 1:
    raise ValueError("num_sequences must be at least 1")
  out = pathlib.Path(out)
  out.mkdir(parents=True, exist_ok=True)
  if sequence is not None and rig != "nominal":
    raise ValueError(f"the {world} world draws its own rigs; the named rig {rig!r} is cforce.data.sim's")
  rigs = sequence_rigs(n, seed, rig, randomize and sequence is None)
  root, *children = np.random.SeedSequence(seed).spawn(n + 1)
  lengths = p.lengths(np.random.default_rng(root), n)
  iterator = range(n)
  if progress:
    import tqdm
    iterator = tqdm.tqdm(iterator, desc=f"simulating ({world}, {preset})", unit="seq")
  forces = []
  names = [f"seq_{k:04d}" for k in range(n)]
  for k in iterator:
    rng = np.random.default_rng(children[k])
    sim = (simulate_sequence(rng, int(lengths[k]), rig=rigs[k]) if sequence is None
           else sequence(rng, int(lengths[k])))
    recording.write_recording(out / names[k], **sim.as_kwargs())
    # Recording.force without re-reading the frames: the log as written (7 decimals), interpolated.
    log = np.round(np.asarray(sim.force_log, np.float64), 7)
    forces.append(np.stack([np.interp(sim.frame_times, sim.force_log_times, log[:, j])
                            for j in range(2)], axis=-1).astype(np.float32))
  # Sequences left over from an earlier, larger run into the same folder would join this dataset.
  for stale in sorted(out.glob("seq_*")):
    if stale.is_dir() and stale.name not in names and (stale / recording.META).exists():
      shutil.rmtree(stale)
  allf = np.concatenate(forces)
  stats = {**force_stats(allf), "num_frames": int(allf.shape[0]), "num_sequences": n,
           "preset": preset, "seed": int(seed), "table_i": TABLE_I,
           "rig": rig_lib.RANDOMIZED if randomize else rig}
  if world != "prb":
    stats["world"] = world
  atomic_write_text(out / "stats.json", json.dumps(stats, indent=2, sort_keys=True) + "\n")
  return stats
