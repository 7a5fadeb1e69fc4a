"""cforce.preprocess.links: the joints' bending read off a drawn catheter whose geometry is known
exactly, and off simulated frames against the simulator's joint chain."""

import math
import pathlib

import numpy as np
import pytest

from cforce.data import recording, sim
from cforce.preprocess import links, tip_angle

SCALE = 0.09  # mm per px


def _wrap_deg(a):
  return (a + 180.0) % 360.0 - 180.0


def _draw(tip_xy, electrode_deg, bends_deg, rng):
  """A 640 x 480 RGB frame of a 2 mm tube on a textured, noisy scene: from the distal tip at `tip_xy`
  (px) the 4 mm bright electrode and 0.5 mm of tube run proximally along `electrode_deg` (CCW on
  screen) to joint 3; the tube turns by −bends_deg[0] there, runs 12 mm to joint 2, turns by
  −bends_deg[1], 10.5 mm to joint 1, turns by −bends_deg[2], and runs 15 mm further. Returns the
  frame and each straight run's proximal heading, degrees."""
  h, w = 480, 640
  headings = [electrode_deg]
  for b in bends_deg:
    headings.append(headings[-1] - b)
  lengths = (4.5, 12.0, 10.5, 15.0)
  pts = [np.asarray(tip_xy, np.float64)]
  for hd, ln in zip(headings, lengths):
    a = math.radians(hd)
    pts.append(pts[-1] + ln / SCALE * np.array([math.cos(a), -math.sin(a)]))
  # Coverage from each pixel centre's exact distance to the straight runs (and signed distance to
  # the electrode's rectangle): clip(r − d + ½, 0, 1), computed here segment by segment.
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
  half = 1.0 / SCALE  # the tube's and the electrode's half-width, px
  a = math.radians(electrode_deg)
  end = pts[0] + 4.0 / SCALE * np.array([math.cos(a), -math.sin(a)])

  def along_across(p, q):
    u = (q - p) / np.linalg.norm(q - p)
    t = (xx - p[0]) * u[0] + (yy - p[1]) * u[1]
    return t, np.abs(-(xx - p[0]) * u[1] + (yy - p[1]) * u[0]), np.linalg.norm(q - p)

  dist = np.full((h, w), np.inf)
  for p, q in [(end, pts[1])] + list(zip(pts[1:-1], pts[2:])):
    t, v, length = along_across(p, q)
    dist = np.minimum(dist, np.hypot(np.clip(t, 0, length) - t, v))
  t, v, length = along_across(pts[0], end)
  electrode_sdf = np.maximum(np.abs(t - 0.5 * length) - 0.5 * length, v - half)
  tube_a = np.clip(half - dist + 0.5, 0.0, 1.0)[..., None]
  metal_a = np.clip(0.5 - electrode_sdf, 0.0, 1.0)[..., None]
  scene = 135.0 + 8.0 * np.sin(xx / 37.0) * np.cos(yy / 53.0)
  scene[(xx % 56) < 1] -= 6.0  # a faint grid line every 5 mm
  scene = np.repeat(scene[..., None], 3, axis=-1)
  img = scene * (1 - tube_a) + np.array([30.0, 34.0, 42.0]) * tube_a
  img = img * (1 - metal_a) + np.array([215.0, 215.0, 210.0]) * metal_a
  img += rng.normal(0.0, 2.0, img.shape)
  return np.clip(np.round(img), 0, 255).astype(np.uint8), headings


def _read(frame, tissue_deg):
  tip = tip_angle.tip_angle(frame, tissue_deg, SCALE)
  assert bool(tip.valid)
  return links.read(frame, np.asarray(tip.centroid_xy), float(tip.axis_deg), True, tissue_deg, SCALE)


@pytest.mark.parametrize('electrode_deg, bends_deg', [(0.0, (8.0, 5.0, 3.0)), (23.0, (-12.0, 7.5, 2.0)),
                                                     (-35.0, (4.0, -3.0, 10.0)), (150.0, (15.0, 9.0, -4.0))])
