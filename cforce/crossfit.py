"""Out-of-fold estimates of a run's training sequences: what the interval is calibrated on.

A run's validation sequences are a poor calibration set on their own. They are few (6–7 of the demo's
40), about half the variance of |error| lies between sequences, and the run's best checkpoint was
chosen on them, so their errors are smaller than those of a new sequence. Over 4-fold CV at two
fresh simulator seeds, the nominal 90 % interval calibrated on them covered 73–79 % of the test
frames.

Cross-fitting calibrates on every training sequence instead. The training split is dealt into
`interval.crossfit_folds` folds (stratified like `data.split=kfold`); sub-model k is the run's own
config trained on the other folds (same steps, schedule, linear-path start, checkpoint choice on the
run's validation split) and estimates the sequences of fold k, which it never saw. These out-of-fold
estimates are as far from the truth as the run's own are on a new sequence of the rig, a little
farther since each sub-model saw fewer sequences, which errs on the side of wider intervals. The
run's point estimate is never touched: the sub-models only supply calibration errors.

Layout: RUN/crossfit/fold<k>/ is sub-model k's run directory (config, checkpoints, metrics.jsonl; an
interrupted one resumes like any run), RUN/crossfit/predictions.npz holds the out-of-fold estimates,
keyed by sequence name, and RUN/crossfit/folds.json what they were made from (the folds and the
config outside `interval`). A later evaluation that finds the same reads them instead of training
again; other folds start the sub-models afresh.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import sys

import jax
import ml_collections
import numpy as np

from cforce import experiment
from cforce.data import pipeline
from cforce.io import atomic_write_text, to_json

DIR = 'crossfit'
SEED_OFFSET = 65537  # the sub-folds' draw, apart from the run's own split draws


def folds(data: experiment.Data, num_folds: int, seed: int) -> list[tuple[int, ...]]:
  """The training split dealt into `num_folds` folds of example indices (at most one fold per
  training sequence), stratified as `pipeline.kfold_assignment` does; [] with < 2 sequences."""
  train = list(data.split.train)
  k = min(int(num_folds), len(train))
  if k < 2:
    return []
  fold_of = pipeline.kfold_assignment([data.examples[i] for i in train], k, seed + SEED_OFFSET)
  return [tuple(i for i, f in zip(train, fold_of) if f == j) for j in range(k)]


def _read_json(path: pathlib.Path):
  try:
    return json.loads(path.read_text())
  except (OSError, ValueError):
    return None


def out_of_fold(config: ml_collections.ConfigDict, workdir: str | os.PathLike, data: experiment.Data,
                ) -> tuple[dict[str, np.ndarray], list[tuple[int, ...]]]:
  """Every training sequence's estimate by the sub-model that did not train on it.

  Args:
    config: the run's resolved config (interval.crossfit_folds folds).
    workdir: the run directory; sub-models go to workdir/crossfit/.
    data: the run's data.

  Returns:
    ({sequence name: (T, 2) float32 estimate, N}, the folds as tuples of example indices). Both
    empty when the training split has fewer than 2 sequences.
  """
  from cforce import training  # pylint: disable=g-import-not-at-top  (training imports evaluation, which imports this)
  fs = folds(data, int(config.interval.crossfit_folds), int(config.seed))
  if not fs:
    return {}, []
  root = pathlib.Path(workdir) / DIR
  fold_names = [[str(data.examples[i]['name']) for i in f] for f in fs]
  # What the estimates depend on: the folds, and every field that shapes a sub-model's training.
  expected = json.loads(to_json({'folds': fold_names,
                                 'config': {k: v for k, v in config.to_dict().items() if k != 'interval'}}))
  recorded = _read_json(root / 'folds.json')
  if recorded == expected and (root / 'predictions.npz').is_file():
    with np.load(root / 'predictions.npz') as z:
      return {k: z[k] for k in z.files}, fs
  if recorded is not None and recorded.get('folds') != fold_names:
    shutil.rmtree(root)  # sub-models of other folds (interval.crossfit_folds changed): none can resume
  (root / 'predictions.npz').unlink(missing_ok=True)
  atomic_write_text(root / 'folds.json', to_json(expected) + '\n')
  model = experiment.build_model(config)
  predict_fn = jax.jit(experiment.make_predict(model, config))
  out = {}
  for k, fold in enumerate(fs):
    rest = tuple(i for i in data.split.train if i not in set(fold))
    sub = dataclasses.replace(data, split=pipeline.Split(rest, data.split.val, fold))
    print(f'cforce: calibration sub-model {k + 1}/{len(fs)}: trained on {len(rest)} of the {len(data.split.train)} '
          f'training sequences, estimating the other {len(fold)} (interval.calibration=crossfit)',
          file=sys.stderr, flush=True)
    sub_dir = root / f'fold{k}'
    training.train(config, sub_dir, data=sub, allow_changes=True)
    _, first = experiment.batches_of(sub, fold[:1], config)
    variables, _ = experiment.restore_variables(sub_dir, config, model, next(first), 'best')
    for i, p in zip(fold, experiment.predict_sequences(predict_fn, variables, sub, fold, config)):
      out[str(data.examples[i]['name'])] = np.asarray(p, np.float32)
  tmp = root / '.predictions.npz'
  np.savez(tmp, **out)
  os.replace(tmp, root / 'predictions.npz')
  return out, fs
