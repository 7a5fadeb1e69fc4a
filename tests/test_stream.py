"""cforce.stream: a network fed one step at a time (its recurrent state, MFN memory, geometry history
and transformer cache carried between calls) computes what the offline network computes."""

import jax
import numpy as np
import pytest

from cforce.models import estimator
from cforce.models import resnet

T_STREAM = 9


def _config(name):
  cfg = estimator.default_model_config(name)
  small = lambda v: max(2, v // 64)
  cfg.backbone.depth, cfg.backbone.width, cfg.backbone.frozen = 18, 8, True
  cfg.flow_stack = 2
  cfg.shape_dense, cfg.flow_dense = small(cfg.shape_dense), small(cfg.flow_dense)
  cfg.shape_layers = tuple(small(v) for v in cfg.shape_layers)
  cfg.flow_layers = tuple(small(v) for v in cfg.flow_layers)
  cfg.head = tuple(small(v) for v in cfg.head)
  if 'shape' in cfg.modalities:
    cfg.use_geometry = cfg.geometry_history = cfg.geometry_skip = True
    if cfg.temporal == 'transformer':
      cfg.shape_dense = 7  # d_model 7 + 49
  return cfg


def _inputs(cfg, t, seed=0):
  rng = np.random.default_rng(seed)
  inputs = {'angle': rng.uniform(-30, 30, (2, t)).astype(np.float32),
            'geometry': rng.normal(size=(2, t, 6)).astype(np.float32)}
  for m in cfg.modalities:
    inputs[m] = rng.normal(size=(2, t, resnet.feature_dim(18, 8))).astype(np.float32)
  return inputs


def _stream(net, variables, inputs, t):
  mask = np.ones((2, 1), bool)
  first = {k: v[:, :1] for k, v in inputs.items()}
  carry = net.init(jax.random.key(0), first, mask)['carry']
  step = jax.jit(lambda v, c, x: net.apply({**v, 'carry': c}, x, mask, mutable=['carry']))
  out = []
  for k in range(t):
    y, c = step(variables, carry, {n: v[:, k:k + 1] for n, v in inputs.items()})
    carry = c['carry']
    out.append(np.asarray(y))
  return np.concatenate(out, axis=1)


@pytest.mark.parametrize('name', estimator.NETWORKS)
def test_streamed_network_equals_the_offline_network(name):
  cfg = _config(name)
  offline, streamed = estimator.build(cfg), estimator.build(cfg, streaming=True)
  inputs = _inputs(cfg, T_STREAM)
  mask = np.ones((2, T_STREAM), bool)
  variables = offline.init(jax.random.key(1), inputs, mask)
  rng = np.random.default_rng(2)  # non-trivial statistics, so standardisation is exercised too
  variables['stats'] = jax.tree_util.tree_map(
      lambda x: np.asarray(rng.uniform(0.5, 1.5, x.shape), np.float32), variables['stats'])
  want = np.asarray(jax.jit(lambda v, x: offline.apply(v, x, mask))(variables, inputs))
  got = _stream(streamed, variables, inputs, T_STREAM)
  np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
  assert np.abs(want).max() > 1e-2


def test_streamed_transformer_sees_a_bounded_window():
  cfg = _config('transformer_flow')
  cfg.transformer.stream_window = 3
  offline, streamed = estimator.build(cfg), estimator.build(cfg, streaming=True)
  inputs = _inputs(cfg, T_STREAM)
  mask = np.ones((2, T_STREAM), bool)
  variables = offline.init(jax.random.key(1), inputs, mask)
  want = np.asarray(offline.apply(variables, inputs, mask))
  got = _stream(streamed, variables, inputs, T_STREAM)
  np.testing.assert_allclose(got[:, :4], want[:, :4], atol=1e-5)  # ≤ window + 1 steps: exact
  assert np.abs(got[:, 4:] - want[:, 4:]).max() > 1e-4                # later: the window only
  cfg.transformer.causal = False
  with pytest.raises(Exception, match='model.transformer.causal'):
    estimator.build(cfg, streaming=True)
