"""cforce.models.features: cached frozen-backbone features equal a direct forward pass; cache keys."""

import pathlib
import sys

import jax
import numpy as np

import tinydata
from cforce.models import features
from cforce.models import convert
from cforce.models import estimator
from cforce.models import resnet
from cforce.preprocess import flow_encoding

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position

INFO = {'image_size': 16, 'flow_stack': 2}


def _direct(module, variables, x, kind):
  return np.asarray(module.apply(variables, resnet.normalize(x, kind), train=False))


def test_features_equal_direct_forward_and_are_cached(tmp_path):
  examples = tinydata.tiny_examples(num=2)
  model_cfg = tiny.get_config('lstm_mfn').model
  feats = features.load_or_compute(examples, info=INFO, model_cfg=model_cfg, flow_stack=2,
                                   cache_dir=tmp_path, seed=0, progress=False)
  for m, kind in (('shape', 'keras_caffe'), ('flow', 'flow')):
    module = estimator.backbone(model_cfg, m)
    variables, origin = features.backbone_variables(model_cfg, m, module, module.in_channels, 16, 0)
    assert origin == 'random-init-seed0'
    for e, f in zip(examples, feats[m]):
      x = e[m] if m == 'shape' else np.asarray(flow_encoding.stack(e[m], 2))
      assert f.shape == (len(x), resnet.feature_dim(18, 4))
      np.testing.assert_allclose(f, _direct(module, variables, x, kind), rtol=1e-4, atol=1e-5)
  files = sorted(tmp_path.glob('*.npz'))
  assert [p.name.split('-')[0] for p in files] == ['flow', 'shape']
  stamp = [p.stat().st_mtime_ns for p in files]
  again = features.load_or_compute(examples, info=INFO, model_cfg=model_cfg, flow_stack=2,
                                   cache_dir=tmp_path, seed=0, progress=False)
  assert [p.stat().st_mtime_ns for p in sorted(tmp_path.glob('*.npz'))] == stamp  # read, not rewritten
  for m in ('shape', 'flow'):
    for a, b in zip(feats[m], again[m]):
      np.testing.assert_array_equal(a, b)
  # Another backbone, flow stacking or dataset: another file.
  k = features.cache_key(model_cfg, 'shape', 2, 'w', features.dataset_identity(examples, INFO))
  assert k != features.cache_key(model_cfg, 'shape', 3, 'w', features.dataset_identity(examples, INFO))
  assert k != features.cache_key(model_cfg, 'shape', 2, 'w', features.dataset_identity(examples[:-1], INFO))
  model_cfg.backbone.width = 8
  assert k != features.cache_key(model_cfg, 'shape', 2, 'w', features.dataset_identity(examples, INFO))


def test_pretrained_weights_are_used_and_inflated_for_flow(tmp_path):
  examples = tinydata.tiny_examples(num=2)
  model_cfg = tiny.get_config('lstm_mfn').model
  rgb = resnet.ResNet(depth=18, variant='keras', in_channels=3, width=4)
  variables = rgb.init(jax.random.PRNGKey(42), np.zeros((1, 16, 16, 3), np.float32))
  # Non-trivial BatchNorm statistics, so a loader that ignored them would be caught.
  stats = jax.tree_util.tree_map(lambda v: np.asarray(v) + 0.1, variables['batch_stats'])
  variables = {'params': jax.device_get(variables['params']), 'batch_stats': stats}
  wdir = convert.save_converted(variables, tmp_path / 'w', depth=18, variant='keras')
  model_cfg.backbone.weights = str(wdir)
  feats = features.load_or_compute(examples, info=INFO, model_cfg=model_cfg, flow_stack=2,
                                   cache_dir=tmp_path / 'cache', seed=0, progress=False)
  np.testing.assert_allclose(feats['shape'][0], _direct(rgb, variables, examples[0]['shape'], 'keras_caffe'),
                             rtol=1e-4, atol=1e-5)
  flow_net = estimator.backbone(model_cfg, 'flow')
  inflated = convert.inflate_conv1(variables, 4)
  x = np.asarray(flow_encoding.stack(examples[1]['flow'], 2))
  np.testing.assert_allclose(feats['flow'][1], _direct(flow_net, inflated, x, 'flow'), rtol=1e-4, atol=1e-5)
