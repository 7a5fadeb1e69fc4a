"""Evaluation of a trained run and comparison of runs, as library functions (`cforce.evaluate` is the
command): `evaluate(workdir, checkpoint=..., split=...)` and `compare(workdirs, out_dir)`.

Evaluating restores the checkpoint and the run's saved config (DIR/config.json), predicts every sequence
of the split and replaces DIR/eval/ (written in a temp folder, then renamed) with:

  metrics.json           MAE (N), MSE (N²), RMSE (N) overall and per axis (x, z); MAE as % of the
                         measured force range; box statistics of |error| (mean, q1, median, q3, min, max,
                         iqr — Table V); split, checkpoint step, network, sequence names; and
                         `baselines`: the same metrics of the median and ridge predictors fitted on the
                         run's training split (cforce.baselines), with `ratio` = network MAE / baseline
                         MAE — a network that has learned is well under 1 against both. On
                         simulated data with ground truth also the true-configuration `oracle`
                         and the sensor's `noise_floor` (cforce.baselines), the limits of what the
                         video allows
  predictions.csv        sequence,frame,t,fx,fz,fx_pred,fz_pred,fx_median,fz_median,fx_ridge,fz_ridge
                         [,fx_oracle,fz_oracle,fx_noise_floor,fz_noise_floor] (s, N) — one row per frame
  force_longest.png      predicted vs measured force over time, longest sequence of the split (Fig 6)
  force_shortest.png     the same for the shortest sequence (Fig 7)
  error_histogram.png    histogram and density of the signed error per axis (Fig 9)

Comparing reads each DIR/eval/, draws the |error| box plots side by side (Fig 8) into
<out>/boxplot.png, and prints (and writes to <out>/table.md) a Table-IV-style markdown table with the
Table-V box statistics.
"""

from __future__ import annotations

import csv
import json
import dataclasses
import os
import pathlib
import shutil
import sys
import tempfile
from typing import Sequence

import jax
import numpy as np

from cforce import baselines as baselines_lib
from cforce import calibration as calibration_lib
from cforce import checkpoint as ckpt_lib
from cforce import crossfit
from cforce import experiment
from cforce import metrics as metrics_lib
from cforce import plots
from cforce.data import recording
from cforce.errors import ConfigError
from cforce.io import atomic_write_text, to_json

# What an evaluation of the same checkpoint reports changes with this (2: the scaled interval's
# weights half-way to the constant band, interval.scale_fraction; 3: the 'neighbours' interval by
# default); a cross-validation row made by another is evaluated again (`cforce.training.train_folds`).
VERSION = 3
BASELINES = ('median', 'ridge')
OPTIONAL = ('ridge_links',)  # only where the prepared data hold the links reading
REFERENCES = ('oracle', 'noise_floor')  # only where the recordings have the simulator's ground truth
CSV_HEADER = ('sequence', 'frame', 't', 'fx', 'fz', 'fx_pred', 'fz_pred',
              *(f'f{a}_{b}' for b in BASELINES for a in 'xz'))
INTERVAL_COLUMNS = ('fx_lo', 'fx_hi', 'fz_lo', 'fz_hi')
# The calibration figure's nominal levels; the reported ones (calibration.LEVELS) are among them.
FIGURE_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)
_TEMPORAL = {'lstm': 'LSTMs', 'gru': 'GRUs', 'transformer': 'Transformer'}
_FUSION = {'none': '-', 'concat': 'Concatenation', 'mfn': 'Memory Fusion'}
_MODALITY = {('shape',): 'Shape', ('flow',): 'Optical Flow', ('shape', 'flow'): 'Shape+Optical Flow'}


def ground_truth(data: experiment.Data) -> list[dict[str, np.ndarray]] | None:
  """The simulator's ground truth of every sequence, from the recordings the dataset was prepared
  from: the noise-free force `force_true`, and what the oracles read (`baselines.oracle_kind`): the
  pseudo-rigid-body configuration `q` where the world has one, and the true centerline
  `centerline_mm` (x right, y up, mm) where it has one (cforce.data.rod), or built from the joint
  chain `joints_px` (cforce.data.sim). None when any sequence lacks the noise-free force."""
  raw = data.info.get('raw_dir')
  if not raw:
    return None
  out = []
  for e in data.examples:
    path = os.path.join(raw, e['name'])
    t = recording.read_truth(path, ('force_true',))
    if t is None or len(t['force_true']) != len(e['force']):
      return None
    for key in ('q', 'centerline_mm'):
      t.update(recording.read_truth(path, (key,)) or {})
    if 'centerline_mm' not in t:
      joints = recording.read_truth(path, ('joints_px',))
      if joints is not None:
        meta = json.loads((pathlib.Path(path) / recording.META).read_text())
        t['centerline_mm'] = baselines_lib.centerline_from_joints(joints['joints_px'], meta['mm_per_px'])
    out.append(t)
  return out


