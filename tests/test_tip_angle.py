"""Tip angle: second moments against scikit-image, the pipeline on drawn and simulated frames."""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.measure

from cforce.data import sim
from cforce.preprocess import tip_angle

H, W = 240, 320
MM_PER_PX = 0.09


def rect_poly(center, length, width, theta_deg):
  """Corners (4, 2) x-right/y-down of a rectangle whose long axis has orientation theta (atan2(-dy, dx))."""
  t = math.radians(theta_deg)
  d = np.array([math.cos(t), -math.sin(t)])
  n = np.array([-d[1], d[0]])
  c = np.asarray(center, np.float64)
  return np.array([c + a * length / 2 * d + b * width / 2 * n for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def fill(img, poly, value):
  cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], value, cv2.LINE_AA, 4)


def test_fold():
  a = jnp.array([-270.0, -180.0, -90.0, -89.0, 0.0, 90.0, 91.0, 180.0, 269.0])
  np.testing.assert_allclose(np.asarray(tip_angle.fold_deg(a)), [90, 0, 90, -89, 0, 90, -89, 0, 89], atol=1e-4)


def test_orientation_equals_skimage_regionprops():
  rng = np.random.default_rng(0)
  orient = jax.jit(tip_angle.orientation_deg)
  for theta in np.concatenate([[0.0, 45.0, 90.0, -45.0], rng.uniform(-90, 90, 12)]):
    img = np.zeros((96, 128), np.uint8)
    length, width = rng.uniform(20, 60), rng.uniform(6, 18)
    fill(img, rect_poly(rng.uniform(45, 80, 2), length, width, theta), 255)
    mask = img > 127
    props = skimage.measure.regionprops(mask.astype(np.uint8))[0]
    ours, area, centroid = orient(mask)
    # skimage: angle from the row axis to the major axis; theta = that angle - 90 deg, folded.
    want = float(tip_angle.fold_deg(math.degrees(props.orientation) - 90.0))
    assert abs(float(tip_angle.fold_deg(ours - want))) < 1e-3, theta
    assert abs(float(tip_angle.fold_deg(ours - theta))) < 2.0
    assert int(area) == props.area
    np.testing.assert_allclose(np.asarray(centroid), props.centroid[::-1], atol=1e-3)


def drawn_frame(theta_deg, rng, *, tip=True):
  """Dark scene with a bright 4x2 mm tip electrode, three 1x2 mm rings behind it and bright clutter."""
  img = np.full((H, W, 3), 70, np.uint8)
  img += rng.integers(0, 6, img.shape, dtype=np.uint8)
  px = 1 / MM_PER_PX
  c = np.array([160.0, 120.0]) + rng.uniform(-10, 10, 2)
  t = math.radians(theta_deg)
  d = np.array([math.cos(t), -math.sin(t)])
  if tip:
    fill(img, rect_poly(c, 4 * px, 2 * px, theta_deg), (205, 205, 200))
  for k in range(3):
    fill(img, rect_poly(c - (4.5 + 3 * k) * px * d, 1 * px, 2 * px, theta_deg), (205, 205, 200))
  fill(img, rect_poly((10, 20), 80, 60, 10), (230, 230, 230))  # a large bright patch on the border
  cv2.circle(img, (280, 200), 4, (240, 240, 240), -1)  # a small bright speck
  return img


