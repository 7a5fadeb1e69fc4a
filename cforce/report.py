"""The paper's comparison (Tables IV–V, Fig 8) over cross-validation folds, as library functions;
`tools/reproduce_table4.py` is the command that trains the runs and writes the page.

  fold_metrics(run_dir, folds)        each fold's test metrics.json (DIR/fold<k>/eval/)
  pooled_predictions(run_dir, folds)  every tested frame of every fold, one array per column
  table_iv(...), table_v(...)         markdown tables: mean ± std over folds / pooled box statistics
  paired_comparison(a, b)             is network a's error below b's? per fold and per sequence
  ordering_table(...)                 the paper's ordering MFN < concat < single modality, tested
  write_page(args, ...)               docs/results.md and its figures, from those runs

Every sequence of a k-fold dataset is tested exactly once, so the pooled predictions of one network
cover the whole dataset, and two networks trained on the same folds can be compared sequence by
sequence (paired) as well as fold by fold.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import pathlib
import platform
from typing import Mapping, Sequence

import jax
import numpy as np
from scipy import stats

from cforce import evaluation
from cforce import metrics as metrics_lib
from cforce import plots
from cforce.io import atomic_write_text, to_json
from cforce.errors import ConfigError

BASELINES = ('median', 'ridge')
OPTIONAL = ('ridge_links',)  # present where the prepared data held the links reading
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
  't' (N,) s, 'target', 'pred', one per baseline and, where every fold has an interval, 'lo' and
  'hi', each (N, 2) N."""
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
        if 'fx_lo' in r:
          for k in ('lo', 'hi'):
            cols.setdefault(k, []).append((float(r[f'fx_{k}']), float(r[f'fz_{k}'])))
  out = {k: np.array(v) for k, v in cols.items()}
  if 'lo' in out and len(out['lo']) != len(out['pred']):  # some folds without an interval: none
    del out['lo'], out['hi']
  return out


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
  refs = tuple(b for b in OPTIONAL + REFERENCES if all(b in m['baselines'] for _, _, fm in rows for m in fm))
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
    kind = 'baseline' if b in BASELINES + OPTIONAL else 'reference'
    what = 'training split' if b != 'noise_floor' else 'true force'
    lines.append(f'| {b} {kind} | - | - | {what} | ' + ' | '.join(metric_columns(per_fold)) +
                 ' | ' + ' | '.join('1.00' if b == o else '-' for o in columns) + ' |')
  return '\n'.join(lines) + '\n'


def calibration_table(rows: Sequence[tuple[str, Sequence[Mapping]]]) -> str:
  """The intervals of each network as markdown: `rows` of (name, per-fold test metrics with
  'interval'). Per axis, the empirical coverage of the nominal 50/80/90/95 % intervals (mean over
  folds), and at 90 % the mean width, width / MAE and width / the narrowest constant band that covers
  as many frames (< 1: the interval adapts); the fraction of frames flagged out of distribution."""
  lines = ['| Network | axis | cover 50 % | cover 80 % | cover 90 % | cover 95 % | width 90 % (N) | width / MAE | '
           'width / constant band | flagged |', '|' + '---|' * 10]
  for name, per_fold in rows:
    folds = [m for m in per_fold if m.get('interval')]
    if not folds:
      continue
    for a in AXES:
      cov = lambda lv: np.mean([m['interval']['coverage'][a][str(lv)]['coverage'] for m in folds])
      at90 = [m['interval']['coverage'][a]['0.9'] for m in folds]
      lines.append(
          f'| {name} | {a.upper()} | ' + ' | '.join(f'{100 * cov(lv):.1f} %' for lv in (0.5, 0.8, 0.9, 0.95)) +
          f' | {np.mean([c["mean_width"] for c in at90]):.4f} | '
          f'{np.mean([c["width_over_mae"] for c in at90]):.1f} | '
          f'{np.mean([c["mean_width"] / c["constant_width"] for c in at90 if c["constant_width"] > 0]):.2f} | '
          f'{100 * np.mean([m["ood"]["flagged_fraction"] for m in folds]):.1f} % |')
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

