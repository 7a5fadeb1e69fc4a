"""The paper's force estimators (Table III), assembled from a model config.

A network has one stream per modality ('shape' images, 'flow' stacked TV-L1 flow):

  ResNet backbone, shared across time  ->  Dense + ReLU  ->  (+ tip angle, shape stream only)
  -> temporal block  ->  fusion  ->  head: Dense + ReLU per `model.head` width  ->  Dense(2): (Fx, Fz) in N

The backbone runs time-distributed (the (B, T) frames reshaped to one B·T batch through one set of
weights). With `model.backbone.frozen` the network takes cached backbone features instead of images and
holds no backbone parameters; `backbone(model_cfg, modality)` is the network that computes the cache.
Each stream has its own ResNet: `model.backbone.{depth,variant,width}`, which the flow stream overrides
with `depth_flow`, `variant_flow`, `width_flow` where set (`backbone_architecture`).

Temporal blocks and fusion: `model.temporal` names a block of `cforce.models.temporal` ('lstm', 'gru',
'transformer', or one registered there) and `model.fusion` one of `cforce.models.fusion`, each
configured by its own sub-config (`model.transformer`, `model.mfn`).
  fusion 'none'   one modality; its LSTM/GRU stack or transformer decoder feeds the head.
  fusion 'concat' late fusion: per-step outputs of every modality's temporal block, concatenated.
  fusion 'mfn'    LSTM stacks fused by the Memory Fusion Network (`cforce.models.mfn`); per-step
                  [h of every stream, memory u] feeds the head.
The head runs at every frame, so the output is a force per frame, (B, T, 2), zero at padded frames.

Table III as read here (`default_model_config`; "a-b,c,d-e,f,2" = dense - temporal - head):
  lstm_shape          shape 2048 - LSTM 512,256,64                     - head 2048,1024,2
  lstm_flow           flow 2048 - LSTM 512,128,64                      - head 1024,2 (the table's row)
  lstm_concat / _mfn  shape 2048 - LSTM 512,256,64; flow 1024 - LSTM 256,64 - head 2048,1024,2
  gru_shape           shape 2048 - GRU 512,256,64                      - head 2048,1024,2
  gru_flow            flow 2048 - GRU 256,64                           - head 2048,1024,2
  gru_concat          shape 2048 - GRU 256,64; flow 2048 - GRU 256,64  - head 2048,1024,2
  transformer_*       dense 2048 - 1 decoder layer (1 head, feed-forward 2) per modality - head 2048,1024,2
The fused rows list no head; §III-G puts "2048, 1024, and 2 neurons ... in all the models".
`model.shape_layers` / `model.flow_layers` are unused by the transformer networks.

Inputs and units:
  inputs['shape'] (B, T, S, S, 3) normalised images, or (B, T, F) features when frozen;
  inputs['flow']  (B, T, S, S, 2·flow_stack) or (B, T, F); inputs['angle'] (B, T) degrees.
  The angle joins the shape features in radians (π/180 per degree). With `model.use_geometry`,
  inputs['geometry'] (B, T, 6), the shape image's moments (`cforce.preprocess.moments`), join them too:
  the paper adds one hand-measured quantity (the tip angle) to the learned shape features; the
  moments add the deflection of the whole distal section in the same way, which backbones without
  pretrained weights do not extract (random-init ResNet features predict force no better than the
  median even through a ridge model with history).
  With `model.use_links` the 'links' stage's reading follows the moments in inputs['geometry']
  (B, T, 6 + L): the bending of the section's joints read off the tube's sub-pixel edges and the
  tissue angle (`cforce.preprocess.links`, L = 4), the configuration that the moments only blur.
  With `model.geometry_history` these geometric signals (moments, then angle) enter with their causal
  history instead (`cforce.preprocess.history`: differences to the previous 1–3 frames, to the running
  max and min, and to the sequence's first frame), 7× as many inputs: the force shows as the
  deflection relative to the unloaded shape earlier in the sequence, and a recurrent network fitted on
  a few dozen sequences memorises them instead of learning that difference by itself. History is
  causal, so it needs whole sequences from their first frame (not `train.window`).
  With `model.geometry_skip` a linear path from the (standardised) geometric inputs joins the output
  Dense(2) — a wide-and-deep head, so the network starts from what a linear model of them explains.
  With `model.geometry_skip_init='ridge'` that path starts at the ridge fit of the training split
  (`cforce.experiment.linear_start`) instead of at random: the network learns what the linear model
  misses, rather than first having to find the linear model with Adam in a thousand noisy steps.

Standardisation (the `stats` collection): the network z-scores what it is given and un-scores what it
outputs with fixed statistics that are part of its variables, so a checkpoint carries them and nobody
can evaluate or stream a run with other ones:
  stats/angle_mean, angle_std    ()  of the tip angle in rad
  stats/{modality}_mean, _std    (F,) of cached backbone features (frozen backbones only)
  stats/geometry_mean, _std      (6,) of the shape moments (`model.use_geometry`), (6 + L,) with links
  stats/history_mean, _std       (7G,) of the geometric inputs' history instead of the two above
                                 (`model.geometry_history`; G = (6 + L·use_links)·use_geometry + use_angle)
  stats/force_mean, force_std    (2,) N; the output is force_mean + force_std · Dense(2)(...)
`init` sets them to the identity (mean 0, std 1); the trainer overwrites them with the training split's
statistics (`cforce.data.pipeline.input_statistics`) when `model.standardize` is True. They matter: the
tip angle moves by ~0.07 rad per 0.1 N and forces are ~0.05 N, while random-init backbone features can
sit at ~1e4 with tiny frame-to-frame variation; unscaled, an Adam step of 1e-3 is either far too
small or far too large for each of them.
  `model.flow_stack` (L, flow fields per frame; the flow backbone takes 2L channels) must equal the
  dataset's `flow_stack`.

Backbone BatchNorm: by default it uses its running statistics even when training
(`model.backbone.train_batch_norm=False`), the usual choice when fine-tuning pretrained weights on
batches of a few sequences, whose padded frames would otherwise enter the batch statistics. With True,
training uses batch statistics and `apply` must be given `mutable=['batch_stats']`.

Parameter names: `{modality}_backbone` (a `cforce.models.resnet.ResNet` tree, so converted weights slot
in as they are), `{modality}_dense`, `{modality}_{lstm|gru|transformer}` or `mfn`, `head_{i}`, `out`,
`geometry_skip`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cforce.errors import ConfigError
from cforce.models import fusion as fusion_lib
from cforce.models import resnet
from cforce.models import temporal as temporal_lib
from cforce.preprocess import history, links, moments

Array = jax.Array

NETWORKS = ('lstm_shape', 'lstm_flow', 'lstm_concat', 'lstm_mfn', 'gru_shape', 'gru_flow', 'gru_concat',
            'transformer_shape', 'transformer_flow', 'transformer_concat')
MODALITIES = ('shape', 'flow')

# Table III, the one copy: name -> modalities, temporal block, fusion, the sizes that differ from the
# schema defaults, and the row's loss ("mae+msle" is alpha 10, beta 2.75, §III-G) and learning rate.
TABLE_III: dict[str, dict[str, Any]] = {
    'lstm_shape': dict(modalities=('shape',), temporal='lstm', fusion='none', loss='mae', lr=1e-3),
    'lstm_flow': dict(modalities=('flow',), temporal='lstm', fusion='none', flow_dense=2048,
                      flow_layers=(512, 128, 64), head=(1024,), loss='mae', lr=1e-3),
    'lstm_concat': dict(modalities=('shape', 'flow'), temporal='lstm', fusion='concat', loss='mae+msle', lr=1e-3),
    'lstm_mfn': dict(modalities=('shape', 'flow'), temporal='lstm', fusion='mfn', loss='mae+msle', lr=1e-4),
    'gru_shape': dict(modalities=('shape',), temporal='gru', fusion='none', loss='mae', lr=1e-4),
    'gru_flow': dict(modalities=('flow',), temporal='gru', fusion='none', flow_dense=2048, loss='mae', lr=1e-4),
    'gru_concat': dict(modalities=('shape', 'flow'), temporal='gru', fusion='concat', flow_dense=2048,
                       shape_layers=(256, 64), loss='mae', lr=1e-4),
    'transformer_shape': dict(modalities=('shape',), temporal='transformer', fusion='none', loss='mae', lr=1e-4),
    'transformer_flow': dict(modalities=('flow',), temporal='transformer', fusion='none', flow_dense=2048,
                             loss='mae', lr=1e-4),
    'transformer_concat': dict(modalities=('shape', 'flow'), temporal='transformer', fusion='concat',
                               flow_dense=2048, loss='mae+msle', lr=1e-4),
}


def default_model_config(name: str) -> ml_collections.ConfigDict:
  """The `model` config section of a Table-III network at the paper's sizes (see the module docstring).

  Raises ConfigError for an unknown name.
  """
  if name not in TABLE_III:
    raise ConfigError(f'model.name: unknown network {name!r}; expected one of {", ".join(NETWORKS)}')
  row = TABLE_III[name]
  cfg = ml_collections.ConfigDict()
  cfg.name = name
  cfg.modalities = row['modalities']
  cfg.temporal = row['temporal']
  cfg.fusion = row['fusion']
  cfg.backbone = ml_collections.ConfigDict(dict(
      depth=101, variant='keras', width=64, weights='', frozen=False, train_batch_norm=False,
      normalization_shape='keras_caffe', normalization_flow='flow',
      # the flow stream's own ResNet; 0 / '' = the same as the shape stream's
      depth_flow=0, variant_flow='', width_flow=0))
  cfg.flow_stack = 10
  cfg.shape_dense = row.get('shape_dense', 2048)
  cfg.flow_dense = row.get('flow_dense', 1024)
  cfg.use_angle = 'shape' in row['modalities']
  # the tip reading's validity (1, or 0 where the electrode was not found and the angle is imputed)
  # as one more geometric input beside the angle
  cfg.use_angle_valid = False
  cfg.use_geometry = False  # the shape moments (cforce.preprocess.moments) beside the angle
  cfg.use_links = False  # the joints' bending and the tissue angle (cforce.preprocess.links) after the moments
  cfg.use_moments = True  # False: the geometric inputs are the links reading alone, without the moments
  cfg.geometry_history = False  # angle and moments with their causal history (cforce.preprocess.history)
  cfg.geometry_skip = False  # a linear path from the geometric inputs to the output
  # where that path starts: 'random' (Flax's initialiser) or 'ridge' (the ridge fit of the training
  # split's force on the same standardised inputs, `cforce.experiment.linear_start`; with history)
  cfg.geometry_skip_init = 'random'
  cfg.shape_layers = row.get('shape_layers', (512, 256, 64))
  cfg.flow_layers = row.get('flow_layers', (256, 64))
  # The built-in temporal blocks' own sub-configs (model.transformer.*), with their defaults; a block
  # registered later brings its own (model.<name>), whose missing fields take its defaults.
  for name in temporal_lib.BUILT_IN:
    if temporal_lib.REGISTRY[name].defaults:
      cfg[name] = ml_collections.ConfigDict(dict(temporal_lib.REGISTRY[name].defaults))
  for name in fusion_lib.BUILT_IN:  # and the fusions' (model.mfn.*)
    if fusion_lib.REGISTRY[name].defaults:
      cfg[name] = ml_collections.ConfigDict(dict(fusion_lib.REGISTRY[name].defaults))
  cfg.head = row.get('head', (2048, 1024))
  cfg.dropout = 0.0
  cfg.standardize = True  # inputs and targets z-scored with the training split's statistics
  return cfg


SKIP_INITS = ('random', 'ridge')


def geometry_width(model_cfg: ml_collections.ConfigDict) -> int:
  """G of inputs['geometry'] (B, T, G): the 6 shape moments (model.use_moments), then the links
  stage's reading (model.use_links)."""
  return (len(moments.NAMES) * bool(model_cfg.use_moments) +
          (links.num_features() + 1) * bool(model_cfg.use_links))


