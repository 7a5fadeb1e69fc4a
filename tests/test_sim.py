"""Tests of the simulated rig: files, determinism, physics (hysteresis, signs) and rendering truth."""

from __future__ import annotations

import dataclasses
import math
import pathlib

import cv2
import numpy as np
import pytest

from cforce.data import recording
from cforce.data import sim
from cforce.data.sim import mechanics
from cforce.data.sim import render


def _files(root: pathlib.Path) -> dict[str, bytes]:
  return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> pathlib.Path:
  out = tmp_path_factory.mktemp("sim") / "a"
  sim.simulate_dataset(out, 2, seed=0, preset="small", progress=False)
  return out


@pytest.fixture(scope="module")
def recs(small) -> list[recording.Recording]:
  return [recording.load_recording(p) for p in recording.list_recordings(small)]


def test_every_sequence_loads(small, recs):
  assert len(recs) == 2
  for rec in recs:
    assert 20 <= rec.num_frames <= 40
    assert rec.frames.shape[1:] == (480, 640, 3)
    assert rec.background is not None
    assert set(rec.truth) == {"mask", "electrode_mask", "tip_angle_deg", "tip_axis_deg", "tip_xy_px", "contact",
                              "q", "joints_px", "force_true"}
    assert rec.truth["mask"].shape == rec.frames.shape[:3] and rec.truth["mask"].dtype == bool
    assert rec.truth["tip_xy_px"].shape == (rec.num_frames, 2)
    # Camera at 10 Hz with slight jitter, sensor at 100 Hz.
    dt = np.diff(rec.frame_times)
    assert np.all(np.abs(dt - 0.1) < 0.01) and dt.std() > 1e-4
    np.testing.assert_allclose(np.diff(rec.force_log_times), 0.01, atol=1e-6)
    assert -37 <= rec.meta["tissue_angle_deg"] <= -10
    assert 0 <= rec.meta["amplitude_mm"] <= 12.5
    assert rec.meta["frequency_hz"] in (0.02, 0.05, 0.1, 0.15, 0.2, 0.25)
  stats = (small / "stats.json").read_text()
  assert '"num_frames"' in stats


def test_deterministic_and_seed_sensitive(small, tmp_path):
  again = tmp_path / "b"
  sim.simulate_dataset(again, 2, seed=0, preset="small", progress=False)
  assert _files(small) == _files(again)
  other = tmp_path / "c"
  sim.simulate_dataset(other, 2, seed=1, preset="small", progress=False)
  # A smaller run into the same folder leaves only its own sequences.
  sim.simulate_dataset(other, 1, seed=1, preset="small", progress=False)
  assert [p.name for p in recording.list_recordings(other)] == ["seq_0000"]
  a, c = _files(small), _files(other)
  assert a["seq_0000/force.csv"] != c["seq_0000/force.csv"]
  assert a["seq_0000/frames/000000.png"] != c["seq_0000/frames/000000.png"]


def test_small_statistics_plausible(recs):
  f = np.concatenate([r.force for r in recs])
  assert -0.4 < f[:, 1].min() < -0.02  # pressing
  assert f[:, 1].max() < 0.02  # the tip never pulls on the phantom beyond noise
  assert np.all(np.abs(f[:, 0]) < 0.3)
  assert -0.2 < f[:, 1].mean() < 0.0
  contact = np.concatenate([r.truth["contact"] for r in recs])
  assert contact.mean() > 0.5
  # Out of contact the log is sensor noise only (a few mN).
  assert np.all(np.abs(f[~contact]) < 0.015)


def _orientation_deg(mask: np.ndarray) -> float:
  """Second-moment orientation of a binary blob in the shared convention (CCW on screen)."""
  m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
  theta_img = 0.5 * math.atan2(2 * m["mu11"], m["mu20"] - m["mu02"])  # y down
  return render.fold_deg(-math.degrees(theta_img))


def test_truth_tip_axis_matches_rendered_electrode(recs):
  for rec in recs:
    for k in range(0, rec.num_frames, 5):
      got = _orientation_deg(rec.truth["electrode_mask"][k])
      want = float(rec.truth["tip_axis_deg"][k])
      assert abs(render.fold_deg(got - want)) < 1.0, (rec.name, k, got, want)
      rel = render.fold_deg(want - rec.meta["tissue_angle_deg"])
      assert abs(rel - float(rec.truth["tip_angle_deg"][k])) < 1e-3
      # The tip position is the distal end of the electrode.
      ys, xs = np.nonzero(rec.truth["electrode_mask"][k])
      d = np.hypot(xs - rec.truth["tip_xy_px"][k, 0], ys - rec.truth["tip_xy_px"][k, 1])
      assert d.min() < 2.0 and d.max() < 4.6 / rec.meta["mm_per_px"]


