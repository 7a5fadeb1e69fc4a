"""cforce.data.sim.rig: each named shift changes what it names, and only that; randomized rigs."""

import math

import numpy as np
import pytest

from cforce import sim as sim_cli
from cforce.data import recording
from cforce.data import sim
from cforce.data.sim import render
from cforce.data.sim import rig as rig_lib
from cforce.errors import ConfigError
from cforce.preprocess import tip_angle

SEED, FRAMES = 7, 6


def _seq(name):
  return sim.simulate_sequence(np.random.default_rng(SEED), FRAMES, rig=rig_lib.named(name))


@pytest.fixture(scope='module')
def nominal():
  return _seq('nominal')


def test_the_nominal_rig_is_the_default(nominal):
  plain = sim.simulate_sequence(np.random.default_rng(SEED), FRAMES)
  np.testing.assert_array_equal(plain.frames, nominal.frames)
  np.testing.assert_array_equal(plain.background, nominal.background)
  assert 'rig' not in nominal.meta


def test_a_camera_shift_moves_the_image_and_leaves_the_physics(nominal):
  moved = _seq('camera')
  r = rig_lib.named('camera')
  np.testing.assert_array_equal(moved.truth['q'], nominal.truth['q'])
  np.testing.assert_array_equal(moved.force_log, nominal.force_log)
  m = r.camera_matrix(render.WIDTH, render.HEIGHT)
  want = nominal.truth['joints_px'] @ m[:, :2].T + m[:, 2]
  np.testing.assert_allclose(moved.truth['joints_px'], want, atol=1e-3)
  # The roll turns the tissue line with the tip: the angle between them is the same.
  assert moved.meta['tissue_angle_deg'] == pytest.approx(nominal.meta['tissue_angle_deg'] + r.roll_deg)
  np.testing.assert_allclose(moved.truth['tip_angle_deg'], nominal.truth['tip_angle_deg'], atol=1e-4)
  assert moved.meta['rig']['roll_deg'] == r.roll_deg
  # The electrode's pixels moved with the camera: its centroid is the mapped nominal centroid.
  for k in (0, FRAMES - 1):
    cy, cx = np.argwhere(nominal.truth['electrode_mask'][k]).mean(0)
    my, mx = np.argwhere(moved.truth['electrode_mask'][k]).mean(0)
    np.testing.assert_allclose([mx, my], m[:, :2] @ [cx, cy] + m[:, 2], atol=0.6)
  # And the frames show it there: the tip angle read off the moved frames matches the truth.
  got = tip_angle.tip_angles(moved.frames, moved.meta['tissue_angle_deg'], moved.meta['mm_per_px'])
  err = np.abs(np.asarray(tip_angle.fold_deg(np.asarray(got.angle_deg) - moved.truth['tip_angle_deg'])))
  assert np.all(np.asarray(got.valid)) and np.all(err < 1.0)


def test_render_shifts_change_the_look_not_the_force(nominal):
  for name in rig_lib.RENDER_SHIFTS:
    if name == 'zoom':  # another scale: the same world, other pixels
      continue
    s = _seq(name)
    np.testing.assert_array_equal(s.force_log, nominal.force_log, err_msg=name)
    assert np.abs(s.frames.astype(int) - nominal.frames).mean() > 0.5, name
  lit = _seq('lighting')
  ratio = lit.background.astype(float).mean() / nominal.background.astype(float).mean()
  assert ratio == pytest.approx(rig_lib.named('lighting').exposure, abs=0.02)


def test_sensor_noise_and_blur_have_the_asked_size():
  noise = render.sensor_noise(np.random.default_rng(0), (200, 200), 4.5)
  assert noise.std() == pytest.approx(4.5, rel=0.03) and abs(noise.mean()) < 0.05
  k = render.motion_kernel(np.random.default_rng(1), 5.0)
  assert k.sum() == pytest.approx(1.0, abs=1e-5)
  yy, xx = np.mgrid[:k.shape[0], :k.shape[1]] - (k.shape[0] - 1) / 2
  cov = np.cov(np.stack([xx.ravel(), yy.ravel()]), aweights=k.ravel())
  # A uniform segment of length L has variance L² / 12 along it and none across.
  major, minor = np.sqrt(np.linalg.eigvalsh(cov)[::-1] * 12)
  assert major == pytest.approx(5.0, rel=0.2) and minor < 1.5
  assert render.motion_kernel(np.random.default_rng(1), 0.0) is None


def test_a_stiffer_catheter_bends_less_for_the_same_actuation(nominal):
  stiff = _seq('stiff')
  assert sim.catheter(rig_lib.named('stiff')).bending_stiffness == 210.0
  assert stiff.meta['amplitude_mm'] == nominal.meta['amplitude_mm']
  bend = lambda s: np.abs(s.truth['q'][:, :3]).sum(1).max()
  assert bend(stiff) < bend(nominal)


def test_randomized_rigs_are_drawn_per_sequence_and_reproducible():
  a = sim.sequence_rigs(6, 3, randomize=True)
  assert a == sim.sequence_rigs(6, 3, randomize=True)
  assert a != sim.sequence_rigs(6, 4, randomize=True)
  assert len({r.roll_deg for r in a}) == 6 and all(r.name == rig_lib.RANDOMIZED for r in a)
  assert all(r.backdrop == 'card' for r in a)  # the woven backdrop stays a held-out scene
  assert all(r.bending_stiffness == rig_lib.NOMINAL.bending_stiffness for r in a)
  assert sim.sequence_rigs(2, 3, rig='noise') == [rig_lib.named('noise')] * 2
  with pytest.raises(ValueError, match='does not combine'):
    sim.sequence_rigs(2, 3, rig='noise', randomize=True)
  with pytest.raises(ValueError, match='unknown rig'):
    rig_lib.named('fisheye')
  assert not math.isnan(a[0].exposure)


def test_the_sim_command_films_a_named_rig(tmp_path, capsys):
  assert sim_cli.main(['--out', str(tmp_path), '--num_sequences', '1', '--rig', 'noise', '--progress=false']) == 0
  assert '(prb world, noise rig)' in capsys.readouterr().out
  rec = recording.load_recording(tmp_path / 'seq_0000')
  assert rec.meta['rig']['noise_sigma'] == rig_lib.named('noise').noise_sigma
  with pytest.raises(ConfigError, match='drop --rig=noise'):
    sim_cli.main(['--out', str(tmp_path), '--randomize', '--rig', 'noise'])
