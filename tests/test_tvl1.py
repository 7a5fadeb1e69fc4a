"""TV-L1 flow against OpenCV's DualTVL1 on frame pairs with a known flow, plus its building blocks."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from cforce.errors import ConfigError
from cforce.preprocess import color, tvl1
from cforce.preprocess.known_flow import end_point_error as epe
from cforce.preprocess.known_flow import known_flow_pair, texture

# The paper's Table II values (τ, nscales, warps, ε) and OpenCV's defaults otherwise, scale step 0.5.
PARAMS = dict(tau=0.125, lambda_=0.15, theta=0.3, nscales=15, warps=9, epsilon=0.04,
              innerIterations=30, outerIterations=10, scaleStep=0.5, gamma=0.0, medianFiltering=5)
SHAPE = (96, 128)


def opencv_flow(frame0, frame1, p=PARAMS):
  # Positional: the Python binding spells the inner-iterations keyword 'innnerIterations'.
  algo = cv2.optflow.DualTVL1OpticalFlow_create(
      p['tau'], p['lambda_'], p['theta'], p['nscales'], p['warps'], p['epsilon'],
      p['innerIterations'], p['outerIterations'], p['scaleStep'], p['gamma'], p['medianFiltering'])
  # OpenCV multiplies float input by 255.
  return algo.calc(frame0 / 255.0, frame1 / 255.0, None), algo


@pytest.mark.parametrize('magnitude', [1.0, 8.0])
def test_epe_no_worse_than_opencv(magnitude):
  frame0, frame1, truth = known_flow_pair(SHAPE, magnitude)
  ours = np.asarray(tvl1.tvl1_flow(frame0, frame1, **PARAMS))
  theirs, _ = opencv_flow(frame0, frame1)
  assert ours.shape == SHAPE + (2,) and ours.dtype == np.float32
  margin = int(np.ceil(np.abs(truth).max())) + 2
  ours_epe, theirs_epe = epe(ours, truth, margin), epe(theirs, truth, margin)
  assert ours_epe <= 1.1 * theirs_epe, (ours_epe, theirs_epe)
  # It really recovers the motion (zero flow would score the mean displacement).
  assert ours_epe < 0.05 * magnitude + 0.05
  # Over the whole frame, border included, too.
  assert epe(ours, truth, 0) <= 1.1 * epe(theirs, truth, 0) + 0.01


def test_translation_sign_convention():
  # frame0(p) = frame1(p + (2.5, -1.5)): the flow is (+2.5, -1.5) everywhere, as OpenCV returns it.
  shift = np.array([2.5, -1.5], np.float32)
  frame1 = texture(SHAPE, seed=3)
  yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]].astype(np.float64)
  frame0 = ndimage.map_coordinates(frame1.astype(np.float64), [yy + shift[1], xx + shift[0]],
                                   order=3, mode='reflect').astype(np.float32)
  ours = np.asarray(tvl1.tvl1_flow(frame0, frame1, **PARAMS))
  theirs, _ = opencv_flow(frame0, frame1)
  inner = (slice(8, -8), slice(8, -8))
  np.testing.assert_allclose(np.median(ours[inner], axis=(0, 1)), shift, atol=0.02)
  np.testing.assert_allclose(np.median(theirs[inner], axis=(0, 1)), shift, atol=0.02)


def test_second_call_at_same_shape_does_not_recompile():
  frame0, frame1, _ = known_flow_pair(SHAPE, 1.0, seed=5)
  tvl1.tvl1_flow(frame0, frame1, **PARAMS).block_until_ready()
  size = tvl1.tvl1_flow._cache_size()
  tvl1.tvl1_flow(frame1, frame0 + 1.0, **PARAMS).block_until_ready()
  assert tvl1.tvl1_flow._cache_size() == size


@pytest.mark.parametrize('shape, scale_step', [((96, 128), 0.5), ((96, 128), 0.8), ((33, 200), 0.5),
                                                ((31, 31), 0.5), ((480, 640), 0.5), ((45, 70), 0.7)])
def test_pyramid_levels_match_opencv(shape, scale_step):
  img = np.random.default_rng(0).uniform(0, 1, shape).astype(np.float32)
  algo = cv2.optflow.DualTVL1OpticalFlow_create(0.25, 0.15, 0.3, 15, 1, 0.01, 1, 1, scale_step, 0.0, 1)
  algo.calc(img, img, None)
  shapes = tvl1.pyramid_shapes(*shape, 15, scale_step)
  # OpenCV lowers its own scale count to the levels it kept.
  assert len(shapes) == algo.getScalesNumber()
  level = img
  for s in shapes[1:]:
    level = cv2.resize(level, None, fx=scale_step, fy=scale_step, interpolation=cv2.INTER_LINEAR)
    assert level.shape == s
  assert tvl1.pyramid_shapes(*shape, 2, scale_step) == shapes[:2]


def test_batch_matches_single_pairs():
  # One pyramid level and few warps: this compiles two more programs.
  params = dict(PARAMS, warps=3)
  shape = (24, 32)
  pairs = [known_flow_pair(shape, m, seed=s) for m, s in [(0.5, 7), (1.0, 8)]]
  f0 = np.stack([p[0] for p in pairs])
  f1 = np.stack([p[1] for p in pairs])
  batch = np.asarray(tvl1.tvl1_flow_batch(f0, f1, **params))
  assert batch.shape == (2,) + shape + (2,)
  for b in range(2):
    single = np.asarray(tvl1.tvl1_flow(f0[b], f1[b], **params))
    # The batch runs each stopping test until both pairs stopped, so allow extra refinement.
    assert np.abs(batch[b] - single).mean() < 0.02
    assert epe(batch[b], pairs[b][2], 4) < 0.1


def test_median_filter_and_resize_match_opencv():
  u = np.random.default_rng(1).normal(0, 3, (37, 45)).astype(np.float32)
  for k in (3, 5):
    np.testing.assert_array_equal(np.asarray(jax.jit(tvl1._median_filter, static_argnums=1)(u, k)),
                                  cv2.medianBlur(u, k))
  for fx, shape in [(0.5, (18, 22)), (0.8, (30, 36))]:
    np.testing.assert_allclose(np.asarray(tvl1._resize_linear(jnp.asarray(u), shape, (fx, fx))),
                               cv2.resize(u, None, fx=fx, fy=fx), atol=1e-4)
  up = np.asarray(tvl1._resize_linear(jnp.asarray(u), (75, 90), (75 / 37, 90 / 45)))
  np.testing.assert_allclose(up, cv2.resize(u, (90, 75)), atol=1e-4)


def test_warp_matches_opencv_remap_inside_the_frame():
  rng = np.random.default_rng(2)
  img = texture((40, 50), seed=4)
  u1 = rng.uniform(-3, 3, img.shape).astype(np.float32)
  u2 = rng.uniform(-3, 3, img.shape).astype(np.float32)
  flat = tvl1._pad_for_warp(jnp.asarray(img)[None])
  ours = np.asarray(tvl1._warp_bicubic(flat, jnp.asarray(u1), jnp.asarray(u2)))[0]
  yy, xx = np.mgrid[0:40, 0:50].astype(np.float32)
  theirs = cv2.remap(img, xx + u1, yy + u2, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
  inner = (slice(6, -6), slice(6, -6))
  # OpenCV quantises the sub-pixel position to 1/32 px; the texture's slope bounds what that costs.
  slope = np.abs(np.gradient(img)).max()
  assert np.abs(ours[inner] - theirs[inner]).max() <= slope / 32
  far = (np.arange(50)[None, :] + u1 < -2) | (np.arange(50)[None, :] + u1 > 51)
  assert np.all(ours[far] == 0)


@pytest.mark.parametrize('num_far', [0, 3, 600])
def test_warp_paths_give_the_same_bits(num_far):
  # Small displacements take the select path; a few far pixels add gathered rows; many, whole-frame
  # gathers. Each must equal gathering every tap.
  h, w = SHAPE
  assert h * w >= tvl1._NEAR_MIN_PIXELS and 3 <= tvl1._FIX_ROWS < h  # all three paths reachable
  rng = np.random.default_rng(5)
  img = texture(SHAPE, seed=6)
  planes = tvl1._pad_for_warp(jnp.stack([img, 0.5 * img, -img]))
  warp = jax.jit(tvl1._warp_bicubic)
  gather = jax.jit(lambda p, u1, u2: tvl1._gather_warp(p[1], u1, u2, jnp.arange(float(h)), SHAPE))
  for lo, hi in [(-1.5, 1.5), (-3.0, 0.9), (-0.9, 2.9)]:  # each start of the select path's run
    u = rng.uniform(lo, hi, (2,) + SHAPE).astype(np.float32)
    far = rng.integers(0, h * w, num_far)
    u[0].reshape(-1)[far] = rng.uniform(-30, 30, num_far)
    np.testing.assert_array_equal(np.asarray(warp(planes, u[0], u[1])),
                                  np.asarray(gather(planes, u[0], u[1])))


def test_rgb_to_gray_matches_opencv():
  rgb = np.random.default_rng(3).integers(0, 256, (7, 9, 3)).astype(np.float32)
  np.testing.assert_allclose(np.asarray(color.rgb_to_gray(rgb)), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY),
                             rtol=1e-6, atol=1e-3)


@pytest.mark.parametrize('bad', [dict(gamma=0.1), dict(scaleStep=1.0), dict(medianFiltering=4),
                                 dict(warps=0)])
def test_rejects_unsupported_parameters(bad):
  frame = np.zeros(SHAPE, np.float32)
  with pytest.raises(ConfigError):
    tvl1.tvl1_flow(frame, frame, **bad)
