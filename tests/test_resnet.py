"""ResNet module: shapes, names, striding, BatchNorm constants, normalisation (numerics vs Keras / torch
are in test_convert.py)."""

import os

os.environ["KERAS_BACKEND"] = "jax"  # before keras is imported anywhere in this process

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.models import resnet


def _shapes(depth, variant="torchvision", width=8, in_channels=3, hw=(64, 96), **kw):
  model = resnet.ResNet(depth=depth, variant=variant, width=width, in_channels=in_channels, **kw)
  x = jnp.zeros((2, *hw, in_channels))
  variables = jax.eval_shape(model.init, jax.random.key(0), x)
  return model, variables, jax.eval_shape(functools.partial(model.apply, return_stages=True), variables, x)


def _random_variables(model, x, seed=0):
  """Concrete variables without model.init (whose per-parameter PRNG programs are slow to compile on CPU)."""
  rng = np.random.default_rng(seed)

  def fill(path, s):
    leaf = path[-1].key
    if leaf == "kernel":
      return rng.normal(0, np.sqrt(2 / np.prod(s.shape[:-1])), s.shape).astype(np.float32)
    if leaf in ("scale", "var"):
      return rng.uniform(0.5, 1.5, s.shape).astype(np.float32)
    return rng.normal(0, 0.1, s.shape).astype(np.float32)

  return jax.tree_util.tree_map_with_path(fill, jax.eval_shape(model.init, jax.random.key(0), x))


@pytest.mark.parametrize("depth", [18, 34, 50, 101, 152])
def test_stage_shapes_and_feature_dim(depth):
  _, _, out = _shapes(depth)
  expansion = 1 if depth < 50 else 4
  assert out["stem"].shape == (2, 32, 48, 8) and out["pool"].shape == (2, 16, 24, 8)
  for s, (h, w) in zip(range(2, 6), [(16, 24), (8, 12), (4, 6), (2, 3)]):
    assert out[f"stage{s}"].shape == (2, h, w, 8 * 2 ** (s - 2) * expansion)
  assert out["features"].shape == (2, resnet.feature_dim(depth, 8))
  assert resnet.feature_dim(depth) == (2048 if depth >= 50 else 512)
  assert resnet.feature_dim(depth, 16) == resnet.feature_dim(depth) // 4