# --------------------------------------------------------------------------------------------------
# The results page (docs/results.md), assembled from the runs of tools/reproduce_table4.py.

PAPER_MFN_PCT_RANGE = 2.84  # Table IV: lstm_mfn's MAE as % of the force range
PAPER_MAE = {'lstm_mfn': 0.0125, 'lstm_concat': 0.0251, 'lstm_shape': 0.0280, 'lstm_flow': 0.0424}


def write_page(args, command: str, configs: dict, results: dict, curve: dict | None, paper: dict | None,
               wall_total: float, backbones: list[dict] | None = None) -> pathlib.Path:
  """Writes <args.out>/results.md and its figures from the folds' results and returns the page's path.

  args: the settings of the run (tools/reproduce_table4.py's flags): out, folds, seed, config,
  tuned_seeds, pretrained, num_sequences, curve_folds, curve_sequences, workdir.
  """
  out = args.out
  figs = out / 'figures'
  figs.mkdir(parents=True, exist_ok=True)
  folds = list(range(args.folds))
  nets = list(results)
  pooled = {n: results[n]['pooled'] for n in nets}
  first = pooled[nets[0]]
  mean_mae = {n: float(np.mean([m['mae'] for m in results[n]['folds']])) for n in nets}
  best = min(nets, key=mean_mae.get)
  base_mae = {b: float(np.mean([m['baselines'][b]['mae'] for m in results[nets[0]]['folds']]))
              for b in BASELINES + REFERENCES if all(b in m['baselines'] for m in results[nets[0]]['folds'])}

  intervals = [m['interval'] for n in nets for m in results[n]['folds'] if m.get('interval')]
  level = intervals[0]['level'] if intervals else 0.9
  abs_errors = {n: np.abs(pooled[n]['pred'] - pooled[n]['target']).ravel() for n in nets}
  for b in BASELINES:
    abs_errors[f'{b} baseline'] = np.abs(first[b] - first['target']).ravel()
  plots.error_boxplot(figs / 'boxplot.png', abs_errors)
  p = pooled[best]
  lengths = {s: int((p['sequence'] == s).sum()) for s in np.unique(p['sequence'])}
  shown = {}
  for tag, seq in (('longest', max(lengths, key=lengths.get)), ('shortest', min(lengths, key=lengths.get))):
    sel = p['sequence'] == seq
    order = np.argsort(p['frame'][sel])
    plots.force_over_time(figs / f'force_{tag}.png', p['t'][sel][order], p['target'][sel][order],
                          p['pred'][sel][order], f'{best}: {tag} sequence {seq} ({lengths[seq]} frames)',
                          baselines={b: p[b][sel][order] for b in BASELINES},
                          band=((p['lo'][sel][order], p['hi'][sel][order]), level) if 'lo' in p else None)
    shown[tag] = (seq, lengths[seq])

  seq_mae = {n: sequence_mae(pooled[n]) for n in nets}
  comparisons = [(a, b, paired_comparison([m['mae'] for m in results[a]['folds']],
                                                 [m['mae'] for m in results[b]['folds']], seq_mae[a], seq_mae[b]))
                 for a, b in paper_orderings(nets)]
  rows = [(n, evaluation.row_labels(configs[n]), results[n]['folds']) for n in nets]
  c0 = configs[best]
  d, m = c0.data, c0.model
  num_frames = len(first['target'])
  lines = [
      '# cforce on the simulator: the paper\'s Table IV, reproduced',
      '',
      f'Written by `tools/reproduce_table4.py` on {datetime.date.today().isoformat()}; every number below '
      'comes from the runs of that command on the machine named at the end. The command:',
      '',
      f'    {command}',
      '',
      '## Setup',
      '',
      f'- **Data**: {args.num_sequences} sequences of the simulator\'s `{d.sim_preset}` preset, seed {args.seed} '
      f'({num_frames} frames in all, 10 Hz), prepared at {d.image_size} px with {d.flow_stack} stacked TV-L1 '
      f'flow fields computed at {d.flow_scale:g}× the 640×480 frame resolution. The configs were developed '
      + (f'on seeds {", ".join(map(str, args.tuned_seeds))}; seed {args.seed} was not used to choose anything.'
         if args.seed not in args.tuned_seeds else
         f'on seeds {", ".join(map(str, args.tuned_seeds))}, this one among them: not a held-out result.'),
      f'- **Protocol**: sequence-grouped {args.folds}-fold cross-validation (folds stratified on length and '
      f'force; each sequence is tested exactly once, on a network that never saw it); '
      f'{d.val_fraction:.0%} of each fold\'s remaining sequences choose the best checkpoint. '
      'Mean ± std over the folds (sample std).',
      f'- **Networks**: `{args.config}:<network>` — each Table-III row (modalities, temporal block, fusion, '
      f'loss) with {_backbone_text(c0)} per stream, {_sizes_text(configs)}, head {tuple(m.head)}, '
      f'{_length_text(c0)}. '
      + ('Networks that see the shape take the tip angle and the shape moments with their causal history '
         'and a linear path to the output (`cforce.configs.small` says why); flow-only networks see the '
         'flow alone.' if m.geometry_history else ''),
      '- **Baselines**, fitted on each fold\'s training sequences: the *median* force (what a network '
      'that ignores its inputs converges to under MAE) and *ridge* on the causal history of the tip angle '
      'and shape moments (`cforce.baselines`). A network has learned when it is well under both.'
      + (' Beside them, the limits of what the video allows (the simulator\'s ground truth): the *oracle*, '
         'the same ridge model on the true configuration (joint angles, slide, tissue angle), and the '
         '*noise floor*, the noise-free force against the label.' if 'oracle' in base_mae else ''),
      '',
      f'## Table IV — test error, mean ± std over {args.folds} folds',
      '',
      table_iv(rows),
      f'Best network: **{best}**, test MAE {mean_mae[best]:.4f} N = '
      f'{mean_mae[best] / base_mae["median"]:.2f}× the median baseline ({base_mae["median"]:.4f} N) and '
      f'{mean_mae[best] / base_mae["ridge"]:.2f}× the ridge baseline ({base_mae["ridge"]:.4f} N)'
      + (f'; {mean_mae[best] / base_mae["oracle"]:.2f}× the true-configuration oracle ({base_mae["oracle"]:.4f} N) '
         f'and {mean_mae[best] / base_mae["noise_floor"]:.2f}× the noise floor ({base_mae["noise_floor"]:.4f} N).'
         if 'oracle' in base_mae else '.'),
      '',
      '## Table V — box statistics of |error| (N), every tested frame, both axes',
      '',
      table_v(abs_errors),
      '![Fig 8: |error| box plots](figures/boxplot.png)',
      '',
      *(_calibration_section(nets, results, level, args) if intervals else []),
      f'## Force over time — {best}, longest and shortest sequences (Figs 6–7)',
      '',
      f'![longest sequence {shown["longest"][0]}](figures/force_longest.png)',
      f'![shortest sequence {shown["shortest"][0]}](figures/force_shortest.png)',
      '',
      '## The paper\'s ordering: MFN < concatenation < single modality',
      '',
      'Each row asks whether the first network\'s error is below the second\'s: over the folds '
      '(paired one-sided t-test on the fold MAEs) and over the sequences (one-sided Wilcoxon '
      'signed-rank test on the per-sequence MAEs, both networks tested on each sequence by the fold '
      'that held it out). "holds" needs p < 0.05 over the sequences; "reversed" is the same test the '
      'other way round.',
      '',
      ordering_table(comparisons),
      *_ordering_reading(comparisons, mean_mae, base_mae),
  ]
  if curve:
    sizes = [r['n'] for r in curve['rows']]
    series = {f'{curve["network"]}': ([r['mae']['mean'] for r in curve['rows']], [r['mae']['std'] for r in curve['rows']]),
              'ridge baseline': ([r['ridge_mae']['mean'] for r in curve['rows']],
                                 [r['ridge_mae']['std'] for r in curve['rows']]),
              'median baseline': ([r['median_mae']['mean'] for r in curve['rows']],
                                  [r['median_mae']['std'] for r in curve['rows']])}
    plots.learning_curve(figs / 'learning_curve.png', sizes, series)
    lines += [
        f'## Learning curve — {curve["network"]} against the number of training sequences',
        '',
        f'{args.curve_sequences} sequences of the same seed, {args.folds}-fold split, the first '
        f'{args.curve_folds} folds (the same test sequences at every size); the training sequences of a '
        'smaller size are part of every larger one (`data.train_sequences`); the baselines are fitted '
        'on the same sequences as the network. Wall times are training and evaluation of those folds '
        '(the first row\'s include simulating, preparing and caching the features of the dataset).',
        '',
        '| training sequences | network MAE (N) | ridge MAE (N) | median MAE (N) | network / ridge | wall (s) |',
        '|---|---|---|---|---|---|',
        *[f'| {r["n"]} | {r["mae"]["mean"]:.4f} ± {r["mae"]["std"]:.4f} | {r["ridge_mae"]["mean"]:.4f} | '
          f'{r["median_mae"]["mean"]:.4f} | {r["mae"]["mean"] / r["ridge_mae"]["mean"]:.2f} | '
          f'{r["wall_s"]["mean"] * args.curve_folds:.0f} |' for r in curve['rows']],
        '',
        '![learning curve](figures/learning_curve.png)',
        '',
    ]
  if backbones:
    lines += [
        '## Backbones that see the shape, without downloaded weights',
        '',
        f'The same folds with the frozen backbones of `tools/pretrain_backbone.py` ({args.pretrained[0]}, '
        f'{args.pretrained[1]}): a ResNet of the same size fitted to the ground truth of a separately simulated '
        'dataset (the tip\'s axis in the image, the tip position and the true mask\'s moments for the shape '
        'stream, their change between frames for the flow stream), then frozen like ImageNet/UCF101 weights '
        'would be. '
        '"paper inputs" is the tip angle alone beside the shape features (Table III); "geometry" adds the '
        'shape moments with their history and the linear path, as in the table above.',
        '',
        '| network | inputs beside the features | backbone | test MAE (N) | MAE / median | MAE / ridge |',
        '|---|---|---|---|---|---|',
        *[f'| {r["network"]} | {"geometry" if r["geometry"] else ("paper inputs" if r["network"] != "lstm_flow" else "none")} | '
          f'{"sim-pretrained" if r["pretrained"] else "random init"} | {r["mae"]["mean"]:.4f} ± {r["mae"]["std"]:.4f} | '
          f'{r["mae"]["mean"] / r["median_mae"]["mean"]:.2f} | {r["mae"]["mean"] / r["ridge_mae"]["mean"]:.2f} |'
          for r in backbones],
        '',
    ]
    by_label = {r['label']: r for r in backbones}
    folds_of = lambda d: [m['mae'] for m in fold_metrics(d, folds)]
    seqs_of = lambda d: sequence_mae(pooled_predictions(d, folds))
    pairs = [(a, b) for a, b in (('lstm_flow-paper_inputs-pretrained', 'lstm_flow-paper_inputs-random'),
                                 ('lstm_shape-paper_inputs-pretrained', 'lstm_shape-paper_inputs-random'),
                                 ('lstm_mfn-geometry-pretrained', 'lstm_mfn-geometry-random'))
             if a in by_label and b in by_label]
    extra = []
    if 'lstm_mfn-geometry-pretrained' in by_label and 'lstm_shape' in results:
      extra.append(('lstm_mfn-geometry-pretrained', 'lstm_shape (table above)', by_label['lstm_mfn-geometry-pretrained']['dir'],
                    str(args.workdir / 'lstm_shape')))
    checks = [(a, b, by_label[a]['dir'], by_label[b]['dir']) for a, b in pairs] + extra
    if checks:
      lines += ['The same paired tests as for the ordering, between backbone choices:', '',
                ordering_table([(a, b, paired_comparison(folds_of(da), folds_of(db), seqs_of(da), seqs_of(db)))
                                       for a, b, da, db in checks], claim='Is the error of')]
    pretrain_info = [pathlib.Path(w) / 'pretrain.json' for w in args.pretrained]
    for path in pretrain_info:
      if path.is_file():
        info = json.loads(path.read_text())
        r2 = info['r2_held_out']
        lines.append(f'- `{path.parent}` ({info["modality"]}): {info["steps"]} steps, {info["seconds"]:.0f} s; '
                     f'held-out R² median {np.median(list(r2.values())):.2f} over {len(r2)} targets '
                     f'(min {min(r2.values()):.2f}, max {max(r2.values()):.2f}).')
    lines.append('')
  if paper:
    lines += [
        '## The `paper` preset',
        '',
        f'lstm_mfn (same sizes) on the `paper` preset, seed {args.seed}: 28 sequences, 20–250 frames, '
        f'the paper\'s test split (4 longest + 4 shortest, {paper["frames"]} test frames). Test MAE '
        f'{paper["mae"]:.4f} N, RMSE {paper["rmse"]:.4f} N, **{paper["mae_pct_range"]:.2f} % of the force '
        f'range** (paper: {PAPER_MFN_PCT_RANGE} %); median baseline {paper["baselines"]["median"]["mae"]:.4f} N '
        f'({paper["baselines"]["median"]["mae_pct_range"]:.2f} %), ridge '
        f'{paper["baselines"]["ridge"]["mae"]:.4f} N ({paper["baselines"]["ridge"]["mae_pct_range"]:.2f} %): '
        f'the network is {paper["mae"] / paper["baselines"]["median"]["mae"]:.2f}× the median and '
        f'{paper["mae"] / paper["baselines"]["ridge"]["mae"]:.2f}× ridge'
        + (f', {paper["mae"] / paper["baselines"]["oracle"]["mae"]:.2f}× the oracle '
           f'({paper["baselines"]["oracle"]["mae_pct_range"]:.2f} %; noise floor '
           f'{paper["baselines"]["noise_floor"]["mae_pct_range"]:.2f} %)' if 'oracle' in paper['baselines'] else '')
        + ', trained on '
        f'{28 - paper["sequences"]} sequences (less their validation ones). '
        f'{paper["wall_s"]:.0f} s (training and evaluation, and simulating and preparing the preset when '
        'it was not there yet).',
        '',
    ]
  walls = {n: sum(r.get('wall_s', float('nan')) for r in results[n]['cv']['folds']) for n in nets}
  lines += [
      '## Wall times',
      '',
      '| Network | training + evaluation, all folds (s) |',
      '|---|---|',
      *[f'| {n} | {walls[n]:.0f} |' for n in nets],
      '',
      f'This invocation: {wall_total:.0f} s (folds finished by an earlier invocation are read, not retrained, '
      'and count with their own times above). Machine: '
      f'{platform.machine()}, {os.cpu_count()} CPU cores, {platform.system()} {platform.release()}, '
      f'jax {jax.__version__} on {jax.devices()[0].platform}.',
      '',
      '## Reproduce',
      '',
      *_pretrain_commands(args),
      f'    {command}',
      '',
      f'Runs land in `{args.workdir}/<network>/fold<k>/` (each an ordinary cforce run directory: '
      '`python -m cforce.evaluate --workdir ...` works on it); a rerun trains only what is missing.',
      '',
  ]
  page = out / 'results.md'
  # The sections other tools write, from other runs, stay as they are.
  kept = [(b, e, read_section(page, b, e)) for b, e in MARKED_SECTIONS]
  atomic_write_text(page, '\n'.join(lines) + ''.join(f'\n{b}\n{k}{e}\n' for b, e, k in kept if k))
  summary = {'seed': args.seed, 'best': best, 'mean_mae': mean_mae, 'baselines': base_mae,
             'comparisons': [{'a': a, 'b': b, **r} for a, b, r in comparisons],
             'curve': curve, 'paper': paper,
             'cv': {n: results[n]['cv'] for n in nets}}
  atomic_write_text(out / 'results.json', to_json(summary, indent=2) + '\n')
  return page


