"""Splits, cross-validation folds and padded batches of whole sequences.

Examples are the per-sequence dicts of `cforce.data.dataset.read_all` (keys `shape`, `flow`, `angle`,
`force`, `frame_times`, `length`, `amplitude_mm`, `frequency_hz`, `tissue_angle_deg`, `name`). A split
is three tuples of indices into that list. Everything here is deterministic from the seed.

Splits:
- `paper` (§II): the `each` longest and the `each` shortest sequences are the test set (4 + 4 in the
  paper, ~15 % of the frames); ties broken by name.
- `kfold`: stratified folds — every fold gets one sequence of each length range, and within that the
  amplitude, frequency and tissue angle are balanced greedily (see `kfold_assignment`).
- The validation set is drawn from the training sequences, stratified by length (one sequence from each
  of `n_val` consecutive length ranges).

Batches pad every sequence to the batch's longest one rounded up to `pad_multiple` steps (fewer distinct
shapes → fewer recompiles) and pad the batch itself to `batch_size` rows with empty sequences, so a jit
step sees a handful of shapes per run. `mask` (B, T) bool marks the real steps.
"""

from __future__ import annotations

import dataclasses
from typing import Iterator, Mapping, Sequence

import numpy as np

from cforce.errors import ConfigError

STRATA_KEYS = ('amplitude_mm', 'frequency_hz', 'tissue_angle_deg')


@dataclasses.dataclass(frozen=True)
class Split:
  """Indices into the example list (each sorted ascending)."""
  train: tuple[int, ...]
  val: tuple[int, ...]
  test: tuple[int, ...]

  def get(self, name: str) -> tuple[int, ...]:
    if name not in ('train', 'val', 'test'):
      raise ConfigError(f'split {name!r} is not one of train, val, test')
    return getattr(self, name)


def _lengths(examples: Sequence[Mapping]) -> np.ndarray:
  return np.array([int(e['length']) for e in examples])


def _names(examples: Sequence[Mapping]) -> list[str]:
  return [e['name'].decode() if isinstance(e['name'], bytes) else str(e['name']) for e in examples]


def paper_test_indices(lengths: Sequence[int], names: Sequence[str], each: int = 4) -> list[int]:
  """The `each` longest and `each` shortest sequences (ties by name), as sorted indices; none for
  each = 0 (a run that is only evaluated on other recordings, `cforce.evaluate --data`)."""
  n = len(lengths)
  if n < 2 * each + 2:
    raise ConfigError(f'data.split=paper needs at least {2 * each + 2} sequences, the dataset has {n}')
  order = sorted(range(n), key=lambda i: (lengths[i], names[i]))
  return sorted(order[:each] + order[n - each:])


def kfold_assignment(examples: Sequence[Mapping], num_folds: int, seed: int) -> np.ndarray:
  """(N,) int fold of each sequence, stratified over length, amplitude, frequency and tissue angle.

  The sequences are sorted by length and dealt in consecutive blocks of `num_folds`, one per fold, so
  every fold gets one sequence from each length range. Within a block the members (in a seeded random
  order) go greedily to the free fold whose running sum of standardised (amplitude, frequency, tissue
  angle) stays closest to zero, which keeps those three balanced across folds as well.
  """
  n = len(examples)
  if num_folds < 2 or num_folds > n:
    raise ConfigError(f'data.num_folds={num_folds} must be in 2..{n} (number of sequences)')
  rng = np.random.default_rng([seed, 7919])
  z = np.stack([np.array([float(e[k]) for e in examples]) for k in STRATA_KEYS], 1)
  z = (z - z.mean(0)) / np.where(z.std(0) > 0, z.std(0), 1.0)
  lengths, names = _lengths(examples), _names(examples)
  order = sorted(range(n), key=lambda i: (lengths[i], names[i]))
  folds = np.empty(n, int)
  sums = np.zeros((num_folds, z.shape[1]))
  for start in range(0, n, num_folds):
    block = [order[start + j] for j in rng.permutation(min(num_folds, n - start))]
    free = list(rng.permutation(num_folds))  # a short last block must not always fill fold 0 first
    for i in block:
      f = min(free, key=lambda f: float(np.sum((sums[f] + z[i]) ** 2)))
      free.remove(f)
      folds[i] = f
      sums[f] += z[i]
  return folds