def _straight_catheter(heading_deg: float, tip_xy: tuple[float, float], mm_per_px: float) -> np.ndarray:
  """A straight (6, 2) world-mm joint chain ending at tip_xy, its proximal direction at heading_deg."""
  a = math.radians(heading_deg)
  back = np.array([math.cos(a), math.sin(a)])
  arcs = np.array([34.5, 31.5, 25.5, 13.5, 4.5, 0.0])  # sheath exit, base, J1, J2, J3, tip end
  return np.asarray(tip_xy)[None, :] + arcs[:, None] * back[None, :]


def test_electrode_edges_are_linear_in_coverage_and_read_to_a_tenth_of_a_degree():
  """Where no tube lies beneath, an edge pixel of the tip electrode is metal and background mixed by
  its coverage, as a camera integrates it. Mixed with the tube's colour instead, its rim darkens by
  the square of the coverage and the edges lock to the pixel grid: near the image axes the
  electrode's axis then reads up to ~0.7 deg off (seen at -1.34 deg), and within 0.2 deg here."""
  from cforce.preprocess import links, tip_angle  # pylint: disable=g-import-not-at-top
  mm_per_px, background = 0.088, 140.0
  errors = []
  for heading in np.arange(-2.0, 2.01, 0.25):
    for shift in (0.0, 0.37):
      joints = _straight_catheter(heading, (19.5 + shift * mm_per_px, -22.2 - shift * mm_per_px), mm_per_px)
      cath = render.render_catheter(joints, heading, mm_per_px)
      alone = (cath.electrode > 0.02) & (cath.electrode < 0.98) & (cath.alpha <= cath.electrode + 1e-6)
      assert alone.sum() > 50
      # Metal is the brightest colour the electrode has: no darker tube colour in its rim.
      assert (cath.rgb[alone] >= np.asarray([188.0, 188.0, 182.0]) - 1e-3).all()
      np.testing.assert_allclose(cath.alpha[alone], cath.electrode[alone], atol=1e-6)
      img = np.full((render.HEIGHT, render.WIDTH, 3), background, np.float32)
      x0, y0, x1, y1 = cath.box
      a = cath.alpha[..., None]
      img[y0:y1, x0:x1] = a * cath.rgb + (1 - a) * img[y0:y1, x0:x1]
      frame = np.rint(img).astype(np.uint8)
      tip = tip_angle.tip_angle(frame, 0.0, mm_per_px, method='paper')  # the edges' test, not the reading's
      gray = links.gray_of(frame)
      centroid = np.asarray(tip.centroid_xy, np.float64)
      direction = links.proximal_direction(gray, centroid, float(tip.axis_deg), mm_per_px)
      edges = links.electrode_axis(gray, centroid, direction, mm_per_px)
      moments = math.atan2(-direction[1], direction[0])
      errors.append([math.degrees(links._wrap(a - math.radians(heading)))
                     for a in (edges, moments, moments + 0.5 * links._wrap(edges - moments))])
  errors = np.abs(errors)
  print('electrode axis error (deg), max / median of edges, moments, their mean:',
        errors.max(0).round(3), np.median(errors, 0).round(3))
  assert (errors.max(0) < 0.25).all() and (np.median(errors, 0) < 0.08).all()  # seen 0.20 / 0.07 at worst


