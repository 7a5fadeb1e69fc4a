"""Flow encoding: quantisation round trip, causal stacking layout, resizing that rescales vectors."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.preprocess import flow_encoding as fe


def test_encode_hand_values():
  # (f + 20) * 255 / 40, rounded: -20 -> 0, 0 -> 127.5 -> 128, 10 -> 191.25 -> 191, 20 -> 255.
  f = np.array([[-20.0, 0.0], [10.0, 20.0], [-35.0, 99.0]], np.float32)
  q = np.asarray(fe.encode(f, bound=20.0))
  assert q.dtype == np.uint8
  np.testing.assert_array_equal(q, [[0, 128], [191, 255], [0, 255]])
  assert fe.ZERO_CODE == 128


@pytest.mark.parametrize("bound", [1.0, 20.0])
def test_round_trip_within_quantisation_error(bound):
  rng = np.random.default_rng(0)
  f = rng.uniform(-1.5 * bound, 1.5 * bound, size=(4, 9, 7, 2)).astype(np.float32)
  back = np.asarray(fe.decode(fe.encode(f, bound), bound))
  assert back.dtype == np.float32
  err = np.abs(back - np.clip(f, -bound, bound))
  # Half a quantisation step (2 bound / 255 per step), plus float slack.
  assert err.max() <= bound / 255 + 1e-5 * bound
  # Not a trivially coarse code: the error really is spread over the whole half step.
  assert err.max() > 0.8 * bound / 255
  # Every code decodes to the value that encodes back to it.
  codes = np.arange(256, dtype=np.uint8)
  np.testing.assert_array_equal(np.asarray(fe.encode(fe.decode(codes, bound), bound)), codes)


def _stack_reference(flow, num_steps, fill):
  t_len = flow.shape[0]
  out = np.empty(flow.shape[:-1] + (2 * num_steps,), flow.dtype)
  for t in range(t_len):
    for k in range(num_steps):
      src = t - num_steps + 1 + k
      out[t, ..., 2 * k:2 * k + 2] = flow[src] if src >= 0 else (flow[0] if fill == "edge" else fill)
  return out


@pytest.mark.parametrize("dtype,fill", [(np.float32, 0.0), (np.uint8, 128)])
def test_stack_layout_and_zero_padding(dtype, fill):
  rng = np.random.default_rng(1)
  flow = rng.integers(0, 255, size=(5, 3, 4, 2)).astype(dtype)
  out = np.asarray(fe.stack(flow, 3))
  assert out.shape == (5, 3, 4, 6) and out.dtype == dtype
  np.testing.assert_array_equal(out, _stack_reference(flow, 3, fill))
  # Newest step last: the last two channels are the step itself.
  np.testing.assert_array_equal(out[..., 4:6], flow)
  # Step 0 sees two padded steps, then itself.
  np.testing.assert_array_equal(out[0, ..., 0:4], np.full((3, 4, 4), fill, dtype))


def test_stack_edge_padding_and_batch_dims():
  rng = np.random.default_rng(2)
  flow = rng.normal(size=(2, 4, 3, 3, 2)).astype(np.float32)  # (B, T, H, W, 2)
  out = np.asarray(fe.stack(flow, 4, pad="edge"))
  assert out.shape == (2, 4, 3, 3, 8)
  for b in range(2):
    np.testing.assert_array_equal(out[b], _stack_reference(flow[b], 4, "edge"))
  np.testing.assert_array_equal(np.asarray(fe.stack(flow, 1)), flow)


def test_resize_rescales_constant_flow():
  flow = np.broadcast_to(np.array([6.0, -4.0], np.float32), (40, 60, 2))
  half = np.asarray(fe.resize(flow, (20, 30)))
  np.testing.assert_allclose(half, np.broadcast_to([3.0, -2.0], (20, 30, 2)), atol=1e-5)
  # Anisotropic: x follows the width ratio, y the height ratio.
  aniso = np.asarray(fe.resize(flow, (10, 120)))
  np.testing.assert_allclose(aniso, np.broadcast_to([12.0, -1.0], (10, 120, 2)), atol=1e-5)


def test_resize_matches_opencv_bilinear_upsampling():
  rng = np.random.default_rng(3)
  small = cv2.GaussianBlur(rng.normal(0, 3, size=(12, 16, 2)).astype(np.float32), (0, 0), 2)
  ours = np.asarray(fe.resize(small, (36, 32)))
  ref = cv2.resize(small, (32, 36), interpolation=cv2.INTER_LINEAR) * np.array([2.0, 3.0], np.float32)
  np.testing.assert_allclose(ours, ref, atol=1e-4)


def test_crop_resize_matches_opencv_on_an_integer_window():
  rng = np.random.default_rng(4)
  field = cv2.GaussianBlur(rng.normal(0, 3, size=(30, 40, 2)).astype(np.float32), (0, 0), 2)
  top, left, height, width = 6, 10, 12, 16
  ours = np.asarray(fe.crop_resize(field, (top, left, height, width), (24, 24)))
  window = field[top:top + height, left:left + width]
  ref = cv2.resize(window, (24, 24), interpolation=cv2.INTER_LINEAR) * np.array([24 / 16, 24 / 12],
                                                                                np.float32)
  # Inside the window the samples agree; at its edge OpenCV clamps to the window while the crop
  # reads the neighbouring pixels outside it.
  np.testing.assert_allclose(ours[2:-2, 2:-2], ref[2:-2, 2:-2], atol=1e-4)
  # The whole field as the window is a plain resize.
  np.testing.assert_allclose(np.asarray(fe.crop_resize(field, (0, 0, 30, 40), (15, 20))),
                             np.asarray(fe.resize(field, (15, 20))), atol=1e-5)


def test_crop_resize_box_can_be_traced():
  rng = np.random.default_rng(5)
  field = rng.normal(size=(20, 24, 2)).astype(np.float32)
  f = jax.jit(lambda x, box: fe.crop_resize(x, box, (10, 10)))
  for box in [(2.0, 3.0, 10.0, 12.0), (0.0, 0.0, 20.0, 24.0)]:
    np.testing.assert_allclose(np.asarray(f(field, jnp.asarray(box))),
                               np.asarray(fe.crop_resize(field, box, (10, 10))), atol=1e-5)