def validation_indices(train: Sequence[int], lengths: Sequence[int], fraction: float,
                       seed: int) -> list[int]:
  """A length-stratified `fraction` of `train` (at least one when fraction > 0 and ≥ 2 sequences)."""
  train = sorted(train, key=lambda i: (lengths[i], i))
  if fraction <= 0 or len(train) < 2:
    return []
  n_val = min(len(train) - 1, max(1, int(round(fraction * len(train)))))
  rng = np.random.default_rng([seed, 104729])
  chunks = np.array_split(np.arange(len(train)), n_val)
  return sorted(train[int(rng.choice(c))] for c in chunks)


def make_split(examples: Sequence[Mapping], data_cfg, seed: int) -> Split:
  """The train / val / test split named by `data_cfg` (fields split, num_folds, fold, val_fraction,
  paper_test_each, train_sequences).

  With `train_sequences` n > 0 only n of the training sequences are trained on (a learning curve):
  val and test stay as they are, and the n are a seeded draw that grows by adding sequences, so the
  training set of a smaller n is part of every larger one. Raises ConfigError when fewer are left.
  """
  lengths, names = _lengths(examples), _names(examples)
  if data_cfg.split == 'paper':
    test = paper_test_indices(lengths, names, int(data_cfg.get('paper_test_each', 4)))
  elif data_cfg.split == 'kfold':
    folds = kfold_assignment(examples, int(data_cfg.num_folds), seed)
    if not 0 <= data_cfg.fold < data_cfg.num_folds:
      raise ConfigError(f'data.fold={data_cfg.fold} must be in 0..{data_cfg.num_folds - 1}')
    test = [int(i) for i in np.flatnonzero(folds == data_cfg.fold)]
  else:
    raise ConfigError(f"data.split={data_cfg.split!r} is not one of 'paper', 'kfold'")
  rest = [i for i in range(len(examples)) if i not in set(test)]
  val = validation_indices(rest, lengths, float(data_cfg.val_fraction), seed)
  train = [i for i in rest if i not in set(val)]
  n = int(data_cfg.get('train_sequences', 0))
  if n > 0:
    if n > len(train):
      raise ConfigError(f'data.train_sequences={n}: only {len(train)} training sequences in this split '
                        f'({len(examples)} sequences, {len(test)} test, {len(val)} validation)')
    order = np.random.default_rng([seed, 7919]).permutation(len(train))
    train = sorted(train[int(k)] for k in order[:n])
  return Split(tuple(train), tuple(val), tuple(sorted(test)))


# --------------------------------------------------------------------------------------------------
# Standardisation statistics.


