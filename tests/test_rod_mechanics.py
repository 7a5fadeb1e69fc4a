"""Tests of the Cosserat-rod catheter mechanics (cforce.data.rod.mechanics)."""

import dataclasses
import math

import numpy as np
import pytest

from cforce.data.rod import mechanics as m

VIEW_MM = (640 * 0.09, 480 * 0.09)


def _press(tissue_angle_deg: float, tension_n: float, *, settle_s: float = 0.4, depth_mm: float = 0.3,
           mu_s: float = 0.7):
  """A free rod bent by 1 N whose lowest contact sphere is put `depth_mm` into a fixed phantom, then
  pulled with `tension_n`; returns the rod settled in contact (the stage does not move)."""
  cath = m.Catheter()
  rod = m.equilibrium(cath, 1.0)
  t_hat, n_hat = m.phantom_frame(tissue_angle_deg)
  pts = m._contact_points_mm(rod)
  level = float((pts @ n_hat).min()) - cath.radius_mm + depth_mm
  origin = pts[-1] - (float(pts[-1] @ n_hat) - level) * n_hat
  rod.set_phantom(tissue_angle_deg, origin, k_n=0.16, hc_damping=0.8, k_t=2.0, mu_s=mu_s,
                  mu_k=0.9 * mu_s)
  rod.p[m._FIXED_T] = tension_n
  rod.advance(0.0, settle_s)
  return rod


def test_more_tendon_bends_further_and_matches_euler_bernoulli():
  cath = m.Catheter()
  tensions = [0.25, 1.0, 2.0, 4.0, 8.0]
  angles = [m.tip_angle_rad(m.equilibrium(cath, t)) for t in tensions]
  assert all(b > a > 0.0 for a, b in zip(angles, angles[1:])), angles
  # Small deflection: a cantilever under the end couple M = T·r over the section turns its tip by
  # M·L/EI (the stiff shaft and tip add < 1 %).
  closed = tensions[0] * cath.tendon_offset_mm * cath.deflect_mm / cath.ei_deflect
  assert angles[0] == pytest.approx(closed, rel=0.03)
  # Constant moment: the section bends into a circular arc even at large deflection.
  assert angles[-1] == pytest.approx(8.0 * closed / 0.25, rel=0.05)


def test_in_contact_more_tendon_presses_harder():
  fz = []
  for tension in (1.0, 2.0, 4.0):
    fz.append(_press(-20.0, tension).state[m._FZ])
  assert fz[0] < 0.0
  assert abs(fz[2]) > abs(fz[1]) > abs(fz[0]), fz


def test_logged_force_is_minus_the_phantoms_push_in_the_phantom_frame():
  # Horizontal phantom, catheter pointing left: pressing straight down on it.
  rod = _press(0.0, 3.0)
  fx, fz = rod.state[m._FX], rod.state[m._FZ]
  on_rod = rod.node_force.sum(0)  # the phantom's force on the rod's nodes, world frame
  assert fz < -0.01
  np.testing.assert_allclose([fx, fz], [-on_rod[0], -on_rod[1]], rtol=1e-12, atol=1e-15)
  # A tilted phantom: the same identity after rotating into its frame.
  rod = _press(-30.0, 3.0)
  t_hat, n_hat = m.phantom_frame(-30.0)
  on_rod = rod.node_force.sum(0)
  np.testing.assert_allclose(rod.state[[m._FX, m._FZ]], [-on_rod @ t_hat, -on_rod @ n_hat],
                             rtol=1e-12, atol=1e-15)
  assert n_hat[1] > 0 and t_hat[0] > 0  # out of the tissue, towards increasing x
  # Withdrawing the catheter (its base moves to +x) drags the tissue under the tip to +x; inserting
  # it drags the tissue to −x.
  for sign in (1.0, -1.0):
    rod = _press(0.0, 3.0, mu_s=0.8)
    fx0 = rod.state[m._FX]
    # s = ∓a·(1 − cos ωt): 2 mm back into (out of) the sheath after 1 s.
    rod.p[m._SAMP], rod.p[m._SW], rod.p[m._SPH] = sign * 1.0e-3, 2 * math.pi * 0.5, math.pi / 2
    rod.advance(0.0, 1.0)
    assert rod.state[m._SLIDE] == pytest.approx(-sign * 2e-3, abs=0.2e-3)
    # The tip slides: friction at its kinetic limit μ_k·|Fz| = 0.72·|Fz|, in the drag direction.
    assert sign * rod.state[m._FX] > 0.6 * abs(rod.state[m._FZ]) > 0.0, (sign, fx0, rod.state)


def _sequence(seed: int, duration_s: float = 1.5):
  rng = np.random.default_rng(seed)
  cath = m.draw_catheter(rng, True)
  setup = m.draw_setup(rng, cath, duration_s, VIEW_MM)
  frames = 0.03 + 0.1 * np.arange(int((duration_s - 0.05) / 0.1))
  return cath, setup, m.simulate(cath, setup, frames, rng)


def test_same_seed_gives_bit_identical_trajectories():
  a, b = _sequence(3, 0.6)[2], _sequence(3, 0.6)[2]
  for field in dataclasses.fields(m.Trajectory):
    x, y = getattr(a, field.name), getattr(b, field.name)
    if isinstance(x, np.ndarray):
      assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), field.name
    else:
      assert x == y or (math.isnan(x) and math.isnan(y)), field.name
  c = _sequence(4, 0.6)[2]
  assert not np.array_equal(a.log_force, c.log_force)


def test_stage_stops_after_the_detection_threshold():
  cath, setup, traj = _sequence(0, 2.5)
  measured = np.hypot(*traj.log_force.T)
  first = int(np.argmax(measured > m.DETECT_THRESHOLD_N))
  assert measured[first] > m.DETECT_THRESHOLD_N
  assert traj.detect_time_s == pytest.approx(traj.log_t[first])
  assert traj.stop_time_s == pytest.approx(traj.detect_time_s + setup.stage_latency_s)
  moving = traj.frame_times < traj.stop_time_s - 1e-9
  held = ~moving
  assert held.any() and moving.sum() >= 2
  np.testing.assert_allclose(np.diff(traj.stage_mm[moving]),
                             setup.stage_speed_mm_s * np.diff(traj.frame_times[moving]), rtol=1e-6)
  np.testing.assert_array_equal(traj.stage_mm[held], traj.held_stage_mm)
  assert traj.held_stage_mm == pytest.approx(setup.stage_speed_mm_s * traj.stop_time_s)
  assert traj.contact[held].all()
