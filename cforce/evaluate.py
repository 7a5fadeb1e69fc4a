"""Evaluation of a trained run: `python -m cforce.evaluate --workdir DIR [--checkpoint best|latest|STEP]
[--split test|val|train]`, and comparison of runs: `python -m cforce.evaluate --compare DIR1 DIR2 ...`.

Evaluating restores the checkpoint and the run's saved config (DIR/config.json), predicts every sequence
of the split and replaces DIR/eval/ (written in a temp folder, then renamed) with:

  metrics.json           MAE (N), MSE (N²), RMSE (N) overall and per axis (x, z); MAE as % of the
                         measured force range; box statistics of |error| (mean, q1, median, q3, min, max,
                         iqr — Table V); split, checkpoint step, network, sequence names
  predictions.csv        sequence,frame,t,fx,fz,fx_pred,fz_pred  (s, N) — one row per frame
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
import os
import pathlib
import shutil
import sys
import tempfile
from typing import Sequence

import jax
import numpy as np

from cforce import checkpoint as ckpt_lib
from cforce import metrics as metrics_lib
from cforce import plots
from cforce import train as train_lib
from cforce.errors import ConfigError, cli_main, print_help_if_asked
from cforce.io import atomic_write_text

CSV_HEADER = ('sequence', 'frame', 't', 'fx', 'fz', 'fx_pred', 'fz_pred')
_TEMPORAL = {'lstm': 'LSTMs', 'gru': 'GRUs', 'transformer': 'Transformer'}
_FUSION = {'none': '-', 'concat': 'Concatenation', 'mfn': 'Memory Fusion'}
_MODALITY = {('shape',): 'Shape', ('flow',): 'Optical Flow', ('shape', 'flow'): 'Shape+Optical Flow'}


def restore_variables(workdir: str | os.PathLike, config, model, batch,
                      checkpoint: str | int = 'best') -> tuple[dict, int]:
  """The model variables of a run's checkpoint, checked against the model's parameter tree."""
  ckpts = ckpt_lib.Checkpoints(workdir, keep=config.train.keep_checkpoints)
  try:
    raw, step = ckpts.restore_raw(checkpoint)
  finally:
    ckpts.close()
  expected = jax.eval_shape(
      lambda: model.init({'params': jax.random.PRNGKey(0), 'dropout': jax.random.PRNGKey(1)},
                         train_lib.model_inputs(batch, config.model), batch['mask'], train=False))
  ckpt_lib.check_same_tree(raw['params'], expected['params'], f'{workdir}/checkpoints ({checkpoint})')
  return {'params': raw['params'], **raw.get('model_state', {})}, step


def evaluate(workdir: str | os.PathLike, *, checkpoint: str | int = 'best', split: str = 'test',
             data: train_lib.Data | None = None) -> dict:
  """Evaluates a run on one split and writes DIR/eval/ (see module doc).

  Args:
    workdir: the run directory of `cforce.train`.
    checkpoint: 'best', 'latest' or a step number.
    split: 'test', 'val' or 'train' (of the run's own split).
    data: the run's data when the caller already has it loaded (train does).

  Returns:
    The metrics dict written to metrics.json (with 'files': the written paths).
  """
  workdir = pathlib.Path(workdir)
  config = ckpt_lib.load_config(workdir)
  data = data or train_lib.load_data(config)
  indices = list(data.split.get(split))
  if not indices:
    raise ConfigError(f'{workdir}: the {split} split of this run is empty')
  model = train_lib.build_model(config)
  _, first = train_lib.batches_of(data, indices[:1], config)
  variables, step = restore_variables(workdir, config, model, next(first), checkpoint)
  predict_fn = jax.jit(train_lib.make_predict(model, config))
  preds = train_lib.predict_sequences(predict_fn, variables, data, indices, config)
  target = [data.examples[i]['force'] for i in indices]
  result = metrics_lib.error_metrics(np.concatenate(preds), np.concatenate(target))
  names = [data.examples[i]['name'] for i in indices]
  result.update(split=split, checkpoint=str(checkpoint), step=int(step), network=config.model.name,
                sequences=names)

  final = workdir / 'eval'
  tmp = pathlib.Path(tempfile.mkdtemp(prefix='.eval-', dir=workdir))
  tmp.chmod(0o755)
  try:
    with open(tmp / 'predictions.csv', 'w', newline='') as f:
      w = csv.writer(f)
      w.writerow(CSV_HEADER)
      for i, p in zip(indices, preds):
        e = data.examples[i]
        for t in range(len(p)):
          w.writerow([e['name'], t, f'{float(e["frame_times"][t]):.6f}',
                      f'{float(e["force"][t, 0]):.9g}', f'{float(e["force"][t, 1]):.9g}',
                      f'{float(p[t, 0]):.9g}', f'{float(p[t, 1]):.9g}'])
    lengths = [len(p) for p in preds]
    figures = []
    for tag, k in (('longest', int(np.argmax(lengths))), ('shortest', int(np.argmin(lengths)))):
      e = data.examples[indices[k]]
      plots.force_over_time(tmp / f'force_{tag}.png', np.asarray(e['frame_times']), e['force'], preds[k],
                            f'{config.model.name}: {tag} {split} sequence {e["name"]} ({lengths[k]} frames)')
      figures.append(final / f'force_{tag}.png')
    plots.error_histogram(tmp / 'error_histogram.png', np.concatenate(preds) - np.concatenate(target))
    figures.append(final / 'error_histogram.png')
    result['files'] = {'metrics': str(final / 'metrics.json'),
                       'predictions': str(final / 'predictions.csv'),
                       'figures': [str(p) for p in figures]}
    (tmp / 'metrics.json').write_text(json.dumps(result, indent=2) + '\n')
    if final.exists():
      shutil.rmtree(final)
    os.replace(tmp, final)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return result


def read_predictions(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
  """(pred, target), each (N, 2) float64 N, from an eval predictions.csv."""
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  if not rows:
    raise ConfigError(f'{path}: no predictions')
  pred = np.array([[float(r['fx_pred']), float(r['fz_pred'])] for r in rows])
  target = np.array([[float(r['fx']), float(r['fz'])] for r in rows])
  return pred, target


def row_labels(config) -> tuple[str, str, str]:
  """(network, fusion, modality) as Table IV names them."""
  m = config.model
  return (_TEMPORAL.get(m.temporal, m.temporal), _FUSION.get(m.fusion, m.fusion),
          _MODALITY.get(tuple(m.modalities), '+'.join(m.modalities)))


def compare(workdirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike) -> str:
  """Fig 8 box plot and a Table IV/V markdown table of several evaluated runs; returns the table."""
  out_dir = pathlib.Path(out_dir)
  abs_errors, lines = {}, []
  lines.append('| Run | Network | Fusion | Modality | MAE (N) | MSE (N²) | RMSE (N) | '
               'Mean (N) | Q1 (N) | Median (N) | Q3 (N) | Min (N) | Max (N) | IQR (N) |')
  lines.append('|' + '---|' * 14)
  for d in workdirs:
    d = pathlib.Path(d)
    path = d / 'eval' / 'predictions.csv'
    if not path.is_file():
      raise ConfigError(f'{path}: missing — run python -m cforce.evaluate --workdir {d} first')
    config = ckpt_lib.load_config(d)
    pred, target = read_predictions(path)
    m = metrics_lib.error_metrics(pred, target)
    label = d.name
    while label in abs_errors:
      label += "'"
    abs_errors[label] = np.abs(pred - target).ravel()
    b = m['abs_error']
    net, fusion, modality = row_labels(config)
    lines.append(f'| {label} | {net} | {fusion} | {modality} | {m["mae"]:.4f} | {m["mse"]:.4f} | '
                 f'{m["rmse"]:.4f} | {b["mean"]:.4f} | {b["q1"]:.4f} | {b["median"]:.4f} | '
                 f'{b["q3"]:.4f} | {b["min"]:.5f} | {b["max"]:.4f} | {b["iqr"]:.4f} |')
  plots.error_boxplot(out_dir / 'boxplot.png', abs_errors)
  table = '\n'.join(lines) + '\n'
  atomic_write_text(out_dir / 'table.md', table)
  return table


def _define_flags():
  from absl import flags  # pylint: disable=g-import-not-at-top
  fv = flags.FlagValues()
  flags.DEFINE_string('workdir', None, 'run directory of cforce.train', flag_values=fv)
  flags.DEFINE_string('checkpoint', 'best', "'best', 'latest' or a step number", flag_values=fv)
  flags.DEFINE_enum('split', 'test', ['test', 'val', 'train'], 'which split to evaluate', flag_values=fv)
  flags.DEFINE_boolean('compare', False, 'compare the evaluated run directories given as arguments',
                       flag_values=fv)
  flags.DEFINE_string('out', None, 'output folder of --compare (default: <parent of DIR1>/compare)',
                      flag_values=fv)
  return fv


@cli_main
def main(argv: Sequence[str] | None = None) -> int:
  from absl import flags  # pylint: disable=g-import-not-at-top
  argv = list(sys.argv if argv is None else argv)
  fv = _define_flags()
  print_help_if_asked(argv, fv, 'python -m cforce.evaluate --workdir DIR [--checkpoint best|latest|STEP] '
                      '[--split test|val|train]\n       python -m cforce.evaluate --compare DIR1 DIR2 ... [--out DIR]')
  try:
    rest = fv(argv)[1:]
  except flags.Error as e:
    raise ConfigError(str(e).splitlines()[0]) from None
  if fv.compare:
    if not rest:
      raise ConfigError('--compare: name the run directories to compare')
    out = fv.out or str(pathlib.Path(rest[0]).absolute().parent / 'compare')
    print(compare(rest, out), end='')
    print(f'box plot: {pathlib.Path(out) / "boxplot.png"}')
    return 0
  if rest:
    raise ConfigError(f'unexpected argument {rest[0]!r} (did you mean --compare?)')
  if not fv.workdir:
    raise ConfigError('--workdir: required (a run directory of cforce.train)')
  train_lib.enable_compilation_cache()
  m = evaluate(fv.workdir, checkpoint=fv.checkpoint, split=fv.split)
  print(f'{m["network"]} step {m["step"]} on {m["split"]} ({len(m["sequences"])} sequences, '
        f'{m["num_frames"]} frames): MAE {m["mae"]:.4f} N  MSE {m["mse"]:.6f} N²  RMSE {m["rmse"]:.4f} N')
  for axis in ('x', 'z'):
    a = m[axis]
    print(f'  {axis.upper()}: MAE {a["mae"]:.4f} N  MSE {a["mse"]:.6f} N²  RMSE {a["rmse"]:.4f} N  '
          f'MAE {a["mae_pct_range"]:.2f} % of range')
  print(f'metrics: {m["files"]["metrics"]}')
  print(f'figures: {", ".join(m["files"]["figures"])}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
