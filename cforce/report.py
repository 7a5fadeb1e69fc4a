"""The paper's comparison (Tables IV–V, Fig 8) over cross-validation folds, as library functions;
`tools/reproduce_table4.py` is the command that trains the runs and writes the page.

  fold_metrics(run_dir, folds)        each fold's test metrics.json (DIR/fold<k>/eval/)
  pooled_predictions(run_dir, folds)  every tested frame of every fold, one array per column
  table_iv(...), table_v(...)         markdown tables: mean ± std over folds / pooled box statistics
  paired_comparison(a, b)             is network a's error below b's? per fold and per sequence
  ordering_table(...)                 the paper's ordering MFN < concat < single modality, tested

Every sequence of a k-fold dataset is tested exactly once, so the pooled predictions of one network
cover the whole dataset, and two networks trained on the same folds can be compared sequence by
sequence (paired) as well as fold by fold.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
from typing import Mapping, Sequence

import numpy as np
from scipy import stats

from cforce import metrics as metrics_lib
from cforce.errors import ConfigError

BASELINES = ('median', 'ridge')
REFERENCES = ('oracle', 'noise_floor')  # present where the recordings had the simulator's ground truth
AXES = metrics_lib.AXES


def fold_metrics(run_dir: str | os.PathLike, folds: Sequence[int]) -> list[dict]:
  """The test-split metrics.json of DIR/fold<k>/eval for each k (written by cforce.evaluation).

  Raises ConfigError naming the file when one is missing or holds another split.
  """
  out = []
  for k in folds:
    path = pathlib.Path(run_dir) / f'fold{k}' / 'eval' / 'metrics.json'
    if not path.is_file():
      raise ConfigError(f'{path}: missing (train the fold first)')
    m = json.loads(path.read_text())
    if m.get('split') != 'test':
      raise ConfigError(f'{path}: holds the {m.get("split")!r} split, not the test split; evaluate again')
    out.append(m)
  return out


def pooled_predictions(run_dir: str | os.PathLike, folds: Sequence[int]) -> dict[str, np.ndarray]:
  """Every tested frame of the folds' predictions.csv: 'sequence' (N,) str, 'frame' (N,) int,
  't' (N,) s, 'target', 'pred' and one per baseline, each (N, 2) N."""
  cols: dict[str, list] = {'sequence': [], 'frame': [], 't': [], 'target': [], 'pred': [],
                           **{b: [] for b in BASELINES}}
  for k in folds:
    path = pathlib.Path(run_dir) / f'fold{k}' / 'eval' / 'predictions.csv'
    if not path.is_file():
      raise ConfigError(f'{path}: missing (train the fold first)')
    with open(path, newline='') as f:
      for r in csv.DictReader(f):
        cols['sequence'].append(r['sequence'])
        cols['frame'].append(int(r['frame']))
        cols['t'].append(float(r['t']))
        cols['target'].append((float(r['fx']), float(r['fz'])))
        cols['pred'].append((float(r['fx_pred']), float(r['fz_pred'])))
        for b in BASELINES:
          cols[b].append((float(r[f'fx_{b}']), float(r[f'fz_{b}'])))
  return {k: np.array(v) for k, v in cols.items()}


def sequence_mae(pooled: Mapping[str, np.ndarray], column: str = 'pred') -> dict[str, float]:
  """{sequence name: MAE over its frames and both axes, N} of one column of `pooled_predictions`."""
  err = np.abs(pooled[column] - pooled['target']).mean(axis=1)
  return {s: float(err[pooled['sequence'] == s].mean()) for s in np.unique(pooled['sequence'])}


def _mean_std(values: Sequence[float], scale: float = 1.0, digits: int = 4) -> str:
  v = np.asarray(values, np.float64) * scale
  std = v.std(ddof=1) if len(v) > 1 else 0.0
  return f'{v.mean():.{digits}f} ± {std:.{digits}f}'


def metric_columns(per_fold: Sequence[Mapping]) -> list[str]:
  """Table IV's cells of one network (or baseline) from its per-fold metrics: MAE, then MAE, MSE
  (10⁻⁴ N²) and RMSE of each axis, each mean ± std over the folds."""
  cells = [_mean_std([m['mae'] for m in per_fold])]
  for key, scale in (('mae', 1.0), ('mse', 1e4), ('rmse', 1.0)):
    for a in AXES:
      cells.append(_mean_std([m[a][key] for m in per_fold], scale))
  return cells


TABLE_IV_HEADER = ('| Run | Network | Fusion | Modality | MAE (N) | MAE X (N) | MAE Z (N) | MSE X (10⁻⁴ N²) | '
                   'MSE Z (10⁻⁴ N²) | RMSE X (N) | RMSE Z (N) | MAE / median | MAE / ridge |')


def table_iv(rows: Sequence[tuple[str, tuple[str, str, str], Sequence[Mapping]]]) -> str:
  """Table IV as markdown: `rows` of (name, (temporal, fusion, modality), per-fold test metrics).

  Each fold's metrics must hold 'baselines' (cforce.evaluation writes them); the median and ridge
  baselines of the first row's folds close the table. The ratios divide mean MAEs over the folds.
  """
  refs = tuple(b for b in REFERENCES if all(b in m['baselines'] for _, _, fm in rows for m in fm))
  columns = BASELINES + refs
  header = TABLE_IV_HEADER + ''.join(f' MAE / {b} |' for b in refs)
  lines = [header, '|' + '---|' * (13 + len(refs))]
  for name, (temporal, fusion, modality), per_fold in rows:
    mae = np.mean([m['mae'] for m in per_fold])
    ratios = [f'{mae / np.mean([m["baselines"][b]["mae"] for m in per_fold]):.2f}' for b in columns]
    lines.append(f'| {name} | {temporal} | {fusion} | {modality} | ' + ' | '.join(metric_columns(per_fold))
                 + f' | {" | ".join(ratios)} |')
  for b in columns:
    per_fold = [m['baselines'][b] for m in rows[0][2]]
    kind = 'baseline' if b in BASELINES else 'reference'
    what = 'training split' if b != 'noise_floor' else 'true force'
    lines.append(f'| {b} {kind} | - | - | {what} | ' + ' | '.join(metric_columns(per_fold)) +
                 ' | ' + ' | '.join('1.00' if b == o else '-' for o in columns) + ' |')
  return '\n'.join(lines) + '\n'


def table_v(abs_errors: Mapping[str, np.ndarray]) -> str:
  """Table V as markdown: box statistics (N) of each entry's |error| (both axes pooled)."""
  lines = ['| Network | Mean | Q1 | Median | Q3 | Min | Max | IQR |', '|' + '---|' * 8]
  for name, e in abs_errors.items():
    b = metrics_lib.box_stats(e)
    lines.append(f'| {name} | ' + ' | '.join(f'{b[k]:.4f}' for k in ('mean', 'q1', 'median', 'q3')) +
                 f' | {b["min"]:.5f} | {b["max"]:.4f} | {b["iqr"]:.4f} |')
  return '\n'.join(lines) + '\n'


