"""ResNet v1 / v1.5 feature extractors (flax.linen) whose weights convert from Keras and torchvision.

Two variants share one module tree, so one name map serves both converters
(`cforce.models.convert`):

- ``'keras'``: keras-applications ResNet50/101/152 (v1). The stride of a downsampling bottleneck sits
  in its first 1x1 conv, every conv has a bias, BatchNorm epsilon is 1.001e-5.
- ``'torchvision'``: torchvision resnet18...152 (v1.5). The stride sits in the 3x3 conv, convs have
  no bias, BatchNorm epsilon is 1e-5. The UCF101 two-stream flow ResNets share this layout.

Every convolution is padded with explicit (before, after) pairs: Flax's ``'SAME'`` pads a stride-2
3x3 conv (0, 1) where Keras' ZeroPadding2D and torch pad (1, 1) — same output shape, shifted
result. The stem's max-pool pads with -inf where Keras zero-pads; its input is a ReLU output
(>= 0), so both give the same values.

Module names (stable, mirrored by the converters):

  conv1, bn1                          stem (Keras conv1_conv / conv1_bn; torch conv1 / bn1)
  stage{2..5}_block{1..n}/conv{1,2,3}, bn{1,2,3}
                                      Keras conv{s}_block{b}_{i}_conv / _bn; torch layer{s-1}.{b-1}.conv{i}
  stage{s}_block1/proj_conv, proj_bn  the projection shortcut (Keras _0_conv / _0_bn; torch downsample.0/.1)

BatchNorm statistics live in the ``batch_stats`` collection; momentum 0.9 here is torch's 0.1.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

VARIANTS = ("keras", "torchvision")
NORMALIZATIONS = ("keras_caffe", "torchvision", "flow", "flow_centered")

# depth -> (block kind, blocks per stage for stages 2..5)
_ARCH: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}
_EPSILON = {"keras": 1.001e-5, "torchvision": 1e-5}
_BN_MOMENTUM = 0.9  # torch momentum 0.1: running = 0.9 * running + 0.1 * batch
_EXPANSION = {"basic": 1, "bottleneck": 4}

# ImageNet statistics used by the pretrained weights' own preprocessing.
_CAFFE_MEAN_BGR = np.array([103.939, 116.779, 123.68], np.float32)
_TORCH_MEAN_RGB = np.array([0.485, 0.456, 0.406], np.float32)
_TORCH_STD_RGB = np.array([0.229, 0.224, 0.225], np.float32)


def architecture(depth: int) -> tuple[str, tuple[int, int, int, int]]:
  """Returns (block kind 'basic'|'bottleneck', blocks per stage 2..5) for a supported depth."""
  if depth not in _ARCH:
    raise ValueError(f"ResNet depth must be one of {sorted(_ARCH)}, got {depth}")
  return _ARCH[depth]


def feature_dim(depth: int, width: int = 64) -> int:
  """Length of the pooled feature vector: 2048*width/64 (depth >= 50) or 512*width/64 (18, 34)."""
  kind, _ = architecture(depth)
  return 8 * width * _EXPANSION[kind]


def normalize(x: Any, kind: str) -> jnp.ndarray:
  """Maps 0..255-valued images (uint8 or float, (..., C) channels last) to a backbone's input.

  Args:
    x: (..., 3) RGB images for 'keras_caffe' / 'torchvision'; (..., 2L) encoded flow for the flow kinds
      (128 ~ zero displacement, as cforce.preprocess.flow_encoding writes it).
    kind:
      'keras_caffe' — keras.applications.resnet.preprocess_input: RGB -> BGR, minus the ImageNet
        BGR mean (103.939, 116.779, 123.68); no scaling.
      'torchvision' — x / 255, minus mean (0.485, 0.456, 0.406), over std (0.229, 0.224, 0.225).
      'flow' — x / 255 in [0, 1], the two-stream UCF101 convention (flow JPEGs through torchvision's
        ToTensor, no mean subtraction), which the UCF101 flow ResNet101 weights were trained on.
      'flow_centered' — (x - 128) / 128, zero displacement -> 0, range about [-1, 1].

  Returns:
    float32 array of x's shape.
  """
  x = jnp.asarray(x, jnp.float32)
  if kind == "keras_caffe":
    _check_rgb(x, kind)
    return x[..., ::-1] - _CAFFE_MEAN_BGR
  if kind == "torchvision":
    _check_rgb(x, kind)
    return (x / 255.0 - _TORCH_MEAN_RGB) / _TORCH_STD_RGB
  if kind == "flow":
    return x / 255.0
  if kind == "flow_centered":
    return (x - 128.0) / 128.0
  raise ValueError(f"normalization kind must be one of {NORMALIZATIONS}, got {kind!r}")


def _check_rgb(x: jnp.ndarray, kind: str) -> None:
  if x.shape[-1] != 3:
    raise ValueError(f"normalization {kind!r} needs 3 RGB channels last, got shape {x.shape}")


def _pad(k: int) -> tuple[tuple[int, int], tuple[int, int]]:
  p = k // 2
  return ((p, p), (p, p))


class Block(nn.Module):
  """One residual block (basic or bottleneck), v1 ('keras') or v1.5 ('torchvision') striding.

  Attributes:
    features: bottleneck width (output channels are features * expansion).
    stride: spatial stride of the block (1 or 2).
    kind: 'basic' | 'bottleneck'.
    variant: 'keras' | 'torchvision'.
    projection: whether the shortcut is a strided 1x1 conv + BN (first block of a stage).
  """

  features: int
  stride: int
  kind: str
  variant: str
  projection: bool
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool) -> jnp.ndarray:
    use_bias = self.variant == "keras"
    conv = lambda f, k, s, name: nn.Conv(
        f, (k, k), strides=(s, s), padding=_pad(k), use_bias=use_bias, dtype=self.dtype,
        kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"), name=name)
    norm = lambda name: nn.BatchNorm(
        use_running_average=not train, momentum=_BN_MOMENTUM, epsilon=_EPSILON[self.variant],
        dtype=self.dtype, name=name)
    out_features = self.features * _EXPANSION[self.kind]
    shortcut = x
    if self.projection:
      shortcut = norm("proj_bn")(conv(out_features, 1, self.stride, "proj_conv")(x))
    if self.kind == "basic":
      y = nn.relu(norm("bn1")(conv(self.features, 3, self.stride, "conv1")(x)))
      y = norm("bn2")(conv(self.features, 3, 1, "conv2")(y))
    else:
      s1, s3 = (self.stride, 1) if self.variant == "keras" else (1, self.stride)
      y = nn.relu(norm("bn1")(conv(self.features, 1, s1, "conv1")(x)))
      y = nn.relu(norm("bn2")(conv(self.features, 3, s3, "conv2")(y)))
      y = norm("bn3")(conv(out_features, 1, 1, "conv3")(y))
    return nn.relu(shortcut + y)


class ResNet(nn.Module):
  """ResNet-{18,34,50,101,152} without its classifier: image batch -> globally pooled features.

  Attributes:
    depth: 18, 34, 50, 101 or 152.
    variant: 'keras' (v1) or 'torchvision' (v1.5); see the module docstring.
    in_channels: input channels C (3 for RGB, 2L for L stacked flow fields).
    width: stem / first-stage width (64 for the published networks; small for tests).
    dtype: computation dtype (parameters stay float32).
  """

  depth: int = 101
  variant: str = "keras"
  in_channels: int = 3
  width: int = 64
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False, return_stages: bool = False):
    """Runs the network.

    Args:
      x: (B, H, W, in_channels) float32, already normalised (see `normalize`).
      train: batch statistics (and their running update, `mutable=['batch_stats']`) if True,
        running statistics if False.
      return_stages: also return every stage's output.

    Returns:
      (B, feature_dim(depth, width)) pooled features; with return_stages, a dict with those under
      'features' and the (B, h, w, c) activations 'stem' (after conv1/bn1/ReLU, stride 2), 'pool'
      (after the max-pool, stride 4), 'stage2'..'stage5' (strides 4, 8, 16, 32).
    """
    if self.variant not in VARIANTS:
      raise ValueError(f"ResNet variant must be one of {VARIANTS}, got {self.variant!r}")
    kind, blocks = architecture(self.depth)
    if x.ndim != 4 or x.shape[-1] != self.in_channels:
      raise ValueError(f"ResNet expects (B, H, W, {self.in_channels}) input, got shape {x.shape}")
    x = jnp.asarray(x, self.dtype)
    stages = {}
    x = nn.Conv(self.width, (7, 7), strides=(2, 2), padding=_pad(7), use_bias=self.variant == "keras",
                dtype=self.dtype, kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
                name="conv1")(x)
    x = nn.BatchNorm(use_running_average=not train, momentum=_BN_MOMENTUM,
                     epsilon=_EPSILON[self.variant], dtype=self.dtype, name="bn1")(x)
    x = stages["stem"] = nn.relu(x)
    x = stages["pool"] = nn.max_pool(x, (3, 3), strides=(2, 2), padding=_pad(3))
    in_features = self.width
    for s, n in enumerate(blocks):
      features = self.width * 2**s
      for b in range(n):
        projection = b == 0 and (s > 0 or in_features != features * _EXPANSION[kind])
        x = Block(features, stride=2 if (b == 0 and s > 0) else 1, kind=kind, variant=self.variant,
                  projection=projection, dtype=self.dtype, name=f"stage{s + 2}_block{b + 1}")(x, train)
        in_features = features * _EXPANSION[kind]
      stages[f"stage{s + 2}"] = x
    features = jnp.mean(x, axis=(1, 2))
    if return_stages:
      return {**stages, "features": features}
    return features