@dataclasses.dataclass(frozen=True)
class StreamSpec:
  """One modality's stream: backbone (None when fed cached features), dense width, temporal sizes."""

  modality: str
  dense: int
  layers: tuple[int, ...]
  use_angle: bool
  use_geometry: bool
  backbone_depth: int | None
  backbone_variant: str
  backbone_width: int
  in_channels: int


def _in_channels(model_cfg: ml_collections.ConfigDict, modality: str) -> int:
  if modality == 'shape':
    return 3
  flow_stack = int(model_cfg.flow_stack)
  if flow_stack < 1:
    raise ConfigError(f'model.flow_stack: must be >= 1, got {flow_stack}')
  return 2 * flow_stack


def backbone_architecture(model_cfg: ml_collections.ConfigDict, modality: str) -> tuple[int, str, int]:
  """(depth, variant, width) of a modality's ResNet: `model.backbone.{depth,variant,width}`, for the
  flow stream overridden by `depth_flow`, `variant_flow`, `width_flow` where those are set.

  Raises ConfigError naming the field of an unknown depth or variant.
  """
  bb = model_cfg.backbone
  depth, variant, width, suffix = int(bb.depth), str(bb.variant), int(bb.width), ''
  if modality == 'flow':
    if bb.depth_flow:
      depth, suffix = int(bb.depth_flow), '_flow'
    if bb.variant_flow:
      variant = str(bb.variant_flow)
    if bb.width_flow:
      width = int(bb.width_flow)
  try:
    resnet.architecture(depth)
  except ValueError as e:
    raise ConfigError(f'model.backbone.depth{suffix}: {e}') from None
  if variant not in resnet.VARIANTS:
    field = 'variant_flow' if modality == 'flow' and bb.variant_flow else 'variant'
    raise ConfigError(f'model.backbone.{field}: must be one of {resnet.VARIANTS}, got {variant!r}')
  if width < 1:
    raise ConfigError(f'model.backbone.width: must be ≥ 1, got {width}')
  return depth, variant, width