def test_module_names_biases_and_collections():
  _, kv, _ = _shapes(50, "keras")
  _, tv, _ = _shapes(50, "torchvision")
  blocks = {f"stage{s}_block{b}" for s, n in zip(range(2, 6), (3, 4, 6, 3)) for b in range(1, n + 1)}
  for v in (kv, tv):
    assert set(v["params"]) == {"conv1", "bn1"} | blocks
    assert set(v["batch_stats"]) == {"bn1"} | blocks
    assert set(v["params"]["stage3_block1"]) == {"conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "proj_conv", "proj_bn"}
    assert set(v["params"]["stage3_block2"]) == {"conv1", "bn1", "conv2", "bn2", "conv3", "bn3"}
    assert set(v["batch_stats"]["stage3_block1"]["proj_bn"]) == {"mean", "var"}
  assert set(kv["params"]["stage3_block1"]["conv2"]) == {"kernel", "bias"}
  assert set(tv["params"]["stage3_block1"]["conv2"]) == {"kernel"}
  _, v18, _ = _shapes(18)
  assert "proj_conv" not in v18["params"]["stage2_block1"] and "proj_conv" in v18["params"]["stage3_block1"]


@pytest.mark.parametrize("variant,strided", [("keras", "conv1"), ("torchvision", "conv2")])
def test_stride_sits_in_first_1x1_for_keras_and_3x3_for_torchvision(variant, strided):
  model = resnet.ResNet(depth=50, variant=variant, width=8)
  x = jnp.zeros((1, 64, 64, 3))
  variables = jax.eval_shape(model.init, jax.random.key(0), x)
  _, state = jax.eval_shape(functools.partial(model.apply, capture_intermediates=True, mutable=["intermediates"]),
                            variables, x)
  block = state["intermediates"]["stage3_block1"]
  sizes = {name: block[name]["__call__"][0].shape[1] for name in ("conv1", "conv2", "conv3", "proj_conv")}
  assert sizes["proj_conv"] == sizes["conv3"] == 8  # stage3 input is 16x16
  assert sizes[strided] == 8 and sizes["conv1"] == (8 if variant == "keras" else 16)


@pytest.mark.parametrize("variant,eps", [("keras", 1.001e-5), ("torchvision", 1e-5)])
def test_batchnorm_epsilon_and_running_average_momentum(variant, eps):
  model = resnet.ResNet(depth=18, variant=variant, width=4)
  x = jax.random.normal(jax.random.key(1), (2, 32, 32, 3))

  variables = _random_variables(model, x)

  @jax.jit
  def run(variables, x):
    # Running variance 0: the stem BN's output is (conv - mean) / sqrt(eps) * scale + bias.
    stats = {**variables["batch_stats"], "bn1": {"mean": jnp.full((4,), 0.3), "var": jnp.zeros((4,))}}
    variables = {**variables, "batch_stats": stats}
    apply = functools.partial(model.apply, variables, x, capture_intermediates=True,
                              mutable=["intermediates", "batch_stats"])
    return apply(train=False)[1]["intermediates"], apply(train=True)[1]

  captured, trained = run(variables, x)
  conv = np.asarray(captured["conv1"]["__call__"][0])
  bn = np.asarray(captured["bn1"]["__call__"][0])
  scale, bias = variables["params"]["bn1"]["scale"], variables["params"]["bn1"]["bias"]
  np.testing.assert_allclose(bn, (conv - 0.3) / np.sqrt(eps) * scale + bias, rtol=1e-5, atol=1e-3)
  other = 1e-5 if variant == "keras" else 1.001e-5  # the other variant's epsilon must not pass
  assert not np.allclose(bn, (conv - 0.3) / np.sqrt(other) * scale + bias, rtol=1e-5, atol=1e-3)
  # torch momentum 0.1 == flax 0.9; flax keeps the biased batch variance.
  np.testing.assert_allclose(trained["batch_stats"]["bn1"]["mean"], 0.9 * 0.3 + 0.1 * conv.mean((0, 1, 2)),
                             rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(trained["batch_stats"]["bn1"]["var"], 0.1 * conv.var((0, 1, 2)), rtol=1e-4, atol=1e-6)


def test_flow_input_channels_and_dtype():
  _, v, out = _shapes(101, "torchvision", width=4, in_channels=20, hw=(32, 32))
  assert v["params"]["conv1"]["kernel"].shape == (7, 7, 20, 4)
  _, v, out = _shapes(50, "keras", width=4, hw=(32, 32), dtype=jnp.bfloat16)
  assert out["features"].dtype == jnp.bfloat16 and v["params"]["conv1"]["kernel"].dtype == jnp.float32
  model = resnet.ResNet(depth=18, in_channels=20, width=4)
  with pytest.raises(ValueError, match="20"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))
  with pytest.raises(ValueError, match="variant"):
    jax.eval_shape(resnet.ResNet(depth=18, variant="caffe").init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))
  with pytest.raises(ValueError, match="depth"):
    resnet.feature_dim(26)


def test_normalize_matches_keras_preprocess_input_and_torchvision_constants():
  from keras.applications import resnet as keras_resnet
  img = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3)).astype(np.uint8)
  np.testing.assert_allclose(resnet.normalize(img, "keras_caffe"),
                             keras_resnet.preprocess_input(img.astype(np.float32)), rtol=0, atol=1e-4)
  px = np.array([[[255, 0, 128]]], np.uint8)
  want = [(1 - 0.485) / 0.229, (0 - 0.456) / 0.224, (128 / 255 - 0.406) / 0.225]
  np.testing.assert_allclose(resnet.normalize(px, "torchvision")[0, 0], want, rtol=1e-6)
  assert resnet.normalize(px, "torchvision").dtype == jnp.float32
  flow = np.array([0, 128, 255], np.uint8)
  np.testing.assert_allclose(resnet.normalize(flow, "flow"), [0, 128 / 255, 1], rtol=1e-6)
  np.testing.assert_allclose(resnet.normalize(flow, "flow_centered"), [-1, 0, 127 / 128], rtol=1e-6)
  with pytest.raises(ValueError, match="3 RGB"):
    resnet.normalize(np.zeros((4, 4, 20)), "keras_caffe")
  with pytest.raises(ValueError, match="kind"):
    resnet.normalize(px, "imagenet")
