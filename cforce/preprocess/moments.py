"""Moments of the extracted shape: the catheter's geometry in six numbers per frame.

The force shows in how the distal section deflects, and the mask's area, centroid and second central
moments follow that deflection (the tip angle of `cforce.preprocess.tip_angle` measures the tip
electrode alone). They feed the classical baseline (`cforce.baselines`) and, with `model.use_geometry`,
the shape stream of the networks beside the tip angle.
"""

from __future__ import annotations

import numpy as np

NAMES = ('area', 'cx', 'cy', 'mu20', 'mu11', 'mu02')


def shape_moments(shape: np.ndarray) -> np.ndarray:
  """Per-frame moments of shape images.

  Args:
    shape: (T, S, S, 3) uint8 shape images, black outside the catheter (a pixel is catheter where any
      channel is non-zero).

  Returns:
    (T, 6) float32: area (fraction of the image), centroid cx, cy (units of S, x right, y down) and
    central moments mu20, mu11, mu02 (units of S²), each normalised by the area. An empty mask gives
    zero area, centroid and moments.
  """
  shape = np.asarray(shape)
  return mask_moments(shape.max(axis=-1) > 0)


def mask_moments(mask: np.ndarray) -> np.ndarray:
  """`shape_moments` of (T, H, W) boolean masks: lengths in units of the width W (x right, y down),
  area as a fraction of H·W."""
  mask = np.asarray(mask).astype(np.float64)
  t, h, w = mask.shape
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) / w
  m00 = mask.sum((1, 2))
  safe = np.maximum(m00, 1.0)
  cx = (mask * xx).sum((1, 2)) / safe
  cy = (mask * yy).sum((1, 2)) / safe
  dx = xx[None] - cx[:, None, None]
  dy = yy[None] - cy[:, None, None]
  mu20 = (mask * dx * dx).sum((1, 2)) / safe
  mu11 = (mask * dx * dy).sum((1, 2)) / safe
  mu02 = (mask * dy * dy).sum((1, 2)) / safe
  return np.stack([m00 / (h * w), cx, cy, mu20, mu11, mu02], axis=1).astype(np.float32)