def backbone(model_cfg: ml_collections.ConfigDict, modality: str) -> resnet.ResNet:
  """The ResNet of a modality's stream (flow: 2·model.flow_stack input channels), for feature caching.

  Its variables are those under `{modality}_backbone` in a non-frozen estimator built from the same
  config; its pooled output (B, feature_dim) is what a frozen estimator takes as inputs[modality].
  """
  if modality not in MODALITIES:
    raise ConfigError(f'modality: unknown {modality!r}; expected one of {MODALITIES}')
  depth, variant, width = backbone_architecture(model_cfg, modality)
  return resnet.ResNet(depth=depth, variant=variant, in_channels=_in_channels(model_cfg, modality), width=width)


def _check(cond: bool, field: str, problem: str) -> None:
  if not cond:
    raise ConfigError(f'model.{field}: {problem}')


def _sizes(value: Sequence[int], field: str) -> tuple[int, ...]:
  sizes = tuple(int(v) for v in value)
  _check(all(s > 0 for s in sizes), field, f'sizes must be positive, got {sizes}')
  return sizes


def build(model_cfg: ml_collections.ConfigDict, streaming: bool = False) -> Estimator:
  """The estimator module described by a model config (schema in `default_model_config`).

  With `streaming`, the module keeps its recurrent state in the `carry` collection between calls (see
  `Estimator`); its parameters are the same as without.
  Raises ConfigError naming the field for an inconsistent config.
  """
  modalities = tuple(model_cfg.modalities)
  _check(len(modalities) > 0 and len(set(modalities)) == len(modalities)
         and all(m in MODALITIES for m in modalities), 'modalities',
         f'must be distinct entries of {MODALITIES}, got {modalities}')
  block = temporal_lib.get(model_cfg.temporal)
  options = {**block.defaults, **dict(model_cfg.get(block.name, {}))}
  fusion = fusion_lib.get(model_cfg.fusion)
  fusion_options = {**fusion.defaults, **dict(model_cfg.get(fusion.name, {}))}
  fusion.check(modalities, model_cfg.temporal, fusion_options)
  use_angle = bool(model_cfg.use_angle)
  _check(not use_angle or 'shape' in modalities, 'use_angle', 'the tip angle joins the shape stream, '
         f'which {modalities} lacks')
  use_geometry = bool(model_cfg.use_geometry)
  _check(not use_geometry or 'shape' in modalities, 'use_geometry', 'the shape moments join the shape '
         f'stream, which {modalities} lacks')
  use_links = bool(model_cfg.use_links)
  _check(not use_links or use_geometry, 'use_links', 'the link readings join the shape moments: needs '
         'model.use_geometry')
  _check(bool(model_cfg.use_moments) or use_links or not use_geometry, 'use_moments',
         'False leaves the geometric inputs empty without model.use_links')
  geometry_history = bool(model_cfg.geometry_history)
  geometry_skip = bool(model_cfg.geometry_skip)
  _check(model_cfg.geometry_skip_init in SKIP_INITS, 'geometry_skip_init',
         f'{model_cfg.geometry_skip_init!r} is not one of {", ".join(SKIP_INITS)}')
  _check(model_cfg.geometry_skip_init != 'ridge' or (geometry_skip and geometry_history), 'geometry_skip_init',
         "'ridge' needs model.geometry_skip and model.geometry_history")
  for field, on in (('geometry_history', geometry_history), ('geometry_skip', geometry_skip)):
    _check(not on or use_angle or use_geometry, field, 'needs geometric inputs (use_angle or use_geometry)')
  angle_valid = bool(model_cfg.get('use_angle_valid', False))
  _check(not angle_valid or use_angle, 'use_angle_valid', 'the reading\'s validity joins the tip angle: needs '
         'model.use_angle')
  _check(not angle_valid or model_cfg.geometry_skip_init != 'ridge', 'use_angle_valid',
         "the ridge start of the linear path (geometry_skip_init 'ridge') fits the history without it")
  n_geometric = ((int(use_angle) + geometry_width(model_cfg) * int(use_geometry)) *
                 (len(history.NAMES) if geometry_history else 1)) + int(angle_valid)
  frozen = bool(model_cfg.backbone.frozen)
  streams = []
  for m in modalities:
    net = backbone(model_cfg, m)
    dense = int(model_cfg[f'{m}_dense'])
    _check(dense > 0, f'{m}_dense', f'must be positive, got {dense}')
    layers = _sizes(model_cfg[f'{m}_layers'], f'{m}_layers')
    if block.uses_layers:
      _check(len(layers) > 0, f'{m}_layers', f'needs at least one layer of the {block.name} block')
    if block.check is not None:
      block.check(options, dense + n_geometric * (m == 'shape'), bool(streaming))
    streams.append(StreamSpec(modality=m, dense=dense, layers=layers, use_angle=use_angle and m == 'shape',
                              use_geometry=use_geometry and m == 'shape',
                              backbone_depth=None if frozen else net.depth, backbone_variant=net.variant,
                              backbone_width=net.width, in_channels=net.in_channels))
  return Estimator(
      streams=tuple(streams), temporal=model_cfg.temporal, fusion=model_cfg.fusion,
      head=_sizes(model_cfg.head, 'head'), dropout=float(model_cfg.dropout),
      train_batch_norm=bool(model_cfg.backbone.train_batch_norm),
      temporal_options=flax.core.FrozenDict(options),
      fusion_options=flax.core.FrozenDict(fusion_options), geometry_history=geometry_history,
      geometry_skip=geometry_skip, angle_valid_input=angle_valid, streaming=bool(streaming))