def _mean_std(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Per-column mean and std of (N, D) float64; a column constant over N gets std 1 (it is then only
  centred: dividing by ~0 would blow up the smallest deviation on unseen frames)."""
  if np.isnan(x).any():  # a tip angle not read (NaN): the statistics of the frames that were
    mean, std = np.nanmean(x, 0), np.nanstd(x, 0)
    mean, std = np.nan_to_num(mean), np.nan_to_num(std)
  else:
    mean, std = x.mean(0), x.std(0)
  floor = 1e-6 * np.maximum(np.abs(mean), 1.0)
  return mean, np.where(std > floor, std, 1.0)


def input_statistics(items: Sequence[Mapping[str, np.ndarray]], indices: Sequence[int],
                     feature_keys: Sequence[str] = (), *,
                     history_of: Sequence[str] = ()) -> dict[str, np.ndarray]:
  """Mean and std of a network's inputs and targets over the frames of the sequences `indices`.

  Args:
    items: per-sequence inputs (`sequence_inputs`): 'angle' (T,) degrees, 'force' (T, 2) N, and
      (T, F) cached features or shape moments under each of `feature_keys`.
    indices: the training sequences; no other sequence's frames enter.
    history_of: keys of per-frame signals ('geometry', 'angle' in rad) whose causal history
      (`cforce.preprocess.history`, per sequence, the signals concatenated in this order) the
      network reads (`model.geometry_history`).

  Returns:
    The `stats` collection of `cforce.models.estimator.Estimator`, float32: angle_mean/_std () in rad,
    force_mean/_std (2,) N, {key}_mean/_std (F,) for each feature key, and with `history_of`
    history_mean/_std (7G,), G the signals' total width.
  """
  if not indices:
    raise ValueError('no training sequences to take statistics from')
  out = {}

  def put(name, x):
    mean, std = _mean_std(np.asarray(x, np.float64).reshape(len(x), -1))
    shape = np.shape(x)[1:]
    out[f'{name}_mean'] = mean.reshape(shape).astype(np.float32)
    out[f'{name}_std'] = std.reshape(shape).astype(np.float32)

  put('angle', np.deg2rad(np.concatenate([np.asarray(items[i]['angle'], np.float64) for i in indices])))
  put('force', np.concatenate([items[i]['force'] for i in indices]))
  for key in feature_keys:
    put(key, np.concatenate([items[i][key] for i in indices]))
  if history_of:
    from cforce.preprocess import history  # pylint: disable=g-import-not-at-top

    def signals(item):  # an angle not read enters at the mean, as in the estimator
      cols = [np.nan_to_num(np.deg2rad(np.asarray(item['angle'], np.float64)), nan=float(out['angle_mean']))[:, None]
              if k == 'angle'
              else np.asarray(item[k], np.float64) for k in history_of]
      return np.concatenate(cols, axis=1)

    put('history', np.concatenate([history.causal_history(signals(items[i])) for i in indices]))
  return out


# --------------------------------------------------------------------------------------------------
# Batches.


def pad_length(max_len: int, multiple: int) -> int:
  """max_len rounded up to a multiple of `multiple` (≥ 1)."""
  multiple = max(1, int(multiple))
  return -(-int(max_len) // multiple) * multiple


def epoch_batches(indices: Sequence[int], batch_size: int, *, seed: int, epoch: int,
                  shuffle: bool = True, lengths: Sequence[int] | None = None,
                  bucket_batches: int = 0) -> list[list[int]]:
  """Index lists of one epoch's batches, a pure function of (seed, epoch).

  With `lengths` and `bucket_batches` > 0, each run of `bucket_batches` batches is sorted by length
  before being cut into batches (less padding), then the batch order is shuffled again.
  """
  idx = list(indices)
  if shuffle:
    rng = np.random.default_rng([seed, epoch])
    idx = [idx[i] for i in rng.permutation(len(idx))]
  if lengths is not None and bucket_batches > 0:
    span = batch_size * bucket_batches
    idx = [i for s in range(0, len(idx), span)
           for i in sorted(idx[s:s + span], key=lambda j: lengths[j])]
  batches = [idx[s:s + batch_size] for s in range(0, len(idx), batch_size)]
  if shuffle and lengths is not None and bucket_batches > 0:
    rng = np.random.default_rng([seed, epoch, 1])
    batches = [batches[i] for i in rng.permutation(len(batches))]
  return batches


def stack_flow(flow: np.ndarray, flow_stack: int) -> np.ndarray:
  """(T, S, S, 2) uint8 encoded flow → (T, S, S, 2L) with the dataset's encoding's stacking."""
  from cforce.preprocess import flow_encoding  # pylint: disable=g-import-not-at-top
  return flow_encoding.stack(flow, flow_stack)


def geometry_inputs(shape: np.ndarray, links_values: np.ndarray | None, *, use_moments: bool = True,
                    use_links: bool = False) -> np.ndarray:
  """(T, G) float32 geometric inputs of T frames: the shape moments of (T, S, S, 3) uint8 `shape`
  images (`cforce.preprocess.moments`, 6) with `use_moments`, then with `use_links` the links stage's
  (T, L) reading (`cforce.preprocess.links`: the joints' bending and the tissue angle). Training and
  the stream both build them here."""
  parts = []
  if use_moments:
    from cforce.preprocess import moments  # pylint: disable=g-import-not-at-top
    parts.append(moments.shape_moments(shape))
  if use_links:
    parts.append(np.asarray(links_values, np.float32).reshape(len(shape), -1))
  return np.concatenate(parts, axis=-1).astype(np.float32)


def sequence_inputs(example: Mapping[str, np.ndarray], modalities: Sequence[str], *,
                    flow_stack: int = 1,
                    features: Mapping[str, np.ndarray] | None = None,
                    geometry: bool = False, links: bool = False, moments: bool = True) -> dict[str, np.ndarray]:
  """The per-sequence arrays a model reads: modality inputs, `angle` (T,), `force` (T, 2), and with
  `geometry` the (T, G) `geometry_inputs` (the shape moments unless `moments` is False, the links
  reading with `links`).

  Images stay uint8 (normalised inside the jitted step); flow is stacked over `flow_stack` steps.
  With `features` ({modality: (T, F) float32}) the cached backbone features replace the images.
  """
  out = {'angle': np.asarray(example['angle'], np.float32),
         'force': np.asarray(example['force'], np.float32)}
  if geometry:
    if links and 'links' not in example:
      raise ConfigError("model.use_links: the prepared dataset has no 'links' (its pipeline lacks the links "
                        "stage; prepare it again with the default stages)")
    out['geometry'] = geometry_inputs(example['shape'], example.get('links'), use_moments=moments, use_links=links)
  for m in modalities:
    if features is not None:
      out[m] = np.asarray(features[m], np.float32)
    elif m == 'flow':
      out[m] = stack_flow(np.asarray(example['flow']), flow_stack)
    else:
      out[m] = np.asarray(example[m])
  return out


def collate(items: Sequence[Mapping[str, np.ndarray]], batch_size: int,
            pad_multiple: int, t_pad: int | None = None) -> dict[str, np.ndarray]:
  """Pads per-sequence arrays (leading axis T) into one batch.

  Returns every key of the items as (batch_size, T_pad, ...) zero-padded arrays plus `mask`
  (batch_size, T_pad) bool; rows past len(items) are empty (mask all False). T_pad is `t_pad` when
  given (one process's rows of a global batch padded like the rest), else the longest item's length
  rounded up to `pad_multiple`. `items` may be empty only with `t_pad`.
  """
  if (not items and t_pad is None) or len(items) > batch_size:
    raise ValueError(f'need 1..{batch_size} sequences, got {len(items)}')
  if t_pad is None:
    t_pad = pad_length(max(len(it['force']) for it in items), pad_multiple)
  out = {}
  for key in items[0]:
    first = items[0][key]
    arr = np.zeros((batch_size, t_pad) + first.shape[1:], first.dtype)
    for b, it in enumerate(items):
      arr[b, :len(it[key])] = it[key]
    out[key] = arr
  mask = np.zeros((batch_size, t_pad), bool)
  for b, it in enumerate(items):
    mask[b, :len(it['force'])] = True
  out['mask'] = mask
  return out


def random_windows(length: int, *, seed: int, epoch: int, prepare=None):
  """A per-sequence `prepare` for `iterate_batches` that cuts every sequence to `length` consecutive
  frames at a random start (sequences not longer stay whole), after `prepare` when given.

  Augmentation for few recordings: a recurrent network trained on a few dozen whole sequences learns
  them by heart (their start, their length); windows make every epoch's inputs new sequences whose
  force the network must read off the inputs. Starts are drawn from a generator seeded by
  (seed, epoch), so an epoch's batches stay a pure function of (seed, epoch) — resuming is exact.
  """
  rng = np.random.default_rng([seed, epoch, 2])

  def cut(item):
    item = item if prepare is None else prepare(item)
    t = len(item['force'])
    if t <= length:
      return item
    s = int(rng.integers(0, t - length + 1))
    return {k: v[s:s + length] for k, v in item.items()}

  return cut


def iterate_batches(items: Sequence[Mapping[str, np.ndarray]], batches: Sequence[Sequence[int]],
                    batch_size: int, pad_multiple: int, prepare=None,
                    rows: tuple[int, int] | None = None) -> Iterator[dict[str, np.ndarray]]:
  """Yields `collate` of each index list; `prepare(item) -> item` runs per sequence first (e.g. flow
  stacking), so only one batch's worth of stacked flow is in memory at a time.

  With `rows` = (start, stop) only those rows of each batch are built (this process's share of a
  global batch: stop − start rows, padded to the whole batch's length), and only their sequences
  are read.
  """
  for b in batches:
    if rows is None:
      seqs = [items[i] if prepare is None else prepare(items[i]) for i in b]
      yield collate(seqs, batch_size, pad_multiple)
      continue
    start, stop = rows
    t_pad = pad_length(max(len(items[i]['force']) for i in b), pad_multiple)
    seqs = [items[i] if prepare is None else prepare(items[i]) for i in list(b)[start:stop]]
    yield collate(seqs, stop - start, pad_multiple, t_pad=t_pad)