def baseline_predictions(data: experiment.Data, indices: Sequence[int],
                         target: experiment.Data | None = None) -> tuple[list[dict[str, np.ndarray]], str | None]:
  """{'median', 'ridge'} (T_i, 2) force of each sequence in `indices` of `target` (default: `data`),
  both fitted on the training split of `data`, the run's (cforce.baselines), and where the recordings
  of both have ground truth {'oracle', 'noise_floor'} too; and the oracle's kind (None without)."""
  target = data if target is None else target
  fitted = baselines_lib.Baselines.fit([data.examples[i] for i in data.split.train])
  preds = [fitted.predict(target.examples[i]) for i in indices]
  truth = ground_truth(data)
  target_truth = truth if target is data else ground_truth(target)
  kind = None
  if truth is not None and target_truth is not None:
    kind = baselines_lib.oracle_kind([truth[i] for i in data.split.train] + [target_truth[i] for i in indices])
    for p, i in zip(preds, indices):
      p['noise_floor'] = np.asarray(target_truth[i]['force_true'], np.float64)
    if kind is not None:
      oracle = baselines_lib.Oracle.fit([data.examples[i] for i in data.split.train],
                                        [truth[i] for i in data.split.train], kind)
      for p, i in zip(preds, indices):
        p['oracle'] = oracle.predict(target.examples[i], target_truth[i])
  return preds, kind


def calibrate(workdir: str | os.PathLike, data: experiment.Data, config, predict_fn, variables, step: int,
              checkpoint: str | int) -> dict:
  """The run's calibration (`cforce.calibration`, saved as RUN/calibration.json): the interval
  model (None when `interval.method` is 'off'), the out-of-distribution model from the training and
  validation frames, and the training frames' size. What the interval is calibrated on is
  `calibration_set`'s."""
  cal = calibration_set(workdir, data, config, predict_fn, variables)
  intervals = None
  if cal.preds is not None:
    levels = sorted({*FIGURE_LEVELS, *calibration_lib.LEVELS, float(config.interval.level)})
    intervals = calibration_lib.fit_intervals(cal.preds, [data.examples[i]['force'] for i in cal.indices], cal.oods,
                                              method=config.interval.method, levels=levels,
                                              scale_fraction=float(config.interval.scale_fraction))
  return {'intervals': intervals, 'level': float(config.interval.level), 'checkpoint_step': int(step),
          'checkpoint': str(checkpoint), 'calibration': cal.source,
          'calibration_sequences': [str(data.examples[i]['name']) for i in cal.indices], 'ood': cal.ood,
          'frame_sizes': data.info.get('frame_sizes'), 'note': cal.note}


@dataclasses.dataclass(frozen=True)
class CalibrationSet:
  """What a run's interval is calibrated on: example indices, their (T_i, 2) estimates (N) by a
  network that never trained on them and (T_i,) out-of-distribution scores (None for both when
  there is no interval), the run's OOD model, the set's name ('validation' or 'crossfit') and a note."""
  indices: list[int]
  preds: list[np.ndarray] | None
  oods: list[np.ndarray] | None
  ood: dict
  source: str
  note: str


