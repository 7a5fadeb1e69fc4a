"""Morphology primitives against OpenCV and scikit-image on random masks."""

import cv2
import jax
import numpy as np
import pytest
import skimage.measure
import skimage.morphology
import skimage.segmentation

from cforce.preprocess import morphology

OPS = {
    'dilate': (morphology.dilate, lambda x, k, a: cv2.dilate(x, k, anchor=a)),
    'erode': (morphology.erode, lambda x, k, a: cv2.erode(x, k, anchor=a)),
    'opening': (morphology.opening, lambda x, k, a: cv2.morphologyEx(x, cv2.MORPH_OPEN, k, anchor=a)),
    'closing': (morphology.closing, lambda x, k, a: cv2.morphologyEx(x, cv2.MORPH_CLOSE, k, anchor=a)),
}


@pytest.mark.parametrize('name', sorted(OPS))
def test_rectangles_equal_opencv(name):
  ours, theirs = OPS[name]
  rng = np.random.default_rng(0)
  # A batch of masks of several densities, one compilation per element size and anchor.
  x = rng.random((6, 29, 43)) < np.linspace(0.2, 0.8, 6)[:, None, None]
  for kh, kw in [(1, 1), (1, 6), (7, 1), (2, 2), (4, 9), (11, 5)]:
    ay, ax = int(rng.integers(0, kh)), int(rng.integers(0, kw))
    kernel = np.ones((kh, kw), np.uint8)
    for anchor, cv_anchor in [((ay, ax), (ax, ay)), (None, (-1, -1))]:
      got = np.asarray(jax.jit(lambda m: ours(m, (kh, kw), anchor))(x))
      for i in range(len(x)):
        want = theirs(x[i].astype(np.uint8), kernel, cv_anchor) > 0
        np.testing.assert_array_equal(got[i], want, err_msg=f'{name} {kh}x{kw} anchor {anchor}')


def test_large_rectangle_at_frame_size_equals_opencv():
  rng = np.random.default_rng(1)
  x = rng.random((120, 160)) < 0.7
  kernel = np.ones((21, 37), np.uint8)
  got = jax.jit(lambda m: (morphology.closing(m, (21, 37)), morphology.opening(m, (21, 37))))(x)
  np.testing.assert_array_equal(np.asarray(got[0]), cv2.morphologyEx(x.astype(np.uint8), cv2.MORPH_CLOSE, kernel) > 0)
  np.testing.assert_array_equal(np.asarray(got[1]), cv2.morphologyEx(x.astype(np.uint8), cv2.MORPH_OPEN, kernel) > 0)


@pytest.mark.parametrize('length', [1, 2, 3, 5, 8, 13, 14, 100])
def test_line_decomposition_covers_the_line(length):
  steps = morphology.line_steps(length)
  offsets = {0}
  for r in steps:
    offsets |= {o + r for o in offsets}
  assert offsets == set(range(length))
  assert len(steps) <= max(1, int(np.ceil(np.log2(length))) + 1) or length == 1


def test_clear_border_equals_skimage():
  rng = np.random.default_rng(2)
  x = rng.random((8, 41, 57)) < np.linspace(0.3, 0.6, 8)[:, None, None]
  got = np.asarray(jax.jit(jax.vmap(morphology.clear_border))(x))
  for i in range(len(x)):
    np.testing.assert_array_equal(got[i], skimage.segmentation.clear_border(x[i]))


def test_reconstruct_equals_skimage():
  rng = np.random.default_rng(3)
  mask = rng.random((6, 50, 70)) < 0.55
  marker = mask & (rng.random(mask.shape) < 0.01)
  got = np.asarray(jax.jit(jax.vmap(morphology.reconstruct))(marker, mask))
  for i in range(len(mask)):
    want = skimage.morphology.reconstruction(marker[i].astype(np.uint8), mask[i].astype(np.uint8),
                                             method='dilation', footprint=np.ones((3, 3))) > 0
    np.testing.assert_array_equal(got[i], want)


def test_largest_marked_component_equals_skimage():
  rng = np.random.default_rng(4)
  masks = rng.random((6, 40, 60)) < 0.45
  markers = rng.random(masks.shape) < 0.02
  markers[0] = False  # nothing marked: empty result
  got = np.asarray(jax.jit(jax.vmap(morphology.largest_marked_component))(markers, masks))
  assert not got[0].any()
  for marker, mask, ours in zip(markers[1:], masks[1:], got[1:]):
    labels = skimage.measure.label(mask, connectivity=2)
    marked = np.unique(labels[marker & mask])
    marked = marked[marked > 0]
    areas = np.array([(labels == v).sum() for v in marked])
    best = marked[np.argmax(areas)]  # ties: the first in raster order, as skimage numbers them
    np.testing.assert_array_equal(ours, labels == best)