def test_brightness_budget(recs):
  """The tip electrode is bright everywhere; nothing else bright unless on the border or metal."""
  for rec in recs:
    for k in (0, rec.num_frames - 1):
      gray = cv2.cvtColor(rec.frames[k], cv2.COLOR_RGB2GRAY)
      el = rec.truth["electrode_mask"][k]
      core = cv2.erode(el.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
      assert core.sum() > 0.5 * (4 * 2) / rec.meta["mm_per_px"] ** 2
      assert gray[core].min() > 0.6 * 255 + 15
      bright = gray > 0.6 * 255
      cath = cv2.dilate(rec.truth["mask"][k].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
      assert not np.any(bright & ~cath)


def test_catheter_stands_out_from_background(recs):
  for rec in recs:
    k = rec.num_frames - 1  # stage held: the plate shows this phantom position
    m = cv2.erode(rec.truth["mask"][k].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    diff = np.linalg.norm(rec.frames[k].astype(float) - rec.background.astype(float), axis=-1)
    assert np.quantile(diff[m], 0.01) > 40
    assert np.quantile(diff[~rec.truth["mask"][k]], 0.999) < 20


def _probe(**over) -> mechanics.Sequence:
  base = dict(duration_s=0.0, exit_xy=(50.0, -20.0), shaft_angle_deg=170.0, shaft_mm=3.0,
              tissue_angle_deg=-22.0, amplitude_mm=0.0, frequency_hz=0.1, knob_offset_mm=3.0,
              insertion_mm=0.0, insertion_hz=0.05, insertion_phase=0.0, actuator_lag_s=0.05,
              dead_zone_mm=0.0, backlash_mm=0.0, gap_mm=0.0, stage_speed_mm_s=0.0,
              stage_latency_s=0.0, contact_along_mm=0.0, k_n=0.16, hc_damping=0.25, k_t=2.0,
              mu_s=0.7, mu_k=0.6, noise_n=0.0, bias_n=(0.0, 0.0))
  base.update(over)
  return mechanics.Sequence(**base)


def _run_probe(seq: mechanics.Sequence, preload_mm: float = 0.4) -> mechanics.Trajectory:
  """Phantom fixed with the tip pressed preload_mm into it at t = 0."""
  cath = mechanics.Catheter()
  free = mechanics.simulate_mechanics(cath, dataclasses.replace(seq, duration_s=0.0), np.zeros((1, 2)),
                                      stage_enabled=False)
  phi = math.radians(seq.tissue_angle_deg)
  n = np.array([-math.sin(phi), math.cos(phi)])
  origin = free.surface_origin + preload_mm * n  # gap 0 → preload
  n_log = int(math.floor(seq.duration_s * 100 + 1e-9)) + 1
  return mechanics.simulate_mechanics(cath, seq, np.zeros((n_log, 2)), stage_enabled=False,
                                      surface_origin=tuple(origin))


def _at(tr: mechanics.Trajectory, t: float) -> int:
  return int(round(t / mechanics.STEP_S))


def test_hysteresis_loading_vs_unloading():
  seq = _probe(duration_s=20.0, amplitude_mm=8.0, frequency_hz=0.05)
  tr = _run_probe(seq)
  assert tr.contact[_at(tr, 1.0):].all()
  x = tr.tendon_mm
  top = int(np.argmax(x))
  up = slice(_at(tr, 0.5), top)  # wire pulled in (loading)
  down = slice(top, _at(tr, 19.5))  # released (unloading)
  assert np.all(np.diff(x[up]) >= -1e-9) and np.all(np.diff(x[down]) <= 1e-9)
  for level in (6.0, 8.0, 9.0):
    i = up.start + int(np.argmin(np.abs(x[up] - level)))
    j = down.start + int(np.argmin(np.abs(x[down] - level)))
    assert abs(x[i] - x[j]) < 0.01
    diff = np.abs(tr.force[i] - tr.force[j])
    assert diff.max() > 0.02, (level, tr.force[i], tr.force[j])


def test_pressing_gives_negative_fz_and_grows_with_pull():
  seq = _probe(duration_s=10.0, amplitude_mm=8.0, frequency_hz=0.05)
  tr = _run_probe(seq)
  assert np.all(tr.force[_at(tr, 0.05):, 1] < 0)
  # More wire pull presses harder: Fz at the top of the stroke well below its start.
  assert tr.force[-1, 1] < tr.force[_at(tr, 0.5), 1] - 0.05


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_tangential_sign_follows_image_x(direction):
  """A tip sliding towards +image x drags the phantom that way: Fx > 0 (and vice versa)."""
  # Inserting the body (direction +1) pushes the tip along the sheath axis, towards −image x.
  seq = _probe(duration_s=2.0, insertion_mm=direction * 0.8, insertion_hz=0.1)
  tr = _run_probe(seq, preload_mm=0.8)
  cath = mechanics.Catheter()
  i = _at(tr, 0.6)
  x0 = render.to_px(mechanics.chain(cath, seq, tr.q[i])[-1], 0.09)[0]
  x1 = render.to_px(mechanics.chain(cath, seq, tr.q[-1])[-1], 0.09)[0]
  assert tr.contact[i:].all()
  assert abs(x1 - x0) > 5.0
  assert np.sign(x1 - x0) == -direction
  fx = tr.force[i:, 0]
  assert np.all(np.sign(fx) == np.sign(x1 - x0)) and np.abs(fx).min() > 0.003


def test_the_statics_of_the_true_configuration_give_the_simulated_force():
  """tools/probe_statics.py inverts the joints' balance (k θ + c θ̇ = T r + τ(F)) for the tip force; on
  the simulator's own trajectory, sampled at 10 Hz like the camera, that gives the force it logged:
  the balance the mechanics integrate, and the force convention the sensor reports."""
  import importlib.util  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(__file__).resolve().parents[1] / 'tools' / 'probe_statics.py'
  spec = importlib.util.spec_from_file_location('probe_statics', path)
  probe = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(probe)
  seq = _probe(duration_s=20.0, amplitude_mm=8.0, frequency_hz=0.05)
  tr = _run_probe(seq)
  frames = slice(0, None, 20)  # 10 Hz
  psi1 = math.radians(seq.shaft_angle_deg) + tr.q[frames, 0] - math.radians(seq.tissue_angle_deg)
  force = probe.invert(psi1, tr.q[frames, :3], tr.t[frames], mechanics.Catheter())
  err = np.abs(force - tr.force[frames])[tr.contact[frames]]
  assert tr.contact[frames].mean() > 0.9
  assert np.median(err[:, 1]) < 1e-4 and np.median(err[:, 0]) < 2e-3   # seen 1e-5 and 4e-4 N
  assert np.abs(tr.force[frames]).mean() > 0.05                         # against forces of ~0.1 N