def calibration_set(workdir: str | os.PathLike, data: experiment.Data, config, predict_fn, variables) -> CalibrationSet:
  """The calibration sequences that `interval.calibration` names: 'validation', the run's estimates
  of its validation sequences (by `predict_fn` with `variables`); 'crossfit', every training
  sequence's out-of-fold estimate (`cforce.crossfit`, which trains the sub-models on first use), each
  with its out-of-distribution score under the model of the sequences its sub-model trained on.
  With fewer than 2 training sequences crossfit falls back to the validation sequences, and says so."""
  val, train = list(data.split.val), list(data.split.train)
  source, note = config.interval.calibration, ''
  features = {i: calibration_lib.ood_features(data.examples[i]) for i in train + val}
  ood = calibration_lib.fit_ood([features[i] for i in train], [features[i] for i in val])
  cal_idx, preds, oods = val, None, None
  if config.interval.method == 'off':
    note = 'interval.method is off: no intervals'
  elif source == 'crossfit':
    out_of_fold, folds = crossfit.out_of_fold(config, workdir, data)
    if folds:
      cal_idx = [i for f in folds for i in f]
      preds = [out_of_fold[str(data.examples[i]['name'])] for i in cal_idx]
      position = {i: j for j, i in enumerate(train)}
      oods = calibration_lib.held_out_scores([features[i] for i in train], [[position[i] for i in f] for f in folds])
    else:
      source, note = 'validation', 'interval.calibration=crossfit needs 2 training sequences: calibrated on validation'
      print(f'cforce: {note}', file=sys.stderr)
  if config.interval.method != 'off' and source == 'validation':
    if val:
      preds = experiment.predict_sequences(predict_fn, variables, data, val, config)
      oods = [calibration_lib.ood_score(ood, features[i]) for i in val]
    else:
      note = 'no validation sequences to calibrate an interval on (data.val_fraction): no intervals'
  return CalibrationSet(cal_idx, preds, oods, ood, source, note)


def evaluate(workdir: str | os.PathLike, *, checkpoint: str | int = 'best', split: str = 'test',
             data: experiment.Data | None = None, on: str | os.PathLike | None = None,
             out: str | os.PathLike | None = None) -> dict:
  """Evaluates a run on one split, or on recordings it never saw, and writes DIR/eval/ (see module doc).

  Args:
    workdir: the run directory of `cforce.train`.
    checkpoint: 'best', 'latest' or a step number.
    split: 'test', 'val' or 'train' (of the run's own split); ignored with `on`.
    data: the run's data when the caller already has it loaded (train does).
    on: a folder of recordings to evaluate on instead, every sequence of it (another rig's, another
      session's), prepared as the run's data were (`experiment.external_data`); the baselines are
      still fitted on the run's training split, the interval still calibrated on its validation
      split: this is how the run, as trained, does there. split is then 'external'.
    out: the output folder; default DIR/eval, or DIR/eval-<name of `on`> with `on`.

  Returns:
    The metrics dict written to metrics.json (with 'files': the written paths).
  """
  workdir = pathlib.Path(workdir)
  config = ckpt_lib.load_config(workdir)
  data = data or experiment.load_data(config)
  target = data
  if on is not None:
    target = experiment.external_data(config, on, params=data.info.get('params'))
    split = 'external'
  indices = list(target.split.get('test' if on is not None else split))
  if not indices:
    raise ConfigError(f'{workdir}: the {split} split of this run is empty')
  model = experiment.build_model(config)
  _, first = experiment.batches_of(target, indices[:1], config)
  variables, step = experiment.restore_variables(workdir, config, model, next(first), checkpoint)
  predict_fn = jax.jit(experiment.make_predict(model, config))
  preds = experiment.predict_sequences(predict_fn, variables, target, indices, config)
  forces = [target.examples[i]['force'] for i in indices]
  result = metrics_lib.error_metrics(np.concatenate(preds), np.concatenate(forces))
  names = [target.examples[i]['name'] for i in indices]
  result.update(split=split, checkpoint=str(checkpoint), step=int(step), network=config.model.name,
                sequences=names)
  if on is not None:
    result['data'] = str(pathlib.Path(on).absolute())
  base_preds, kind = baseline_predictions(data, indices, target)
  columns = [b for b in BASELINES + OPTIONAL + REFERENCES if b in base_preds[0]]
  if kind is not None:
    result['oracle_kind'] = kind
  result['baselines'] = {}
  for b in columns:
    m = metrics_lib.error_metrics(np.concatenate([p[b] for p in base_preds]), np.concatenate(forces))
    result['baselines'][b] = {k: m[k] for k in ('mae', 'mse', 'rmse', 'mae_pct_range', 'x', 'z')}
  result['ratio'] = {b: result['mae'] / result['baselines'][b]['mae'] for b in columns}
  cal = calibrate(workdir, data, config, predict_fn, variables, step, checkpoint)
  intervals = cal['intervals']
  level = cal['level']
  ood = [calibration_lib.ood_score(cal['ood'], calibration_lib.ood_features(target.examples[i])) for i in indices]
  bands = [calibration_lib.interval(intervals, p, d, level) for p, d in zip(preds, ood)] if intervals else None
  result['ood'] = {'threshold': cal['ood']['threshold'],
                   'flagged_fraction': float(np.mean(np.concatenate(ood) > cal['ood']['threshold']))}
  if intervals:
    result['interval'] = {
        'method': intervals['method'], 'level': level, 'calibration': cal['calibration'],
        'calibration_sequences': cal['calibration_sequences'],
        'in_sample': split == 'val',  # calibrated on the very frames it is measured on
        'coverage': calibration_lib.coverage(intervals, np.concatenate(preds), np.concatenate(forces),
                                             np.concatenate(ood), sorted({*calibration_lib.LEVELS, level}))}

  final = pathlib.Path(out) if out else workdir / ('eval' if on is None else f'eval-{pathlib.Path(on).name}')
  final.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix='.eval-', dir=final.parent))
  tmp.chmod(0o755)
  try:
    with open(tmp / 'predictions.csv', 'w', newline='') as f:
      w = csv.writer(f)
      w.writerow(CSV_HEADER + tuple(f'f{a}_{b}' for b in columns[len(BASELINES):] for a in 'xz') +
                 (INTERVAL_COLUMNS if bands else ()) + ('ood',))
      for k, (i, p, bp) in enumerate(zip(indices, preds, base_preds)):
        e = target.examples[i]
        for t in range(len(p)):
          values = [e['force'][t, 0], e['force'][t, 1], p[t, 0], p[t, 1],
                    *(bp[b][t, a] for b in columns for a in (0, 1))]
          if bands:
            lo, hi = bands[k]
            values += [lo[t, 0], hi[t, 0], lo[t, 1], hi[t, 1]]
          w.writerow([e['name'], t, f'{float(e["frame_times"][t]):.6f}',
                      *(f'{float(v):.9g}' for v in values), f'{float(ood[k][t]):.4f}'])
    lengths = [len(p) for p in preds]
    figures = []
    for tag, k in (('longest', int(np.argmax(lengths))), ('shortest', int(np.argmin(lengths)))):
      e = target.examples[indices[k]]
      plots.force_over_time(tmp / f'force_{tag}.png', np.asarray(e['frame_times']), e['force'], preds[k],
                            f'{config.model.name}: {tag} {split} sequence {e["name"]} ({lengths[k]} frames)',
                            baselines={b: base_preds[k][b] for b in BASELINES + REFERENCES[:1] if b in base_preds[k]},
                            band=(bands[k], level) if bands else None)
      figures.append(final / f'force_{tag}.png')
    if intervals:
      grid = calibration_lib.coverage(intervals, np.concatenate(preds), np.concatenate(forces),
                                      np.concatenate(ood), FIGURE_LEVELS)
      plots.calibration(tmp / 'calibration.png', FIGURE_LEVELS,
                        {a: [grid[a][str(float(lv))]['coverage'] for lv in FIGURE_LEVELS] for a in 'xz'},
                        f'{config.model.name}: {intervals["method"]} intervals on {split} '
                        f'({len(cal["calibration_sequences"])} calibration sequences)')
      figures.append(final / 'calibration.png')
    plots.error_histogram(tmp / 'error_histogram.png', np.concatenate(preds) - np.concatenate(forces))
    figures.append(final / 'error_histogram.png')
    result['files'] = {'metrics': str(final / 'metrics.json'),
                       'predictions': str(final / 'predictions.csv'),
                       'figures': [str(p) for p in figures]}
    (tmp / 'metrics.json').write_text(to_json(result, indent=2) + '\n')
    if final.exists():
      shutil.rmtree(final)
    os.replace(tmp, final)
    calibration_lib.save(workdir, cal)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return result