class Estimator(nn.Module):
  """A Table-III force estimator; build it with `build(model_cfg)` (see the module docstring)."""

  streams: tuple[StreamSpec, ...]
  temporal: str
  fusion: str
  head: tuple[int, ...]
  dropout: float = 0.0
  train_batch_norm: bool = False
  temporal_options: Mapping[str, Any] = flax.core.FrozenDict()  # the block's sub-config (model.<temporal>)
  fusion_options: Mapping[str, Any] = flax.core.FrozenDict()  # the fusion's sub-config (model.<fusion>)
  geometry_history: bool = False
  geometry_skip: bool = False
  angle_valid_input: bool = False  # model.use_angle_valid
  streaming: bool = False

  def _geometric(self, spec: StreamSpec, angle: Array | None, geometry: Array | None) -> Array | None:
    """The stream's standardised geometric inputs (B, T, G): tip angle (rad) and shape moments, or
    their causal history (`geometry_history`); None for a stream without them."""
    if not (spec.use_angle or spec.use_geometry):
      return None
    valid = None
    if spec.use_angle:
      # A frame whose tip electrode was not found carries NaN: it enters at the training split's mean
      # (0 after standardisation), and with `angle_valid_input` its validity beside it.
      valid = jnp.isfinite(angle)
      angle = angle * (math.pi / 180.0)
    extra = [valid.astype(jnp.float32)[..., None]] if self.angle_valid_input and valid is not None else []
    if not self.geometry_history:
      parts = []
      if spec.use_angle:
        mean, std = self._statistics('angle', ())
        parts.append(jnp.where(valid, (angle - mean) / std, 0.0)[..., None])
      if spec.use_geometry:
        parts.append(self._standardized('geometry', geometry))
      return jnp.concatenate([p.astype(jnp.float32) for p in parts + extra], axis=-1)
    signals = []  # the order of cforce.baselines.geometric_features: moments, then angle
    if spec.use_geometry:
      signals.append(geometry.astype(jnp.float32))
    if spec.use_angle:
      signals.append(angle.astype(jnp.float32)[..., None])
    signals = jnp.concatenate(signals, axis=-1)
    width = signals.shape[-1]
    mean, std = self._statistics('history', (len(history.NAMES) * width,))
    if spec.use_angle:  # the angle is the last signal; its 'value' block's mean is the angle's mean
      signals = signals.at[..., -1].set(jnp.where(valid, signals[..., -1], mean[width - 1]))
    if not self.streaming:
      return jnp.concatenate([(history.causal_history(signals, jnp) - mean) / std] + extra, axis=-1)
    # One step at a time (T = 1): the history's state (first frame, last frames, extremes) is carried.
    held = self.variable('carry', 'history', lambda: history.initial_state(*signals.shape[::2]))
    state, h = history.step(held.value, signals[:, 0])
    if not self.is_initializing():
      held.value = state
    return jnp.concatenate([(h[:, None] - mean) / std] + extra, axis=-1)

  def _encode(self, spec: StreamSpec, x: Array, geometric: Array | None, train: bool) -> Array:
    """One modality's frames (B, T, H, W, C) or cached features (B, T, F) -> (B, T, dense [+ G])."""
    if spec.backbone_depth is None:
      if x.ndim != 3:
        raise ConfigError(f"model.backbone.frozen: True takes cached features (B, T, F) as inputs['{spec.modality}'], "
                          f'got shape {x.shape}')
      x = self._standardized(spec.modality, x)
    else:
      if x.ndim != 5:
        raise ConfigError(f"model.backbone.frozen: False takes images (B, T, H, W, C) as inputs['{spec.modality}'], "
                          f'got shape {x.shape}')
      b, t = x.shape[:2]
      net = resnet.ResNet(depth=spec.backbone_depth, variant=spec.backbone_variant, in_channels=spec.in_channels,
                          width=spec.backbone_width, name=f'{spec.modality}_backbone')
      x = net(x.reshape((b * t,) + x.shape[2:]), train=train and self.train_batch_norm).reshape(b, t, -1)
    x = nn.relu(nn.Dense(spec.dense, name=f'{spec.modality}_dense')(x))
    x = nn.Dropout(self.dropout, deterministic=not train)(x)
    if geometric is not None:
      x = jnp.concatenate([x, geometric.astype(x.dtype)], axis=-1)
    return x

  def _statistics(self, name: str, shape: tuple[int, ...]) -> tuple[Array, Array]:
    """(mean, std) of `name` in the `stats` collection, the identity until the trainer sets them."""
    mean = self.variable('stats', f'{name}_mean', lambda: jnp.zeros(shape, jnp.float32)).value
    std = self.variable('stats', f'{name}_std', lambda: jnp.ones(shape, jnp.float32)).value
    return mean, std

  def _standardized(self, name: str, x: Array, shape: tuple[int, ...] | None = None) -> Array:
    mean, std = self._statistics(name, x.shape[-1:] if shape is None else shape)
    return (x - mean) / std

  def _temporal(self, spec: StreamSpec, x: Array, mask: Array, train: bool) -> Array:
    """(B, T, D) -> per-step output of the modality's temporal block."""
    block = temporal_lib.get(self.temporal).build(spec.layers, self.temporal_options, streaming=self.streaming,
                                            name=f'{spec.modality}_{self.temporal}')
    return block(x, mask, train)

  @nn.compact
  def __call__(self, inputs: Mapping[str, Array], mask: Array, train: bool = False) -> Array:
    """inputs: per-modality frames or features and 'angle' (B, T) degrees; mask (B, T) bool, right-padded.

    Returns (B, T, 2) float32 force (Fx, Fz) per frame in N, zero at padded frames.
    """
    mask = jnp.asarray(mask, jnp.bool_)
    angle = inputs.get('angle')
    if any(s.use_angle for s in self.streams) and angle is None:
      raise ConfigError("model.use_angle: True needs inputs['angle']")
    geometry = inputs.get('geometry')
    if any(s.use_geometry for s in self.streams) and geometry is None:
      raise ConfigError("model.use_geometry: True needs inputs['geometry']")
    geometric = [self._geometric(s, angle, geometry) for s in self.streams]
    feats = [self._encode(s, inputs[s.modality], g, train) for s, g in zip(self.streams, geometric)]
    y = fusion_lib.get(self.fusion).fuse(self.streams, feats, mask, train, temporal=self._temporal,
                                         options=self.fusion_options, streaming=self.streaming)
    for i, width in enumerate(self.head):
      y = nn.relu(nn.Dense(width, name=f'head_{i}')(y))
      y = nn.Dropout(self.dropout, deterministic=not train)(y)
    mean, std = self._statistics('force', (2,))
    z = nn.Dense(2, name='out')(y)
    if self.geometry_skip:
      z = z + nn.Dense(2, name='geometry_skip')(jnp.concatenate([g for g in geometric if g is not None], axis=-1))
    force = mean + std * z
    return jnp.where(mask[..., None], force, 0.0)


def count_params(variables: Mapping[str, Any]) -> int:
  """Number of scalars in `variables['params']` (BatchNorm statistics are not parameters).

  Works on arrays and on `jax.eval_shape` results alike.
  """
  params = variables['params'] if 'params' in variables else variables
  return int(sum(np.prod(leaf.shape, dtype=np.int64) for leaf in jax.tree_util.tree_leaves(params)))