def test_pipeline_on_drawn_electrodes():
  rng = np.random.default_rng(1)
  phi = -22.0
  sizes = tip_angle.sizes_px(MM_PER_PX)
  for theta in [0.0, 30.0, 45.0, 60.0, 89.0, -15.0, -45.0, -75.0]:
    frame = drawn_frame(theta, rng)
    res = tip_angle.tip_angle(frame, phi, MM_PER_PX, method='paper')
    assert bool(res.valid)
    # The kept pixels are exactly the thresholded electrode: its 8-connected component of gray > 0.6.
    labels = skimage.measure.label(frame @ np.array([0.299, 0.587, 0.114]) > 0.6 * 255, connectivity=2)
    cx, cy = np.round(np.asarray(res.centroid_xy)).astype(int)
    want = labels == labels[cy, cx]
    got = np.asarray(tip_angle.electrode_mask(frame, closing_px=sizes[0], probe_px=sizes[1]))
    np.testing.assert_array_equal(got, want)
    # Within the rasterisation error of a 44 x 22 px antialiased bar.
    assert abs(float(tip_angle.fold_deg(res.axis_deg - theta))) < 1.5, theta
    assert abs(float(tip_angle.fold_deg(res.angle_deg - res.axis_deg + phi))) < 1e-4
    # The measured reading (no plate: the frame's own split, the width given) finds the same bar.
    ours = tip_angle.tip_angle(frame, phi, MM_PER_PX, electrode_width_mm=2.0)
    assert bool(ours.valid) and abs(float(tip_angle.fold_deg(ours.axis_deg - theta))) < 1.5, theta


def test_no_electrode_is_flagged():
  for method in tip_angle.METHODS:
    res = tip_angle.tip_angle(drawn_frame(20.0, np.random.default_rng(2), tip=False), -20.0, MM_PER_PX,
                              method=method, electrode_width_mm=2.0)
    assert not bool(res.valid) and np.isnan(float(res.angle_deg)) and np.isnan(float(res.axis_deg)), method


def test_structuring_element_sizes():
  closing, probe = tip_angle.sizes_px(0.09)
  assert closing == 3
  # The probe square fits inside the 2 mm electrode at any angle but not inside a 1 mm ring.
  assert probe * math.sqrt(2) <= 2 / 0.09 and probe > 1 / 0.09
  with pytest.raises(ValueError):
    tip_angle.sizes_px(0.0)


@pytest.fixture(scope='module')
def simulated():
  # Seed 11's electrode stays within 6 deg of horizontal, where the binary rim's staircase is worst.
  return [sim.simulate_sequence(np.random.default_rng(seed), 30) for seed in (11, 21)]


def test_tip_angle_matches_the_simulator(simulated):
  errors = {'coverage': [], 'binary': []}
  for seq in simulated:
    for name, opts in [('coverage', dict(background=seq.background)), ('binary', dict(method='paper', edge_ramp=None))]:
      res = tip_angle.tip_angles(seq.frames, seq.meta['tissue_angle_deg'], seq.meta['mm_per_px'], **opts)
      assert np.asarray(res.valid).all()
      errors[name].append(np.abs(np.asarray(tip_angle.fold_deg(res.angle_deg - seq.truth['tip_angle_deg']))))
      # The kept component is the simulator's tip electrode.
      electrode = seq.truth['electrode_mask'].sum((1, 2))
      assert (np.abs(np.asarray(res.area_px) - electrode) < 0.1 * electrode).all()
  for name, e in errors.items():
    e = np.concatenate(e)
    print(f'tip angle ({name} moments): {100 * (e <= 1).mean():.1f} % within 1 deg, median error '
          f'{np.median(e):.3f} deg, max {e.max():.2f} deg')
  coverage, binary = np.concatenate(errors['coverage']), np.concatenate(errors['binary'])
  # The default, the measured reading's coverage weights against the local scene level.
  assert (coverage <= 0.3).mean() >= 0.99 and np.median(coverage) < 0.06
  # The paper's binary region, at its raster floor (seen 0.23 deg median, 93 % within 1.5 deg).
  assert (binary <= 1.5).mean() >= 0.9 and np.median(binary) > 3 * np.median(coverage)


