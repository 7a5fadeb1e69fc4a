"""Shape images against NumPy/OpenCV crops and resizes."""

import cv2
import numpy as np
import pytest

from cforce.preprocess import shape


def scene(h=48, w=64, seed=0):
  rng = np.random.default_rng(seed)
  frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
  mask = np.zeros((h, w), bool)
  mask[10:30, 5:50] = True
  mask[rng.random((h, w)) < 0.05] = True
  return frame, mask


def test_crop_box():
  assert shape.crop_box((480, 640)) == (-80.0, 0.0, 640.0, 640.0)
  assert shape.crop_box((640, 480)) == (0.0, -80.0, 640.0, 640.0)
  assert shape.crop_box((480, 640), 'roi', (10, 20, 100, 200)) == (10.0, 20.0, 100.0, 200.0)
  with pytest.raises(ValueError):
    shape.crop_box((480, 640), 'roi')
  with pytest.raises(ValueError):
    shape.crop_box((480, 640), 'middle')


def test_identity_window_is_the_masked_frame():
  frame, mask = scene(32, 32)
  got = np.asarray(shape.masked_frame(frame, mask, np.array([0, 0, 32, 32], np.float32), 32))
  np.testing.assert_array_equal(got, frame * mask[..., None])
  np.testing.assert_array_equal(np.asarray(shape.mask_image(mask, np.array([0, 0, 32, 32]), 32)), mask * 255)


def test_roi_crop_equals_slicing():
  frame, mask = scene()
  got = np.asarray(shape.masked_frame(frame, mask, np.array([10, 20, 16, 16], np.float32), 16))
  np.testing.assert_array_equal(got, (frame * mask[..., None])[10:26, 20:36])


def test_letterboxed_frame_equals_padded_opencv_resize():
  frames, masks = zip(*(scene(seed=s) for s in range(3)))
  frames, masks = np.stack(frames), np.stack(masks)
  images, box = shape.shape_images(frames, masks, 32, antialias=False)
  assert box == (-8.0, 0.0, 64.0, 64.0)
  for f, m, got in zip(frames, masks, np.asarray(images)):
    padded = np.zeros((64, 64, 3), np.uint8)
    padded[8:56] = f * m[..., None]
    want = cv2.resize(padded, (32, 32), interpolation=cv2.INTER_AREA)  # factor 2: 2x2 means
    assert np.abs(got.astype(int) - want).max() <= 1
    assert not got[:4].any() and not got[-4:].any()  # the letterbox bands are black


def test_antialiased_shrink_keeps_the_mean_and_blacks_out_background():
  frame, mask = scene()
  images, _ = shape.shape_images(frame[None], mask[None], 16)
  img = np.asarray(images[0]).astype(float)
  masked = (frame * mask[..., None]).astype(float)
  # Letterboxed 64 -> 16: the square window's mean equals the padded masked frame's mean.
  assert abs(img.mean() - masked.sum() / (64 * 64 * 3)) < 1.0
  empty, _ = shape.shape_images(frame[None], np.zeros_like(mask)[None], 16)
  assert not np.asarray(empty).any()
