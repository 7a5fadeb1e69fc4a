"""cforce.preprocess.centerline: the descriptor of a drawn catheter whose geometry is known exactly."""

import math

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.preprocess import centerline, tip_angle

SCALE = 0.09  # mm per px


def _draw(tip_xy, heading_deg, kink_mm=None, kink_deg=0.0, length_mm=34.0):
  """A 640 x 480 frame and its mask: a 2 mm tube of `length_mm` from the distal tip at `tip_xy` (px)
  running proximally along `heading_deg` (CCW on screen), bent by `kink_deg` at `kink_mm` from the
  tip, with the 4 mm bright tip electrode. Returns (frame, mask, joints) with joints the polyline."""
  frame = np.full((480, 640, 3), 120, np.uint8)
  mask = np.zeros((480, 640), np.uint8)
  a = math.radians(heading_deg)
  d = np.array([math.cos(a), -math.sin(a)])
  p0 = np.asarray(tip_xy, np.float64)
  pts = [p0]
  if kink_mm is None:
    pts.append(p0 + length_mm / SCALE * d)
  else:
    k = p0 + kink_mm / SCALE * d
    b = math.radians(heading_deg + kink_deg)
    pts += [k, k + (length_mm - kink_mm) / SCALE * np.array([math.cos(b), -math.sin(b)])]
  width = int(round(2.0 / SCALE))
  shift = 4
  fix = lambda p: tuple(int(round(v * 16)) for v in p)
  for a_, b_ in zip(pts[:-1], pts[1:]):
    cv2.line(frame, fix(a_), fix(b_), (35, 38, 45), width, cv2.LINE_AA, shift)
    cv2.line(mask, fix(a_), fix(b_), 1, width, cv2.LINE_8, shift)
  e = p0 + 4.0 / SCALE * d
  cv2.line(frame, fix(p0 + 0.5 * width * d), fix(e), (225, 225, 220), width, cv2.LINE_AA, shift)
  return frame, mask.astype(bool), np.array(pts)


def _features(frame, mask, tissue_deg):
  tip = tip_angle.tip_angle(frame, tissue_deg, SCALE)
  assert bool(tip.valid)
  return np.asarray(centerline.features(frame, jnp.asarray(mask), tip.centroid_xy, tip.axis_deg, tip.valid,
                                        jnp.float32(tissue_deg), mm_per_px=SCALE))


@pytest.mark.parametrize('heading', [0.0, 23.0, -35.0, 160.0])
def test_straight_tube_in_any_orientation(heading):
  """A straight tube: no bend anywhere, the points lie on its axis at their distance from the
  electrode's centroid (in the tissue's frame), and the traced length is the tube's."""
  tissue = -20.0
  frame, mask, _ = _draw((320 - 150 * math.cos(math.radians(heading)), 240 + 150 * math.sin(math.radians(heading))),
                         heading)
  f = _features(frame, mask, tissue)
  k = len(centerline.ARC_MM)
  bend, x, y = f[:k], f[k:2 * k], f[2 * k:3 * k]
  inside = np.asarray(centerline.ARC_MM) < 30.0
  np.testing.assert_allclose(bend[inside], 0.0, atol=math.radians(0.3))
  rel = math.radians(heading - tissue)
  # The tube's slice of an annulus of radius r centres at the mean of sqrt(r² − v²) over the tube's
  # width (v in ±1 mm): r − 1/(6r) along the axis.
  r = np.asarray(centerline.ARC_MM)[inside]
  along = r - 1.0 / (6.0 * r)
  np.testing.assert_allclose(x[inside], along * math.cos(rel), atol=0.03)
  np.testing.assert_allclose(y[inside], along * math.sin(rel), atol=0.03)
  assert f[3 * k] == pytest.approx(34.0, abs=1.2)  # the tube's area over its width (round caps add)
  assert f[-1] == 1.0


def test_a_kink_shows_in_the_bend_beyond_it():
  frame, mask, _ = _draw((150, 300), 10.0, kink_mm=14.0, kink_deg=12.0)
  f = _features(frame, mask, -15.0)
  arc = np.asarray(centerline.ARC_MM)
  bend = np.degrees(f[:len(arc)])
  # Chords between band centroids: entirely before the kink, none; entirely beyond it, all of it.
  before = arc + 2.0 < 14.0
  beyond = (arc - 3.0 > 14.0 + 1.0) & (arc < 30.0)
  np.testing.assert_allclose(bend[before], 0.0, atol=0.4)
  np.testing.assert_allclose(bend[beyond], 12.0, atol=0.5)


def test_no_electrode_gives_zeros():
  frame, mask, _ = _draw((150, 300), 10.0)
  out = centerline.features(frame, jnp.asarray(mask), jnp.zeros(2), jnp.float32(0.0), jnp.array(False),
                            jnp.float32(-15.0), mm_per_px=SCALE)
  assert np.all(np.asarray(out) == 0.0)
  assert len(centerline.feature_names()) == centerline.num_features() == out.shape[0]