def test_local_background_is_the_ring_mean_nearby():
  """Each pixel's scene level is the mean of the ring 2-3 px outside the electrode within the window
  around it, tube-dark pixels left out (against OpenCV's box filter), the default where there is none."""
  from cforce.preprocess import morphology  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  g = rng.uniform(60.0, 160.0, (60, 80)).astype(np.float32)
  mask = np.zeros((60, 80), bool)
  mask[20:35, 15:50] = True
  got = np.asarray(tip_angle.local_background(jnp.asarray(g), jnp.asarray(mask), 120.0))
  ring = (np.asarray(morphology.dilate(jnp.asarray(mask), (7, 7))) & ~np.asarray(morphology.dilate(jnp.asarray(mask), (3, 3)))
          & (g > tip_angle.DARK_LEVEL)).astype(np.float32)
  k = (tip_angle.BACKGROUND_WINDOW, tip_angle.BACKGROUND_WINDOW)
  total = cv2.boxFilter(g * ring, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
  count = cv2.boxFilter(ring, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
  want = np.where(count > 0.5, total / np.maximum(count, 1.0), 120.0)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
  assert (got[:5, :5] == 120.0).all() and (count > 0.5).sum() > 500


def _err(res, seq):
  return np.abs(np.asarray(tip_angle.fold_deg(np.asarray(res.angle_deg) - seq.truth['tip_angle_deg'])))


def test_bright_scene_reads_or_flags(simulated):
  """A scene brighter than the paper's fixed level (0.6 * 255), in the frames and the plate alike (a
  lit phantom and backdrop): each frame reads within 1 deg or is flagged, never a constant or 0."""
  seq = simulated[0]
  cath = seq.truth['mask']
  lift = lambda img: np.clip(172.0 + 0.3 * (img.astype(np.float32) - 120.0), 0, 255)  # scene -> ~165..185
  frames = np.where(cath[..., None], seq.frames, lift(seq.frames)).astype(np.uint8)
  plate = lift(seq.background).astype(np.uint8)
  g = frames @ np.array([0.299, 0.587, 0.114])
  assert (((g > 170) & ~cath).sum((1, 2)) > 100_000).all()
  phi, s = seq.meta['tissue_angle_deg'], seq.meta['mm_per_px']
  old = tip_angle.tip_angles(frames, phi, s, method='paper')
  assert (~np.asarray(old.valid) | (_err(old, seq) > 1.0)).all()  # the fixed level fails here
  res = tip_angle.tip_angles(frames, phi, s, plate)
  valid = np.asarray(res.valid)
  e = _err(res, seq)
  assert valid.mean() >= 0.8
  assert (e[valid] < 1.0).all(), e
  assert np.isnan(np.asarray(res.angle_deg)[~valid]).all()


def test_hidden_electrode_is_flagged(simulated):
  """The electrode painted over with the plate (hidden behind something the colour of the scene), or
  not in view at all (the empty scene): NaN and valid False."""
  seq = simulated[1]
  phi, s = seq.meta['tissue_angle_deg'], seq.meta['mm_per_px']
  width = tip_angle.measure_width_px(seq.frames[0], seq.background) * s
  hide = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                   for m in seq.truth['electrode_mask'][:6]])
  frames = np.where(hide[..., None], seq.background, seq.frames[:6])
  res = tip_angle.tip_angles(np.concatenate([frames, seq.background[None]]), phi, s, seq.background,
                             electrode_width_mm=width)
  assert not np.asarray(res.valid).any()
  assert np.isnan(np.asarray(res.angle_deg)).all() and np.isnan(np.asarray(res.axis_deg)).all()
  # The same frames unpainted read.
  assert np.asarray(tip_angle.tip_angles(seq.frames[:6], phi, s, seq.background).valid).all()


def test_width_measured_and_metadata_checked(simulated):
  """The tube's width against the plate is the simulated catheter's 2 mm; metadata that contradicts
  it is not used."""
  seq = simulated[0]
  s = seq.meta['mm_per_px']
  w = tip_angle.measure_width_px(seq.frames[0], seq.background)
  assert abs(w * s - 2.0) < 0.15
  assert tip_angle.electrode_width({'diameter_mm': 2.1}, s, w) == (2.1, 'diameter_mm')
  assert tip_angle.electrode_width({'electrode_width_mm': 7.0}, s, w)[1] == 'measured'
  assert tip_angle.measure_width_px(seq.frames[0], None) is None
  assert tip_angle.electrode_width({}, s, None)[1] == 'nominal'