def read_predictions(path: str | os.PathLike, column: str = 'pred') -> tuple[np.ndarray, np.ndarray]:
  """(pred, target), each (N, 2) float64 N, from an eval predictions.csv; `column` 'pred' (the network)
  or a baseline's name."""
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  if not rows:
    raise ConfigError(f'{path}: no predictions')
  if f'fx_{column}' not in rows[0]:
    raise ConfigError(f'{path}: no fx_{column} column (written by an older cforce.evaluate; evaluate again)')
  pred = np.array([[float(r[f'fx_{column}']), float(r[f'fz_{column}'])] for r in rows])
  target = np.array([[float(r['fx']), float(r['fz'])] for r in rows])
  return pred, target


def _has_column(path: str | os.PathLike, column: str) -> bool:
  with open(path, newline='') as f:
    return f'fx_{column}' in next(csv.reader(f), [])


def row_labels(config) -> tuple[str, str, str]:
  """(network, fusion, modality) as Table IV names them."""
  m = config.model
  return (_TEMPORAL.get(m.temporal, m.temporal), _FUSION.get(m.fusion, m.fusion),
          _MODALITY.get(tuple(m.modalities), '+'.join(m.modalities)))


def _table_row(label: str, labels: tuple[str, str, str], m: dict, ratios: str) -> str:
  b = m['abs_error']
  net, fusion, modality = labels
  return (f'| {label} | {net} | {fusion} | {modality} | {m["mae"]:.4f} | {m["mse"]:.4f} | '
          f'{m["rmse"]:.4f} | {ratios} | {b["mean"]:.4f} | {b["q1"]:.4f} | {b["median"]:.4f} | '
          f'{b["q3"]:.4f} | {b["min"]:.5f} | {b["max"]:.4f} | {b["iqr"]:.4f} |')