ROBUSTNESS_BEGIN = '<!-- robustness: written by tools/robustness.py -->'
ROBUSTNESS_END = '<!-- /robustness -->'
FRESH_BEGIN = '<!-- fresh seeds: written by tools/check_learning.py -->'
FRESH_END = '<!-- /fresh seeds -->'
INTERVAL_PROBE_BEGIN = '<!-- interval probe: written by tools/probe_interval.py -->'
INTERVAL_PROBE_END = '<!-- /interval probe -->'
WORLDS_BEGIN = '<!-- worlds: written by tools/worlds.py -->'
WORLDS_END = '<!-- /worlds -->'
MARKED_SECTIONS = ((FRESH_BEGIN, FRESH_END), (INTERVAL_PROBE_BEGIN, INTERVAL_PROBE_END),
                   (ROBUSTNESS_BEGIN, ROBUSTNESS_END), (WORLDS_BEGIN, WORLDS_END))


def read_section(page: pathlib.Path, begin: str, end: str) -> str:
  """The text between the markers `begin` and `end` of `page` ('' when either is missing)."""
  text = page.read_text() if page.exists() else ''
  if begin not in text or end not in text.split(begin, 1)[1]:
    return ''
  return text.split(begin, 1)[1].split(end, 1)[0].lstrip('\n')