def test_drawn_bends_are_read_to_hundredths_of_a_degree(electrode_deg, bends_deg):
  """bend_1 and the last link's attitude come from the tube's edges (within 0.03°); bend_0 involves
  the electrode's moments axis (`tip_angle`), good to a few tenths."""
  tissue = -20.0
  a = math.radians(electrode_deg)
  tip_xy = (320 - 160 * math.cos(a), 240 + 160 * math.sin(a))
  frame, headings = _draw(tip_xy, electrode_deg, bends_deg, np.random.default_rng(0))
  values, ok = _read(frame, tissue)
  assert ok.all()
  got = np.degrees(values)
  assert abs(_wrap_deg(got[0] - bends_deg[0])) < 0.3
  assert abs(_wrap_deg(got[1] - bends_deg[1])) < 0.03
  attitude = _wrap_deg(headings[2] - tissue)
  attitude = attitude - 180.0 if attitude > 90 else attitude + 180.0 if attitude <= -90 else attitude
  assert abs(got[2] - attitude) < 0.03


def test_a_bend_change_of_a_twentieth_of_a_degree_shows():
  """The reading resolves the joint motions the force lives in: 0.05° and 0.1° more at joint 2, with
  the link next to it near an image axis (where an edge's sub-pixel phase hardly changes), move
  bend_1 by 0.05° and 0.1° within 0.02° (each reading the mean over three noise draws)."""
  def bend_1(b2):
    return np.mean([np.degrees(_read(_draw((200, 260), 10.0, (6.0, b2, 2.0), np.random.default_rng(s))[0],
                                     -15.0)[0][1]) for s in range(3)])
  base = bend_1(4.0)
  for more in (0.05, 0.1):
    assert abs(bend_1(4.0 + more) - base - more) < 0.02


def test_no_electrode_or_no_tube_reads_nothing():
  frame = np.full((480, 640, 3), 130, np.uint8)
  values, ok = links.read(frame, np.array([320.0, 240.0]), 0.0, False, -20.0, SCALE)
  assert not ok.any() and not values.any()
  values, ok = links.read(frame, np.array([320.0, 240.0]), 0.0, True, -20.0, SCALE)  # an electrode, no tube
  assert not ok.any() and not values.any()


def test_live_filling_keeps_the_last_reading_and_offline_fills_the_start():
  values = np.array([[0, 0], [1, 0], [0, 2], [3, 4]], np.float32)
  ok = np.array([[False, False], [True, False], [False, True], [True, True]])
  last, live = None, []
  for v, k in zip(values, ok):
    filled, last = links.carry_forward(v, k, last)
    live.append(filled)
  np.testing.assert_array_equal(np.stack(live), [[0, 0], [1, 0], [1, 2], [3, 4]])
  np.testing.assert_array_equal(links.fill_leading(np.stack(live), ok), [[1, 2], [1, 2], [1, 2], [3, 4]])


def _truth(joints, tissue_deg):
  """The descriptor of the simulator's joint chain (sheath exit, base, J1, J2, J3, tip end), degrees."""
  return np.degrees(np.concatenate([links.true_reading(joints), [links.true_attitude(joints, tissue_deg)]]))


def test_true_reading_of_a_known_chain():
  """Joint chain headings 30°, 20°, 12° (proximal direction of electrode, link 2, link 1), tissue −15°:
  bends 10° and 8°, attitude 27°."""
  pts = [np.zeros(2)]
  for hd in (12.0, 12.0, 12.0, 20.0, 30.0):  # built from the sheath exit towards the tip: reversed
    pts.append(pts[-1] - 50.0 * np.array([math.cos(math.radians(hd)), -math.sin(math.radians(hd))]))
  np.testing.assert_allclose(np.degrees(links.true_reading(np.array(pts))), [10.0, 8.0], atol=1e-9)
  assert abs(math.degrees(links.true_attitude(np.array(pts), -15.0)) - 27.0) < 1e-9