def paired_comparison(fold_a: Sequence[float], fold_b: Sequence[float],
                      seq_a: Mapping[str, float], seq_b: Mapping[str, float]) -> dict:
  """Is a's MAE below b's? Over the folds (paired t-test) and over the sequences (Wilcoxon signed-rank).

  Args:
    fold_a, fold_b: test MAE per fold (same folds, same order), N.
    seq_a, seq_b: test MAE per sequence (`sequence_mae`), N; the same sequences.

  Returns:
    {'diff_mean', 'diff_std' (a − b over folds, N), 'folds_won' (folds where a < b), 'folds',
     'p_folds' (one-sided paired t-test, a < b), 'seqs_won', 'seqs', 'p_sequences' (one-sided
     Wilcoxon, a < b), 'p_sequences_reversed' (a > b), 'verdict': 'holds' | 'not shown' | 'reversed'}
    'holds' needs p_sequences < 0.05; 'reversed', p_sequences_reversed < 0.05.
  """
  a, b = np.asarray(fold_a, np.float64), np.asarray(fold_b, np.float64)
  d = a - b
  names = sorted(seq_a)
  if sorted(seq_b) != names:
    raise ValueError('the two networks were tested on different sequences')
  sa, sb = np.array([seq_a[n] for n in names]), np.array([seq_b[n] for n in names])
  p_folds = float(stats.ttest_rel(a, b, alternative='less').pvalue) if len(a) > 1 and d.std() > 0 else float('nan')
  if np.any(sa != sb):
    p_seq = float(stats.wilcoxon(sa, sb, alternative='less').pvalue)
    p_rev = float(stats.wilcoxon(sa, sb, alternative='greater').pvalue)
  else:
    p_seq = p_rev = 1.0
  verdict = 'holds' if p_seq < 0.05 else 'reversed' if p_rev < 0.05 else 'not shown'
  return {'diff_mean': float(d.mean()), 'diff_std': float(d.std(ddof=1)) if len(d) > 1 else 0.0,
          'folds_won': int((d < 0).sum()), 'folds': int(len(d)), 'p_folds': p_folds,
          'seqs_won': int((sa < sb).sum()), 'seqs': int(len(sa)), 'p_sequences': p_seq,
          'p_sequences_reversed': p_rev, 'verdict': verdict}


def paper_orderings(networks: Sequence[str]) -> list[tuple[str, str]]:
  """The pairs (a, b) of the paper's ordering "a's error < b's" among `networks`: MFN < concat, and
  concat < each single modality, within each temporal family."""
  pairs = []
  for family in ('lstm', 'gru', 'transformer'):
    concat = f'{family}_concat'
    if family == 'lstm' and {'lstm_mfn', concat} <= set(networks):
      pairs.append(('lstm_mfn', concat))
    for single in (f'{family}_shape', f'{family}_flow'):
      if {concat, single} <= set(networks):
        pairs.append((concat, single))
  return pairs


def ordering_table(comparisons: Sequence[tuple[str, str, Mapping]], claim: str = 'Paper: error of') -> str:
  """Markdown table of `paired_comparison` results: (a, b, result) rows; `claim` heads the a column."""
  lines = [f'| {claim} | < error of | a − b, mean ± std over folds (N) | folds a < b | '
           'p (folds, paired t) | sequences a < b | p (sequences, Wilcoxon) | on the simulator |',
           '|' + '---|' * 8]
  for a, b, r in comparisons:
    lines.append(f'| {a} | {b} | {r["diff_mean"]:+.4f} ± {r["diff_std"]:.4f} | {r["folds_won"]}/{r["folds"]} | '
                 f'{r["p_folds"]:.3f} | {r["seqs_won"]}/{r["seqs"]} | {r["p_sequences"]:.3g} | {r["verdict"]} |')
  return '\n'.join(lines) + '\n'