def write_section(page: pathlib.Path, begin: str, end: str, section: str) -> None:
  """Replaces the text between the markers of `page` with `section` (appended with its markers when
  the page has none); the rest of the page stays as it is."""
  text = page.read_text() if page.exists() else ''
  block = f'{begin}\n{section.rstrip()}\n{end}'
  if begin in text and end in text.split(begin, 1)[1]:
    head, rest = text.split(begin, 1)
    text = head + block + rest.split(end, 1)[1]
  else:
    text = text.rstrip('\n') + ('\n\n' if text else '') + block + '\n'
  atomic_write_text(page, text)


def _calibration_section(nets, results, level: float, args) -> list[str]:
  iv = next(m['interval'] for n in nets for m in results[n]['folds'] if m.get('interval'))
  on = ('its validation sequences (`cforce.calibration`: whole sequences, never frames of the training ones)'
        if iv.get('calibration', 'validation') == 'validation' else
        'the out-of-fold estimates of its training sequences (`cforce.crossfit`: each by a sub-model that '
        'did not train on it)')
  return [
      '## Calibrated intervals — every estimate with its interval',
      '',
      f'Each fold calibrates a *{iv["method"]}* split-conformal interval on {on} and is measured on its '
      f'test sequences. The band in the force figures below is the nominal {100 * level:.0f} % interval. '
      '"width / constant band" divides the mean width by the narrowest constant-width band that covers '
      'as many test frames: under 1, the interval is narrower where the estimate is surer. "flagged": '
      'test frames whose out-of-distribution score is above its threshold (set on held-out sequences; '
      'the score reads the geometry alone, so it is the same for every network).',
      '',
      calibration_table([(n, results[n]['folds']) for n in nets]),
      *_calibration_reading(nets, results, level),
      *([] if iv.get('calibration', 'validation') != 'validation' else [
          'The validation sequences also chose each fold\'s checkpoint, so their errors run smaller than '
          'those of unseen sequences and the intervals tend to cover less than their level; '
          '`interval.calibration=crossfit`, the demo\'s, calibrates on every training sequence\'s out-of-fold '
          'estimate (coverage on fresh seeds below).', '']),
  ]