def test_simulated_frames_against_the_true_joint_chain(tmp_path):
  """On the simulator's frames (its own renderer: shading, rings, phantom, sheath) the edge-read
  windows are within 0.05° of the true links (median), the electrode's bend within 0.08°."""
  sim.simulate_dataset(tmp_path, 2, 7, 'small', progress=False)
  errors, found = [], []
  for path in recording.list_recordings(tmp_path):
    rec = recording.load_recording(path)
    tissue, scale = rec.meta['tissue_angle_deg'], rec.meta['mm_per_px']
    for frame, joints in zip(rec.frames, rec.truth['joints_px']):
      tip = tip_angle.tip_angle(frame, tissue, scale)
      values, ok = links.read(frame, np.asarray(tip.centroid_xy), float(tip.axis_deg), bool(tip.valid), tissue, scale)
      found.append(ok)
      errors.append(np.where(ok, np.abs(np.degrees(values) - _truth(joints, tissue)), np.nan))
  errors, found = np.array(errors), np.array(found)
  assert found.mean(axis=0).min() >= 0.9
  median = np.nanmedian(errors, axis=0)
  print("links reading, median |error| (deg):", median.round(4), "95th percentile:", np.nanpercentile(errors, 95, axis=0).round(4))
  # Seen: the electrode's bend 0.055 deg median, 0.21 deg at the 95th percentile (0.087 and 0.65 while
  # the renderer darkened the electrode's rim and locked its edges to the pixel grid).
  assert median[0] < 0.08 and median[1] < 0.05 and median[2] < 0.05, median
  assert np.nanpercentile(errors[:, 0], 95) < 0.4


def test_the_stage_reads_the_catheter_its_parameters_name():
  """params['links'] sets the reader's windows (another catheter's links); the stage then reads what
  links.read reads with them, and a wrong count or an unknown key is one ConfigError."""
  import types  # pylint: disable=g-import-not-at-top
  from cforce.errors import ConfigError  # pylint: disable=g-import-not-at-top
  from cforce.preprocess import stages  # pylint: disable=g-import-not-at-top
  tissue = -20.0
  frame, _ = _draw((200, 260), 10.0, (6.0, 4.0, 2.0), np.random.default_rng(0))
  tip = tip_angle.tip_angle(frame, tissue, SCALE)
  windows = ((6.0, 10.5), (17.0, 21.0))
  ctx = types.SimpleNamespace(meta={'tissue_angle_deg': tissue, 'mm_per_px': SCALE},
                              params={'links': {'windows_mm': [list(w) for w in windows]}})
  _, out = stages._links_step(stages._links_init(ctx), {'tip': tip, 'frame': frame})  # pylint: disable=protected-access
  want, _ = links.read(frame, np.asarray(tip.centroid_xy), float(tip.axis_deg), True, tissue, SCALE,
                       windows_mm=windows)
  default, _ = _read(frame, tissue)
  np.testing.assert_allclose(out['links'][:-1], want, rtol=1e-6)
  assert not np.allclose(want, default, rtol=0, atol=1e-9)  # the windows were used
  for bad, match in (({'windows_mm': [[6.0, 10.0]]}, '2 windows'), ({'window': 1}, 'unknown parameter')):
    ctx.params = {'links': bad}
    with pytest.raises(ConfigError, match=match):
      stages._links_init(ctx)  # pylint: disable=protected-access


def test_the_shape_probe_scores_every_entry_of_the_reading():
  """tools/probe_shape.py's readout error covers all K + 1 entries of `links.read`, over the frames
  where each was read."""
  import importlib.util  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(__file__).resolve().parents[1] / 'tools' / 'probe_shape.py'
  spec = importlib.util.spec_from_file_location('probe_shape', path)
  probe = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(probe)
  k = links.num_features()
  true = np.zeros((4, k))
  got = np.radians(np.array([[0.1, 0.02, 0.01], [0.3, 0.04, 0.03], [9.0, 0.02, 0.01], [0.1, 0.02, 0.05]]))
  ok = np.ones((4, k), bool)
  ok[2, 0] = False  # a frame whose electrode bend was not read: its value is not an error
  out = probe.links_readout_error([{'links': got, 'links_true': true, 'links_ok': ok}])
  np.testing.assert_allclose(out['median deg'], [0.1, 0.02, 0.02], atol=1e-6)
  assert out['read fraction'] == [0.75, 1.0, 1.0]
