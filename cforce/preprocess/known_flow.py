"""Frame pairs with a known optical flow, for scoring flow estimators (tests and benchmarks).

frame1 is a smooth random texture; frame0 is frame1 sampled at p + flow(p) with cubic splines, so the
true flow satisfies frame1(p + flow(p)) = frame0(p) — the convention of cforce.preprocess.tvl1 and
OpenCV's DualTVL1.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def texture(shape: tuple[int, int], seed: int) -> np.ndarray:
  """(H, W) float32 in [20, 235]: random texture with fine, middle and coarse detail."""
  rng = np.random.default_rng(seed)
  img = np.zeros(shape)
  for sigma, amp in [(1.0, 0.4), (2.5, 1.0), (6.0, 1.0)]:
    n = ndimage.gaussian_filter(rng.standard_normal(shape), sigma)
    img += amp * n / n.std()
  img = (img - img.min()) / (img.max() - img.min())
  return (20 + 215 * img).astype(np.float32)


def known_flow_pair(shape: tuple[int, int], magnitude: float, seed: int = 0):
  """Returns (frame0, frame1, flow): (H, W) float32 frames and their (H, W, 2) float32 flow (x, y) px.

  The flow is smooth (a sinusoid over the frame) with components of about `magnitude` px.
  """
  h, w = shape
  frame1 = texture(shape, seed)
  rng = np.random.default_rng(seed + 1)
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
  flow = np.zeros((h, w, 2))
  for c in range(2):
    a = rng.uniform(-1, 1, 4)
    flow[..., c] = 0.6 + 0.2 * a[0] + 0.3 * np.sin(2 * np.pi * (xx / w * a[1] + yy / h * a[2]) + 3 * a[3])
  flow = (magnitude * flow).astype(np.float32)
  frame0 = ndimage.map_coordinates(frame1.astype(np.float64), [yy + flow[..., 1], xx + flow[..., 0]],
                                   order=3, mode='reflect').astype(np.float32)
  return frame0, frame1, flow


def end_point_error(flow: np.ndarray, truth: np.ndarray, margin: int = 0) -> float:
  """Mean end-point error in px, `margin` px away from the border (where the truth leaves the frame)."""
  err = np.linalg.norm(np.asarray(flow) - truth, axis=-1)
  h, w = err.shape
  return float(err[margin:h - margin, margin:w - margin].mean())