def _calibration_reading(nets, results, level: float) -> list[str]:
  key = str(float(level))
  cover = {a: [np.mean([m['interval']['coverage'][a][key]['coverage'] for m in results[n]['folds']
                        if m.get('interval')]) for n in nets] for a in AXES}
  ratio = [np.mean([m['interval']['coverage'][a][key]['mean_width'] / m['interval']['coverage'][a][key]['constant_width']
                    for m in results[n]['folds'] if m.get('interval')]) for n in nets for a in AXES]
  lo = min(min(v) for v in cover.values())
  hi = max(max(v) for v in cover.values())
  return [f'At the nominal {100 * level:.0f} %, the networks\' intervals cover {100 * lo:.1f}–{100 * hi:.1f} % of '
          f'the test frames (mean over folds, per axis); the width is {min(ratio):.2f}–{max(ratio):.2f}× the '
          'narrowest constant band with the same coverage.', '']


def _pretrain_commands(args) -> list[str]:
  """The commands that made the --pretrained folders (from their pretrain.json), to run first."""
  out = []
  for w in args.pretrained or ():
    path = pathlib.Path(w) / 'pretrain.json'
    info = json.loads(path.read_text()) if path.is_file() else {}
    out.append('    ' + info.get('command', f'python tools/pretrain_backbone.py --config {args.config} '
                                            f'--modality {info.get("modality", "?")} --out {w}'))
  return out


