"""cforce.models.temporal: blocks by name. A temporal block defined and registered in this file, with
its own sub-config, trains from a config like any Table-III block."""

import json
import pathlib
import sys

import flax.linen as nn
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

import tinydata
from cforce import experiment
from cforce import training
from cforce.errors import ConfigError
from cforce.models import estimator
from cforce.models import temporal

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position


class CausalAverage(nn.Module):
  """A Dense projection, then each step the exponential average of the steps so far (causal)."""
  features: int
  decay: float

  @nn.compact
  def __call__(self, x, mask, train=False):
    h = nn.Dense(self.features, name='proj')(x) * mask[..., None]
    t = jnp.arange(x.shape[1])
    w = jnp.where(t[None, :] <= t[:, None], self.decay ** (t[:, None] - t[None, :]), 0.0)  # (T, T)
    return jnp.einsum('st,btf->bsf', w, h) / jnp.maximum(jnp.einsum('st,bt->bs', w, mask)[..., None], 1e-6)


def _build(layers, options, *, streaming, name):
  del layers, streaming
  return CausalAverage(int(options['features']), float(options['decay']), name=name)


def _check(options, d_model, streaming):
  if not 0 < options['decay'] < 1:
    raise ConfigError(f'model.causal_average.decay: must lie in (0, 1), got {options["decay"]}')


temporal.register(temporal.TemporalBlock('causal_average', _build, uses_layers=False, check=_check,
                                         defaults={'features': 6, 'decay': 0.7}), replace=True)


def _config(data_dir, **options):
  c = tiny.get_config('lstm_shape')
  c.model.temporal = 'causal_average'
  c.model.causal_average = ml_collections.ConfigDict({'features': 6, 'decay': 0.7, **options})
  c.data.dir = str(data_dir)
  c.data.pad_multiple = 40
  c.train.epochs = 3
  c.train.evaluate = False
  return c


@pytest.fixture(scope='module')
def data_dir(tmp_path_factory):
  tinydata.use_compilation_cache()
  return tinydata.write_tiny_dataset(tmp_path_factory.mktemp('tiny') / 'prepared')


def test_a_registered_block_trains_from_a_config(data_dir, tmp_path):
  config = experiment.resolve_config(_config(data_dir))
  state, _ = training.train(config, tmp_path / 'run')
  params = state['params']
  assert set(params['shape_causal_average']) == {'proj'}  # the block, under the stream's name
  assert params['shape_causal_average']['proj']['kernel'].shape[-1] == 6  # from its sub-config
  log = [json.loads(line) for line in (tmp_path / 'run' / 'metrics.jsonl').read_text().splitlines()]
  assert len(log) == 3 and all(np.isfinite(r['train_loss']) for r in log)
  assert log[-1]['train_loss'] < log[0]['train_loss']


def test_the_blocks_own_check_and_unknown_blocks_are_one_line(data_dir):
  with pytest.raises(ConfigError, match=r'model.causal_average.decay: must lie in \(0, 1\)'):
    estimator.build(experiment.resolve_config(_config(data_dir, decay=1.5)).model)
  c = _config(data_dir)
  c.model.temporal = 'nope'
  with pytest.raises(ConfigError, match="model.temporal: must be one of 'lstm', 'gru', 'transformer'"):
    experiment.resolve_config(c)