def compare(workdirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike) -> str:
  """Fig 8 box plot and a Table IV/V markdown table of several evaluated runs; returns the table.

  The median and ridge baselines (fitted on each run's training split) are rows of their own, and
  every network row gives its MAE as a multiple of both, and, where every run has one, its
  interval's coverage and mean width per axis. Runs evaluated on the same frames share one
  pair of baseline rows; otherwise each run's baselines are listed under its name.
  """
  out_dir = pathlib.Path(out_dir)
  abs_errors, net_rows, base_rows = {}, [], {}
  runs = []
  for d in workdirs:
    d = pathlib.Path(d)
    path = d / 'eval' / 'predictions.csv'
    if not path.is_file():
      raise ConfigError(f'{path}: missing — run python -m cforce.evaluate --workdir {d} first')
    config = ckpt_lib.load_config(d)
    pred, target = read_predictions(path)
    base = {b: read_predictions(path, b)[0] for b in BASELINES + OPTIONAL + REFERENCES if _has_column(path, b)}
    if _has_column(path, 'lo'):
      base['lo'], base['hi'] = read_predictions(path, 'lo')[0], read_predictions(path, 'hi')[0]
    runs.append((d, config, pred, target, base))
  refs = [b for b in OPTIONAL + REFERENCES if all(b in r[4] for r in runs)]
  bands = all('lo' in r[4] for r in runs)
  header = ('| Run | Network | Fusion | Modality | MAE (N) | MSE (N²) | RMSE (N) | ' +
            ''.join(f'MAE / {b} | ' for b in BASELINES + tuple(refs)) +
            'Mean (N) | Q1 (N) | Median (N) | Q3 (N) | Min (N) | Max (N) | IQR (N) |' +
            (' interval covers X / Z | interval width X / Z (N) |' if bands else ''))
  shared = all(r[3].shape == runs[0][3].shape and np.array_equal(r[3], runs[0][3]) and
               all(np.allclose(r[4][b], runs[0][4][b]) for b in BASELINES) for r in runs)
  for d, config, pred, target, base in runs:
    label = d.name
    while label in abs_errors:
      label += "'"
    m = metrics_lib.error_metrics(pred, target)
    base_m = {b: metrics_lib.error_metrics(base[b], target) for b in BASELINES + tuple(refs)}
    ratios = ' | '.join(f'{m["mae"] / base_m[b]["mae"]:.2f}×' for b in BASELINES + tuple(refs))
    abs_errors[label] = np.abs(pred - target).ravel()
    row = _table_row(label, row_labels(config), m, ratios)
    if bands:
      covers = np.mean((base['lo'] <= target) & (target <= base['hi']), axis=0)
      width = np.mean(base['hi'] - base['lo'], axis=0)
      row += f' {100 * covers[0]:.1f} % / {100 * covers[1]:.1f} % | {width[0]:.4f} / {width[1]:.4f} |'
    net_rows.append(row)
    for b in BASELINES + tuple(refs):
      kind = 'baseline' if b in BASELINES + OPTIONAL else 'reference'
      name = f'{b} {kind}' if shared else f'{label}: {b} {kind}'
      if name not in base_rows:
        base_rows[name] = _table_row(name, ('-', '-', 'train split'), base_m[b],
                                     ' | '.join('-' for _ in BASELINES + tuple(refs))) + (' - | - |' if bands else '')
        abs_errors[name] = np.abs(base[b] - target).ravel()
  plots.error_boxplot(out_dir / 'boxplot.png', abs_errors)
  table = '\n'.join([header, '|' + '---|' * (14 + len(refs) + 2 * bands), *net_rows, *base_rows.values()]) + '\n'
  atomic_write_text(out_dir / 'table.md', table)
  return table