def _backbone_text(config) -> str:
  bb = config.model.backbone
  kind = 'a frozen' if bb.frozen else 'an end-to-end trained'
  init = f'weights {bb.weights}' if bb.weights else 'random init, no weights downloaded'
  return f'{kind} ResNet{bb.depth} of width {bb.width} ({init})'


def _sizes_text(configs: dict) -> str:
  """The streams' dense width and LSTM/GRU layers, alone and fused, as the configs have them."""
  parts = []
  for label, pick in (('a stream alone', lambda m: len(m.modalities) == 1),
                      ('fused', lambda m: len(m.modalities) == 2)):
    m = next((c.model for c in configs.values() if pick(c.model) and c.model.temporal != 'transformer'), None)
    if m is None:
      continue
    streams = ', '.join(f'{mod} dense {m[f"{mod}_dense"]} - layers {tuple(m[f"{mod}_layers"])}'
                        for mod in m.modalities)
    parts.append(f'{label}: {streams}')
  return '; '.join(parts) or 'sizes as configured'


def _length_text(config) -> str:
  t, o = config.train, config.optim
  length = f'{t.steps} Adam steps' if t.steps else f'{t.epochs} epochs'
  sched = ('warm-up + cosine, peak' if o.schedule == 'warmup_cosine' else 'learning rate')
  return f'{length} ({sched} {o.learning_rate:g}, batch {t.batch_size})'


