"""The ten Table-III networks: configs, shapes, masks, gradients, the image and cached-feature paths."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.errors import ConfigError
from cforce.models import estimator
from cforce.models import resnet

B, T, S = 2, 4, 32
FLOW_STACK = 2
LENGTHS = np.array([4, 2])
MASK = np.arange(T)[None] < LENGTHS[:, None]


def _jit(fn, **kwargs):
  """jax.jit without LLVM optimisation: these tiny networks run a few times, so compiling dominates."""
  return jax.jit(fn, compiler_options={'xla_backend_optimization_level': 0}, **kwargs)

# Table III, written out independently of the estimator's own table:
# name -> (modalities, temporal, fusion, shape dense, flow dense, shape layers, flow layers, head)
TABLE_III = {
    'lstm_shape': (('shape',), 'lstm', 'none', 2048, None, (512, 256, 64), None, (2048, 1024)),
    'lstm_flow': (('flow',), 'lstm', 'none', None, 2048, None, (512, 128, 64), (1024,)),
    'lstm_concat': (('shape', 'flow'), 'lstm', 'concat', 2048, 1024, (512, 256, 64), (256, 64), (2048, 1024)),
    'lstm_mfn': (('shape', 'flow'), 'lstm', 'mfn', 2048, 1024, (512, 256, 64), (256, 64), (2048, 1024)),
    'gru_shape': (('shape',), 'gru', 'none', 2048, None, (512, 256, 64), None, (2048, 1024)),
    'gru_flow': (('flow',), 'gru', 'none', None, 2048, None, (256, 64), (2048, 1024)),
    'gru_concat': (('shape', 'flow'), 'gru', 'concat', 2048, 2048, (256, 64), (256, 64), (2048, 1024)),
    'transformer_shape': (('shape',), 'transformer', 'none', 2048, None, None, None, (2048, 1024)),
    'transformer_flow': (('flow',), 'transformer', 'none', None, 2048, None, None, (2048, 1024)),
    'transformer_concat': (('shape', 'flow'), 'transformer', 'concat', 2048, 2048, None, None, (2048, 1024)),
}


def _tiny_config(name, frozen):
  """The paper's layout at 1/64 of its widths, on a ResNet18 of width 8."""
  cfg = estimator.default_model_config(name)
  small = lambda v: max(2, v // 64)
  cfg.backbone.depth, cfg.backbone.width, cfg.backbone.frozen = 18, 8, frozen
  cfg.flow_stack = FLOW_STACK
  cfg.shape_dense, cfg.flow_dense = small(cfg.shape_dense), small(cfg.flow_dense)
  cfg.shape_layers = tuple(small(v) for v in cfg.shape_layers)
  cfg.flow_layers = tuple(small(v) for v in cfg.flow_layers)
  cfg.head = tuple(small(v) for v in cfg.head)
  return cfg


def _inputs(cfg, frozen, seed=0):
  rng = np.random.default_rng(seed)
  inputs = {'angle': rng.uniform(-90, 90, size=(B, T)).astype(np.float32)}
  for m in cfg.modalities:
    if frozen:
      shape = (B, T, resnet.feature_dim(18, 8))
    else:
      shape = (B, T, S, S, 3 if m == 'shape' else 2 * FLOW_STACK)
    inputs[m] = rng.normal(size=shape).astype(np.float32)
  return inputs


def _variables(net, inputs, seed):
  """Random variables of init's structure without compiling init: He-scaled kernels, small biases,
  BatchNorm/LayerNorm scales near 1, positive running variances."""
  shapes = jax.eval_shape(net.init, jax.random.key(0), inputs, MASK)
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    key = path[-1].key
    if key in ('kernel', 'recurrent_kernel'):
      fan_in = math.prod(leaf.shape[:-1])
      value = rng.normal(size=leaf.shape) * math.sqrt(2.0 / fan_in)
    elif key == 'scale':
      value = 1.0 + 0.1 * rng.normal(size=leaf.shape)
    elif key == 'var':
      value = 1.0 + 0.1 * np.abs(rng.normal(size=leaf.shape))
    elif key.endswith('_std'):  # standardisation statistics: positive scales
      value = 0.5 + 0.5 * np.abs(rng.normal(size=leaf.shape))
    else:
      value = 0.1 * rng.normal(size=leaf.shape)
    return value.astype(np.float32)

  return jax.tree_util.tree_map_with_path(fill, shapes)


def _loss_and_grad(net, variables):
  target = np.random.default_rng(5).normal(size=(B, T, 2)).astype(np.float32)

  def loss(params, inputs):
    force = net.apply({**variables, 'params': params}, inputs, MASK)
    return jnp.sum(jnp.where(MASK[..., None], (force - target) ** 2, 0.0)), force

  return _jit(jax.value_and_grad(loss, has_aux=True))


def _assert_all_gradients_nonzero(grads):
  flat = jax.tree_util.tree_flatten_with_path(grads)[0]
  dead = [jax.tree_util.keystr(p) for p, g in flat if not np.any(np.asarray(g) != 0)]
  assert not dead, f'parameters without gradient: {dead}'
  assert all(np.all(np.isfinite(g)) for _, g in flat)


def test_default_configs_follow_table_iii():
  assert estimator.NETWORKS == tuple(TABLE_III)
  for name, (mods, temporal, fusion, sd, fd, sl, fl, head) in TABLE_III.items():
    cfg = estimator.default_model_config(name)
    assert (cfg.name, tuple(cfg.modalities), cfg.temporal, cfg.fusion) == (name, mods, temporal, fusion)
    assert tuple(cfg.head) == head
    if sd is not None:
      assert cfg.shape_dense == sd
    if fd is not None:
      assert cfg.flow_dense == fd
    if sl is not None:
      assert tuple(cfg.shape_layers) == sl
    if fl is not None:
      assert tuple(cfg.flow_layers) == fl
    assert cfg.use_angle == ('shape' in mods)
    assert (cfg.backbone.depth, cfg.flow_stack) == (101, 10)
    assert (cfg.transformer.num_heads, cfg.transformer.mlp_dim, cfg.transformer.num_layers) == (1, 2, 1)
    assert (cfg.mfn.d_attention, cfg.mfn.d_mem, cfg.mfn.hidden) == (128, 32, 32)
  with pytest.raises(ConfigError, match='model.name'):
    estimator.default_model_config('lstm_both')


@pytest.mark.parametrize('name', estimator.NETWORKS)
def test_features_path(name):
  """Shapes, masking, padding invariance, the angle input and a gradient to every parameter (jitted)."""
  cfg = _tiny_config(name, frozen=True)
  net = estimator.build(cfg)
  inputs = _inputs(cfg, frozen=True)
  variables = _variables(net, inputs, seed=1)
  assert not any(k.endswith('_backbone') for k in variables['params'])
  step = _loss_and_grad(net, variables)
  (loss, force), grads = step(variables['params'], inputs)
  assert force.shape == (B, T, 2) and force.dtype == jnp.float32
  np.testing.assert_array_equal(np.asarray(force)[~MASK], 0.0)
  assert np.isfinite(loss) and np.abs(np.asarray(force)[MASK]).min() > 0
  _assert_all_gradients_nonzero(grads)
  # Garbage in padded frames (features and angle) changes nothing.
  noisy = {k: v.copy() for k, v in inputs.items()}
  for v in noisy.values():
    v[~MASK] = 1e3
  (_, force_noisy), _ = step(variables['params'], noisy)
  np.testing.assert_allclose(force_noisy, force, atol=1e-5)
  # The angle reaches the networks with a shape stream, and only those.
  tilted = {**inputs, 'angle': inputs['angle'] + 20.0}
  (_, force_tilted), _ = step(variables['params'], tilted)
  moved = np.abs(np.asarray(force_tilted) - np.asarray(force))[MASK].max()
  assert (moved > 1e-5) == ('shape' in cfg.modalities), moved


@pytest.mark.parametrize('name', estimator.NETWORKS)
def test_image_path_traces(name):
  """Every network from images, traced (compiling ten ResNets would take minutes): output shape and
  one backbone per modality, with the input channels `backbone()` gives it."""
  cfg = _tiny_config(name, frozen=False)
  net = estimator.build(cfg)
  images = _inputs(cfg, frozen=False)
  force, variables = jax.eval_shape(net.init_with_output, jax.random.key(0), images, MASK)
  assert force.shape == (B, T, 2)
  backbones = {k for k in variables['params'] if k.endswith('_backbone')}
  assert backbones == {f'{m}_backbone' for m in cfg.modalities} == set(variables['batch_stats'])
  for m in cfg.modalities:
    conv1 = variables['params'][f'{m}_backbone']['conv1']['kernel']
    assert conv1.shape[2] == estimator.backbone(cfg, m).in_channels == images[m].shape[-1]


def test_image_path_gradients_and_frozen_equivalence():
  """lstm_mfn from images: both backbones get gradients, and the network equals its frozen twin fed
  the features `backbone()` computes (every other network shares this encoder code)."""
  cfg = _tiny_config('lstm_mfn', frozen=False)
  net = estimator.build(cfg)
  images = _inputs(cfg, frozen=False)
  variables = _variables(net, images, seed=2)
  assert set(variables['batch_stats']) == {'shape_backbone', 'flow_backbone'}
  (_, force), grads = _loss_and_grad(net, variables)(variables['params'], images)
  assert force.shape == (B, T, 2)
  np.testing.assert_array_equal(np.asarray(force)[~MASK], 0.0)
  _assert_all_gradients_nonzero(grads)

  frozen_cfg = _tiny_config('lstm_mfn', frozen=True)
  features = {'angle': images['angle']}
  for m in cfg.modalities:
    bb = estimator.backbone(frozen_cfg, m)
    assert bb.in_channels == (3 if m == 'shape' else 2 * FLOW_STACK)
    bb_vars = {c: variables[c][f'{m}_backbone'] for c in ('params', 'batch_stats')}
    x = images[m].reshape((B * T,) + images[m].shape[2:])
    features[m] = _jit(bb.apply)(bb_vars, x).reshape(B, T, -1)
  frozen_params = {k: v for k, v in variables['params'].items() if not k.endswith('_backbone')}
  # The same angle and force statistics; the cached features pass unscaled (identity statistics).
  frozen_stats = dict(variables['stats'])
  for m in ('shape', 'flow'):
    dim = features[m].shape[-1]
    frozen_stats.update({f'{m}_mean': np.zeros(dim, np.float32), f'{m}_std': np.ones(dim, np.float32)})
  frozen_force = _jit(estimator.build(frozen_cfg).apply)({'params': frozen_params, 'stats': frozen_stats},
                                                         features, MASK)
  np.testing.assert_allclose(frozen_force, force, rtol=1e-4, atol=1e-5)


def test_batch_norm_modes_trace():
  """Running statistics by default even in training; batch statistics (mutable) on request."""
  cfg = _tiny_config('gru_flow', frozen=False)
  images = _inputs(cfg, frozen=False)
  net = estimator.build(cfg)
  variables = jax.eval_shape(net.init, jax.random.key(0), images, MASK)
  out = jax.eval_shape(lambda v: net.apply(v, images, MASK, train=True, rngs={'dropout': jax.random.key(0)}),
                       variables)
  assert out.shape == (B, T, 2)
  cfg.backbone.train_batch_norm = True
  net = estimator.build(cfg)
  out, updates = jax.eval_shape(
      lambda v: net.apply(v, images, MASK, train=True, rngs={'dropout': jax.random.key(0)},
                          mutable=['batch_stats']), variables)
  assert out.shape == (B, T, 2) and set(updates['batch_stats']) == {'flow_backbone'}


def test_count_params_at_paper_size():
  """Trainable part of lstm_mfn on cached ResNet101 features, against a hand count of its layers."""
  cfg = estimator.default_model_config('lstm_mfn')
  cfg.backbone.frozen = True
  net = estimator.build(cfg)
  inputs = {'shape': jnp.zeros((1, 3, 2048)), 'flow': jnp.zeros((1, 3, 2048)), 'angle': jnp.zeros((1, 3))}
  variables = jax.eval_shape(net.init, jax.random.key(0), inputs, jnp.ones((1, 3), bool))
  lstm = lambda d, h: 4 * h * (d + h + 1)
  dense = lambda d, h: d * h + h
  streams = (dense(2048, 2048) + lstm(2049, 512) + lstm(512, 256) + lstm(256, 64)
             + dense(2048, 1024) + lstm(1024, 256) + lstm(256, 64))
  c_star = 2 * (64 + 64)
  fusion = (dense(c_star, 128) + dense(128, c_star) + dense(c_star, 32) + dense(32, 32)
            + 2 * (dense(c_star + 32, 32) + dense(32, 32)))
  head = dense(64 + 64 + 32, 2048) + dense(2048, 1024) + dense(1024, 2)
  assert estimator.count_params(variables) == streams + fusion + head


def test_config_errors():
  def build(name, **changes):
    cfg = estimator.default_model_config(name)
    for k, v in changes.items():
      cfg[k] = v
    return estimator.build(cfg)

  with pytest.raises(ConfigError, match='model.fusion'):
    build('lstm_shape', fusion='concat')
  with pytest.raises(ConfigError, match='model.fusion'):
    build('lstm_concat', fusion='none')
  with pytest.raises(ConfigError, match='model.temporal'):
    build('lstm_mfn', temporal='gru')
  with pytest.raises(ConfigError, match='model.temporal'):
    build('lstm_shape', temporal='rnn')
  with pytest.raises(ConfigError, match='model.modalities'):
    build('lstm_shape', modalities=('depth',))
  with pytest.raises(ConfigError, match='model.use_angle'):
    build('lstm_flow', use_angle=True)
  with pytest.raises(ConfigError, match='model.flow_layers'):
    build('gru_flow', flow_layers=())
  with pytest.raises(ConfigError, match='model.transformer.num_heads'):
    build('transformer_shape', transformer=dict(num_heads=2, mlp_dim=2, num_layers=1, dropout=0.0, causal=True))
  with pytest.raises(ConfigError, match='model.backbone.depth'):
    cfg = estimator.default_model_config('lstm_shape')
    cfg.backbone.depth = 100
    estimator.build(cfg)
  with pytest.raises(ConfigError, match='model.flow_stack'):
    build('lstm_flow', flow_stack=0)
  with pytest.raises(ConfigError, match='model.use_moments'):
    build('lstm_shape', use_geometry=True, use_moments=False)  # no moments and no links: nothing left
  cfg = _tiny_config('lstm_shape', frozen=True)
  net = estimator.build(cfg)
  with pytest.raises(ConfigError, match='frozen'):
    jax.eval_shape(net.init, jax.random.key(0), _inputs(cfg, frozen=False), MASK)


@pytest.mark.parametrize('name', ['lstm_mfn', 'transformer_shape'])
def test_geometry_history_and_skip(name):
  """With model.geometry_history the moments and angle enter as their causal history (7× as many
  inputs, one `history` statistics entry), with model.geometry_skip they also reach the output through
  a linear path; the output stays causal and every parameter gets a gradient."""
  cfg = _tiny_config(name, frozen=True)
  cfg.use_geometry = cfg.geometry_history = cfg.geometry_skip = True
  if name == 'transformer_shape':
    cfg.shape_dense = 7  # d_model = 7 + 7 · 7 = 56, divisible by the 2 heads below
    cfg.transformer.num_heads = 2
  net = estimator.build(cfg)
  rng = np.random.default_rng(3)
  inputs = {**_inputs(cfg, frozen=True), 'geometry': rng.normal(size=(B, T, 6)).astype(np.float32)}
  variables = _variables(net, inputs, seed=2)
  assert set(variables['stats']) >= {'history_mean', 'history_std'}
  assert not {'angle_mean', 'geometry_mean'} & set(variables['stats'])
  assert variables['stats']['history_mean'].shape == (49,)
  assert variables['params']['geometry_skip']['kernel'].shape[0] == 49
  step = _loss_and_grad(net, variables)
  (_, force), grads = step(variables['params'], inputs)
  _assert_all_gradients_nonzero(grads)
  later = {k: v.copy() for k, v in inputs.items()}
  later['geometry'][:, 2:] += 5.0
  later['angle'][:, 2:] += 30.0
  (_, force_later), _ = step(variables['params'], later)
  np.testing.assert_allclose(np.asarray(force_later)[:, :2], np.asarray(force)[:, :2], atol=1e-5)
  assert np.abs(np.asarray(force_later) - np.asarray(force))[:, 2:][MASK[:, 2:]].max() > 1e-4


def test_geometry_options_need_geometric_inputs():
  for field in ('geometry_history', 'geometry_skip'):
    cfg = estimator.default_model_config('lstm_flow')
    cfg[field] = True
    with pytest.raises(ConfigError, match=f'model.{field}'):
      estimator.build(cfg)


def test_the_flow_stream_has_its_own_backbone_fields():
  cfg = _tiny_config('lstm_concat', frozen=False)
  cfg.backbone.width_flow, cfg.backbone.depth_flow, cfg.backbone.variant_flow = 4, 34, 'torchvision'
  assert estimator.backbone_architecture(cfg, 'shape') == (18, 'keras', 8)
  assert estimator.backbone_architecture(cfg, 'flow') == (34, 'torchvision', 4)
  net = estimator.build(cfg)
  _, variables = jax.eval_shape(net.init_with_output, jax.random.key(0), _inputs(cfg, frozen=False), MASK)
  assert variables['params']['shape_backbone']['conv1']['kernel'].shape[-1] == 8
  assert variables['params']['flow_backbone']['conv1']['kernel'].shape[-1] == 4
  assert len(variables['params']['flow_backbone']) > len(variables['params']['shape_backbone'])  # 34 > 18 layers
  cfg.backbone.variant_flow = 'caffe2'
  with pytest.raises(ConfigError, match='model.backbone.variant_flow'):
    estimator.build(cfg)
  cfg.backbone.variant_flow, cfg.backbone.depth_flow = '', 35
  with pytest.raises(ConfigError, match='model.backbone.depth_flow'):
    estimator.build(cfg)


@pytest.mark.parametrize('history_on', [False, True])
def test_unread_angle_is_imputed_and_validity_optional(history_on):
  """A NaN tip angle (the electrode not found) enters at the training mean: finite forces, the same as
  feeding that mean; model.use_angle_valid adds one input column, the validity, which then matters."""
  cfg = _tiny_config('lstm_shape', frozen=True)
  cfg.use_geometry = cfg.geometry_history = history_on
  net = estimator.build(cfg)
  inputs = _inputs(cfg, frozen=True)
  if history_on:
    inputs['geometry'] = np.random.default_rng(4).normal(size=(B, T, 6)).astype(np.float32)
  variables = _variables(net, inputs, seed=1)
  stats = dict(variables['stats'])
  if history_on:
    mean_rad = 0.3
    hm = np.array(stats['history_mean'], np.float32)
    hm[6] = mean_rad  # the angle's 'value' entry (after the 6 moments)
    stats['history_mean'] = hm
  else:
    mean_rad = 0.3
    stats['angle_mean'] = np.float32(mean_rad)
  variables = {**variables, 'stats': stats}
  run = _jit(lambda v, x: net.apply(v, x, jnp.asarray(MASK)))
  lost = {**inputs, 'angle': inputs['angle'].copy()}
  lost['angle'][0, 1] = np.nan
  imputed = {**inputs, 'angle': inputs['angle'].copy()}
  imputed['angle'][0, 1] = math.degrees(mean_rad)
  force = np.asarray(run(variables, lost))
  assert np.isfinite(force).all()
  np.testing.assert_allclose(force, np.asarray(run(variables, imputed)), atol=1e-5)
  cfg.use_angle_valid = True
  with_valid = estimator.build(cfg)
  v2 = _variables(with_valid, inputs, seed=1)
  assert with_valid.angle_valid_input and not net.angle_valid_input
  run2 = _jit(lambda v, x: with_valid.apply(v, x, jnp.asarray(MASK)))
  f_lost, f_imputed = np.asarray(run2(v2, lost)), np.asarray(run2(v2, imputed))
  assert np.isfinite(f_lost).all() and np.abs(f_lost - f_imputed)[MASK].max() > 1e-6
