"""tools/pretrain_backbone.py: a backbone fitted to the simulator's ground truth loads like converted weights."""

import importlib.util
import pathlib
import sys

import jax
import numpy as np
import pytest

from cforce.models import estimator
from cforce.models import features as features_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
_spec = importlib.util.spec_from_file_location('pretrain_backbone', ROOT / 'tools' / 'pretrain_backbone.py')
pretrain_backbone = importlib.util.module_from_spec(_spec)
sys.modules["pretrain_backbone"] = pretrain_backbone  # flax modules look their module up
_spec.loader.exec_module(pretrain_backbone)


def test_motion_targets_are_the_geometry_change_behind_each_stacked_flow_field():
  g = np.cumsum(np.arange(24, dtype=np.float64).reshape(8, 3) ** 1.5, axis=0)
  m = pretrain_backbone.motion_targets(g, flow_stack=2)
  assert m.shape == (8, 6)
  np.testing.assert_allclose(m[5, :3], g[5] - g[4])
  np.testing.assert_allclose(m[5, 3:], g[4] - g[3])
  np.testing.assert_array_equal(m[0], 0)


def test_truth_targets_convert_units():
  mask = np.zeros((2, 4, 8), bool)
  mask[:, 1:3, 2:6] = True
  t = pretrain_backbone.truth_targets({'tip_axis_deg': np.array([90.0, -45.0]),
                                       'tip_xy_px': np.array([[8.0, 4.0], [4.0, 2.0]]), 'mask': mask}, 8)
  np.testing.assert_allclose(t[:, :2], [[0.0, -1.0], [-1.0, 0.0]], atol=1e-12)  # sin, cos of 2·axis
  np.testing.assert_allclose(t[:, 2:4], [[1.0, 0.5], [0.5, 0.25]])
  np.testing.assert_allclose(t[0, 4:7], [8 / 32, 3.5 / 8, 1.5 / 8])  # area fraction, centroid in widths


@pytest.mark.parametrize('modality', ['shape', 'flow'])
def test_pretrained_backbone_learns_and_loads_through_model_backbone_weights(simulated_small, tmp_path, modality):
  root, prepared = simulated_small, simulated_small / 'prepared'
  c = __import__('tiny').get_config('lstm_mfn')
  c.data.raw_dir, c.data.dir, c.data.image_size = str(root / 'raw'), str(prepared), 16
  out = tmp_path / f'w_{modality}'
  res = pretrain_backbone.pretrain(c, modality, out, steps=80, batch=16, log=lambda m: None)
  assert res['loss_last'] < 0.7 * res['loss_first']
  assert len(res['r2_held_out']) == (10 if modality == 'shape' else 10 * c.data.flow_stack)
  assert (out / 'variables.npz').is_file() and (out / 'pretrain.json').is_file()
  c.model.backbone.weights = str(out) if modality == 'shape' else ''
  c.model.backbone.weights_flow = str(out) if modality == 'flow' else ''
  module = estimator.backbone(c.model, modality)
  loaded, source = features_lib.backbone_variables(c.model, modality, module, module.in_channels, 16, 0)
  assert source.startswith(str(out.absolute()))
  saved = np.load(out / 'variables.npz')
  np.testing.assert_array_equal(np.asarray(loaded['params']['conv1']['kernel']), saved['params/conv1/kernel'])
  x = np.random.default_rng(0).uniform(0, 1, (2, 16, 16, module.in_channels)).astype(np.float32)
  feats = jax.jit(lambda v, x: module.apply(v, x, train=False))(loaded, x)
  assert np.all(np.isfinite(np.asarray(feats)))