def _ordering_reading(comparisons, mean_mae, base_mae) -> list[str]:
  """What the ordering table says, in sentences built from its numbers."""
  out = []
  held = [f'{a} < {b}' for a, b, r in comparisons if r['verdict'] == 'holds']
  not_shown = [f'{a} < {b}' for a, b, r in comparisons if r['verdict'] == 'not shown']
  reversed_ = [f'{a} < {b}' for a, b, r in comparisons if r['verdict'] == 'reversed']
  if held:
    out.append(f'Holds on the simulator: {", ".join(held)}.')
  if not_shown:
    out.append(f'Not shown (no significant difference either way): {", ".join(not_shown)}.')
  if reversed_:
    out.append(f'Reversed (the second network is significantly better): {", ".join(reversed_)}.')
  flow = [n for n in mean_mae if n.endswith('_flow')]
  shape = [n for n in mean_mae if n.endswith('_shape')]
  flow_ratio = np.mean([mean_mae[n] / base_mae['median'] for n in flow]) if flow else float('nan')
  why = []
  if flow and flow_ratio >= 0.9:
    ratios = ', '.join(f'{n} {mean_mae[n] / base_mae["median"]:.2f}×' for n in flow)
    why.append(f'Why: the flow-only networks are at or near the median baseline ({ratios} its MAE). '
               'Their input is the pooled feature vector of a random-init ResNet over the TV-L1 flow, '
               'which says how the catheter moves between frames but not how far it is deflected, and the '
               'force follows the deflection: the ridge baseline, which sees only geometry, reaches '
               f'{base_mae["ridge"] / base_mae["median"]:.2f}× the median. In the paper both backbones are '
               'pretrained (ImageNet, UCF101).')
    if shape:
      ratios = ', '.join(f'{n} {mean_mae[n] / base_mae["ridge"]:.2f}×' for n in shape)
      why.append('The shape-only networks get the geometry and its history directly and reach '
                 f'{ratios} the ridge baseline; a flow stream that carries no force information of its own '
                 'has nothing to add to them, so fusion, by concatenation or by the MFN, can at best match '
                 'the shape stream — which is what the ordering table measures.')
  return [' '.join(out), '', ' '.join(why), ''] if out or why else []
