"""cforce.data.pipeline: splits, folds, padded batches."""

import ml_collections
import numpy as np
import pytest

from cforce.data import pipeline
from cforce.errors import ConfigError


def _examples(n=20, seed=0):
  rng = np.random.default_rng(seed)
  lengths = rng.permutation(np.arange(30, 30 + 7 * n, 7))  # distinct lengths
  out = []
  for i, t in enumerate(lengths):
    out.append({
        'name': f'seq{i:03d}', 'length': np.int32(t),
        'amplitude_mm': np.float32(rng.uniform(0, 12.5)), 'frequency_hz': np.float32(rng.uniform(0.1, 1)),
        'tissue_angle_deg': np.float32(rng.uniform(-37, -10)),
        'shape': rng.integers(0, 255, (t, 4, 4, 3), dtype=np.uint8),
        'flow': rng.integers(0, 255, (t, 4, 4, 2), dtype=np.uint8),
        'angle': rng.normal(size=t).astype(np.float32),
        'force': rng.normal(size=(t, 2)).astype(np.float32),
    })
  return out


def _cfg(**kw):
  c = ml_collections.ConfigDict(dict(split='paper', paper_test_each=4, num_folds=5, fold=0,
                                     val_fraction=0.2))
  c.update(kw)
  return c


def test_paper_split_is_four_longest_and_four_shortest():
  ex = _examples()
  s = pipeline.make_split(ex, _cfg(), seed=0)
  lengths = np.array([e['length'] for e in ex])
  order = np.argsort(lengths)
  assert set(s.test) == set(order[:4]) | set(order[-4:])
  assert len(s.test) == 8
  assert not set(s.train) & set(s.val) and not (set(s.train) | set(s.val)) & set(s.test)
  assert sorted(s.train + s.val + s.test) == list(range(len(ex)))
  assert len(s.val) == round(0.2 * 12)
  assert s == pipeline.make_split(ex, _cfg(), seed=0)  # deterministic


def test_paper_split_too_few_sequences():
  with pytest.raises(ConfigError, match='at least 10'):
    pipeline.make_split(_examples(9), _cfg(), seed=0)


def test_kfold_partitions_and_stratifies():
  ex = _examples(40)
  tests = [pipeline.make_split(ex, _cfg(split='kfold', fold=k), seed=3).test for k in range(5)]
  flat = sorted(i for t in tests for i in t)
  assert flat == list(range(40))  # every sequence tested exactly once
  assert all(len(t) == 8 for t in tests)
  lengths = np.array([e['length'] for e in ex])
  # stratified on length too: each fold's mean length is near the overall one
  for t in tests:
    assert abs(lengths[list(t)].mean() - lengths.mean()) < 0.25 * lengths.std()
  amps = np.array([e['amplitude_mm'] for e in ex])
  for t in tests:
    high = (amps[list(t)] > np.median(amps)).sum()
    assert 2 <= high <= 6
  assert tests[0] != pipeline.make_split(ex, _cfg(split='kfold', fold=0), seed=4).test


def test_epoch_batches_deterministic_and_complete():
  idx = list(range(23))
  lengths = list(np.random.default_rng(1).integers(10, 100, 23))
  a = pipeline.epoch_batches(idx, 4, seed=0, epoch=2, lengths=lengths, bucket_batches=2)
  b = pipeline.epoch_batches(idx, 4, seed=0, epoch=2, lengths=lengths, bucket_batches=2)
  c = pipeline.epoch_batches(idx, 4, seed=0, epoch=3, lengths=lengths, bucket_batches=2)
  assert a == b and a != c
  assert sorted(i for batch in a for i in batch) == idx
  assert all(len(batch) <= 4 for batch in a)


def test_collate_pads_and_masks():
  ex = _examples(3)
  items = [pipeline.sequence_inputs(e, ('shape', 'flow'), flow_stack=3) for e in ex[:2]]
  batch = pipeline.collate(items, batch_size=4, pad_multiple=16)
  t_max = max(int(e['length']) for e in ex[:2])
  t_pad = -(-t_max // 16) * 16
  assert batch['mask'].shape == (4, t_pad) and batch['shape'].shape == (4, t_pad, 4, 4, 3)
  assert batch['flow'].shape == (4, t_pad, 4, 4, 6) and batch['flow'].dtype == np.uint8
  for b, e in enumerate(ex[:2]):
    t = int(e['length'])
    assert batch['mask'][b].sum() == t and batch['mask'][b, :t].all()
    np.testing.assert_array_equal(batch['force'][b, :t], e['force'])
    np.testing.assert_array_equal(batch['force'][b, t:], 0)
    # stacked flow, oldest first: the last two channels are the current step's flow
    np.testing.assert_array_equal(batch['flow'][b, :t, ..., 4:], e['flow'])
    np.testing.assert_array_equal(batch['flow'][b, 2:t, ..., :2], e['flow'][:t - 2])
  assert not batch['mask'][2:].any()


def test_features_replace_images():
  ex = _examples(2)
  feats = {'shape': np.ones((int(ex[0]['length']), 7), np.float32)}
  item = pipeline.sequence_inputs(ex[0], ('shape',), features=feats)
  assert item['shape'].shape == (int(ex[0]['length']), 7) and 'flow' not in item


def test_train_sequences_takes_nested_subsets_and_keeps_val_and_test():
  ex = _examples(40)
  full = pipeline.make_split(ex, _cfg(split='kfold', fold=1), seed=3)
  subsets = [pipeline.make_split(ex, _cfg(split='kfold', fold=1, train_sequences=n), seed=3)
             for n in (4, 8, 16, len(full.train))]
  for s, n in zip(subsets, (4, 8, 16, len(full.train))):
    assert len(s.train) == n and set(s.train) <= set(full.train)
    assert s.val == full.val and s.test == full.test
  assert set(subsets[0].train) < set(subsets[1].train) < set(subsets[2].train)
  assert subsets[-1].train == full.train
  with pytest.raises(ConfigError, match=f'train_sequences=99: only {len(full.train)} training'):
    pipeline.make_split(ex, _cfg(split='kfold', fold=1, train_sequences=99), seed=3)


def test_geometric_inputs_are_the_moments_then_the_links_reading():
  from cforce.models import estimator  # pylint: disable=g-import-not-at-top
  from cforce.preprocess import moments  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  shape = rng.integers(0, 255, (5, 16, 16, 3), dtype=np.uint8)
  links = rng.normal(size=(5, 4)).astype(np.float32)
  example = {'shape': shape, 'links': links, 'angle': np.zeros(5, np.float32), 'force': np.zeros((5, 2), np.float32)}
  both = pipeline.sequence_inputs(example, (), geometry=True, links=True)['geometry']
  np.testing.assert_array_equal(both, np.concatenate([moments.shape_moments(shape), links], 1))
  alone = pipeline.sequence_inputs(example, (), geometry=True, links=True, moments=False)['geometry']
  np.testing.assert_array_equal(alone, links)
  cfg = estimator.default_model_config('lstm_shape')
  cfg.use_geometry = cfg.use_links = True
  assert estimator.geometry_width(cfg) == both.shape[1]
  cfg.use_moments = False
  assert estimator.geometry_width(cfg) == alone.shape[1] == 4
  with pytest.raises(ConfigError, match='model.links|links'):
    pipeline.sequence_inputs({k: v for k, v in example.items() if k != 'links'}, (), geometry=True, links=True)
