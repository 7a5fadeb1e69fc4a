#!/usr/bin/env python
"""The paper's comparison on the simulator: all ten Table-III networks with sequence-grouped k-fold
cross-validation, beside the median and ridge baselines, written up as a markdown page.

  python tools/reproduce_table4.py --out docs [--seed 31] [--num-sequences 32] [--folds 4]
      [--config experiments/small.py] [--networks lstm_mfn,lstm_concat,...]
      [--curve 8,16,32,64,0] [--curve-sequences 128] [--curve-folds 2] [--paper]
      [--pretrained weights/sim-shape,weights/sim-flow]
      [--workdir runs/table4] [--data-root data] [--tuned-seeds 0,7,21,22] [--config.FIELD=VALUE ...]

Steps (each resumable: a rerun reads the folds already finished and trains the rest):
  1. simulate `--num-sequences` sequences of the config's preset at `--seed` (pick a seed the configs
     were not tuned on), prepare them, and train every network of `--networks` on every fold of
     `--folds`-fold CV (`--config FILE:<network>` gives each network's config, default the CPU-sized
     `cforce.configs.small`);
  2. the learning curve: the best network (lowest mean test MAE) retrained on `--curve` training
     sequences (0 = all of them) of a `--curve-sequences` dataset of the same seed, on its first
     `--curve-folds` folds, with the baselines fitted on the same sequences;
  3. with `--paper`: lstm_mfn on the `paper` preset (28 sequences, 3848 frames, the paper's test split
     of the 4 longest and 4 shortest sequences), its MAE as % of the force range beside the paper's;
  4. with `--pretrained SHAPE,FLOW`: lstm_shape, lstm_flow and lstm_mfn on the same folds with those
     frozen backbones (tools/pretrain_backbone.py) beside random-init ones, with and without the
     geometric inputs;
  5. OUT/results.md with Table IV (mean ± std over folds), Table V (box statistics over every tested
     frame), the Fig 8 box plot, force over time of the longest and shortest sequences, the paper's
     ordering tested fold by fold and sequence by sequence, the learning curve, wall times and this
     command; figures in OUT/figures/.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import shlex
import sys
import time

import jax
import ml_collections
import numpy as np

from cforce import checkpoint as ckpt_lib
from cforce import evaluation
from cforce import experiment
from cforce import plots
from cforce import report
from cforce import training
from cforce.errors import ConfigError, cli_main
from cforce.io import atomic_write_text, to_json
from cforce.models import estimator

PAPER_MFN_PCT_RANGE = 2.84  # Table IV: lstm_mfn's MAE as % of the force range
PAPER_MAE = {'lstm_mfn': 0.0125, 'lstm_concat': 0.0251, 'lstm_shape': 0.0280, 'lstm_flow': 0.0424}


def _ints(text: str, flag: str) -> list[int]:
  try:
    return [int(v) for v in text.split(',') if v.strip()]
  except ValueError:
    raise ConfigError(f'{flag}: a comma-separated list of integers, got {text!r}') from None


def network_config(spec: str, network: str, overrides, *, seed: int, num_sequences: int, folds: int,
                   data_root: pathlib.Path, preset: str | None = None) -> ml_collections.ConfigDict:
  """`spec:network` with the overrides, on `num_sequences` simulated sequences of `seed`, k-fold."""
  c = experiment.config_from_file(f'{spec}:{network}', overrides)
  d = c.data
  d.sim_seed = seed
  d.sim_preset = preset or d.sim_preset
  d.sim_num_sequences = num_sequences
  tag = f'{d.sim_preset}-seed{seed}-n{num_sequences or "default"}'
  d.raw_dir = str(data_root / 'raw' / f'table4-{tag}')
  d.dir = str(data_root / 'prepared' / f'table4-{tag}-s{d.image_size}-L{d.flow_stack}-f{d.flow_scale:g}')
  d.features_dir = ''
  d.split, d.num_folds = 'kfold', folds
  d.train_sequences = 0
  return c


def _curve(args, best: str, overrides, log) -> dict:
  rows = []
  for n in args.curve:
    c = network_config(args.config, best, overrides, seed=args.seed, num_sequences=args.curve_sequences,
                       folds=args.folds, data_root=args.data_root)
    c.data.train_sequences = n
    log(f'learning curve: {best} on {n or "all"} training sequences')
    s = training.train_folds(c, args.workdir / 'curve' / f'{best}-n{n or "all"}',
                             folds=range(args.curve_folds), progress=f'curve n={n or "all"}')
    used = len(experiment.load_data(experiment.resolve_config(c)).split.train) if n == 0 else n
    rows.append({'n': used, **{k: s[k] for k in ('mae', 'median_mae', 'ridge_mae', 'wall_s')}})
  return {'network': best, 'rows': rows}


BACKBONE_RUNS = (  # (network, geometry inputs, pretrained backbone)
    ('lstm_shape', False, False), ('lstm_shape', False, True),
    ('lstm_flow', False, False), ('lstm_flow', False, True),
    ('lstm_mfn', False, False), ('lstm_mfn', False, True),
    ('lstm_mfn', True, False), ('lstm_mfn', True, True),
)


def _backbones(args, overrides, log) -> list[dict]:
  """Frozen random-init vs sim-pretrained backbones (tools/pretrain_backbone.py), same folds."""
  shape_w, flow_w = args.pretrained
  rows = []
  for net, geometry, pretrained in BACKBONE_RUNS:
    c = network_config(args.config, net, overrides, seed=args.seed, num_sequences=args.num_sequences,
                       folds=args.folds, data_root=args.data_root)
    m = c.model
    if 'shape' in m.modalities:
      m.use_geometry = m.geometry_history = m.geometry_skip = geometry
    if pretrained:
      m.backbone.weights, m.backbone.weights_flow = shape_w, flow_w
    label = f'{net}-{"geometry" if geometry else "paper_inputs"}-{"pretrained" if pretrained else "random"}'
    s = training.train_folds(c, args.workdir / 'backbones' / label, progress=f'backbones {label}')
    rows.append({'network': net, 'geometry': geometry, 'pretrained': pretrained, 'label': label,
                 'dir': str(args.workdir / 'backbones' / label),
                 **{k: s[k] for k in ('mae', 'median_mae', 'ridge_mae')},
                 'folds': [r['mae'] for r in s['folds']]})
    log(f'backbones {label}: test MAE {s["mae"]["mean"]:.4f} ± {s["mae"]["std"]:.4f} N')
  return rows


def _paper(args, overrides, log) -> dict:
  c = experiment.config_from_file(f'{args.config}:lstm_mfn', overrides)
  d = c.data
  d.sim_preset, d.sim_seed, d.sim_num_sequences = 'paper', args.seed, 0
  d.raw_dir = str(args.data_root / 'raw' / f'table4-paper-seed{args.seed}')
  d.dir = str(args.data_root / 'prepared' / f'table4-paper-seed{args.seed}-s{d.image_size}-L{d.flow_stack}'
              f'-f{d.flow_scale:g}')
  d.features_dir = ''
  d.split, d.paper_test_each, d.pad_multiple = 'paper', 4, 32
  run = args.workdir / 'paper-lstm_mfn'
  record = run / 'paper.json'
  if record.is_file() and (run / 'config.json').is_file() and not training.config_differences(
      ckpt_lib.load_config(run), experiment.resolve_config(c)):
    return json.loads(record.read_text())  # finished by an earlier invocation: its own wall time
  log('paper preset: lstm_mfn on the paper split')
  t0 = time.time()
  res = training.train_and_evaluate(c, run)
  t = res['test']
  out = {'mae': t['mae'], 'rmse': t['rmse'], 'mae_pct_range': t['mae_pct_range'],
         'x': t['x'], 'z': t['z'], 'baselines': t['baselines'], 'wall_s': time.time() - t0,
         'sequences': len(t['sequences']), 'frames': t['num_frames']}
  atomic_write_text(record, to_json(out, indent=2) + '\n')
  return out


def write_page(args, command: str, configs: dict, results: dict, curve: dict | None, paper: dict | None,
               wall_total: float, backbones: list[dict] | None = None) -> pathlib.Path:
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
              for b in report.BASELINES}

  abs_errors = {n: np.abs(pooled[n]['pred'] - pooled[n]['target']).ravel() for n in nets}
  for b in report.BASELINES:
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
                          baselines={b: p[b][sel][order] for b in report.BASELINES})
    shown[tag] = (seq, lengths[seq])

  seq_mae = {n: report.sequence_mae(pooled[n]) for n in nets}
  comparisons = [(a, b, report.paired_comparison([m['mae'] for m in results[a]['folds']],
                                                 [m['mae'] for m in results[b]['folds']], seq_mae[a], seq_mae[b]))
                 for a, b in report.paper_orderings(nets)]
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
      'and shape moments (`cforce.baselines`). A network has learned when it is well under both.',
      '',
      f'## Table IV — test error, mean ± std over {args.folds} folds',
      '',
      report.table_iv(rows),
      f'Best network: **{best}**, test MAE {mean_mae[best]:.4f} N = '
      f'{mean_mae[best] / base_mae["median"]:.2f}× the median baseline ({base_mae["median"]:.4f} N) and '
      f'{mean_mae[best] / base_mae["ridge"]:.2f}× the ridge baseline ({base_mae["ridge"]:.4f} N).',
      '',
      '## Table V — box statistics of |error| (N), every tested frame, both axes',
      '',
      report.table_v(abs_errors),
      '![Fig 8: |error| box plots](figures/boxplot.png)',
      '',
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
      report.ordering_table(comparisons),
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
    folds_of = lambda d: [m['mae'] for m in report.fold_metrics(d, folds)]
    seqs_of = lambda d: report.sequence_mae(report.pooled_predictions(d, folds))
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
                report.ordering_table([(a, b, report.paired_comparison(folds_of(da), folds_of(db), seqs_of(da), seqs_of(db)))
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
        f'{paper["mae"] / paper["baselines"]["ridge"]["mae"]:.2f}× ridge, trained on '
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
  atomic_write_text(page, '\n'.join(lines))
  summary = {'seed': args.seed, 'best': best, 'mean_mae': mean_mae, 'baselines': base_mae,
             'comparisons': [{'a': a, 'b': b, **r} for a, b, r in comparisons],
             'curve': curve, 'paper': paper,
             'cv': {n: results[n]['cv'] for n in nets}}
  atomic_write_text(out / 'results.json', to_json(summary, indent=2) + '\n')
  return page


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
  length = f'{t.steps} Adam steps' if t.get('steps', 0) else f'{t.epochs} epochs'
  sched = ('warm-up + cosine, peak' if o.get('schedule', 'constant') == 'warmup_cosine' else 'learning rate')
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


@cli_main
def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  command = 'python tools/reproduce_table4.py ' + ' '.join(shlex.quote(a) for a in argv[1:])
  t_start = time.time()

  p = argparse.ArgumentParser(prog='reproduce_table4', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--out', type=pathlib.Path, default=pathlib.Path('docs'))
  p.add_argument('--seed', type=int, default=31, help='simulator seed; pick one the configs were not tuned on')
  p.add_argument('--num-sequences', type=int, default=32)
  p.add_argument('--folds', type=int, default=4)
  p.add_argument('--config', default='experiments/small.py', help='FILE whose get_config(network) gives each row')
  p.add_argument('--networks', default=','.join(estimator.NETWORKS))
  p.add_argument('--curve', default='8,16,32,64,0', help="training-set sizes of the learning curve, 0 = all; '' = none")
  p.add_argument('--curve-sequences', type=int, default=128)
  p.add_argument('--curve-folds', type=int, default=2)
  p.add_argument('--paper', action='store_true', help='lstm_mfn on the paper preset as well')
  p.add_argument('--pretrained', default='', help='SHAPE,FLOW weight folders of tools/pretrain_backbone.py')
  p.add_argument('--tuned-seeds', default='0,7,21,22', help='the seeds the configs were developed on')
  p.add_argument('--workdir', type=pathlib.Path, default=pathlib.Path('runs/table4'))
  p.add_argument('--data-root', type=pathlib.Path, default=pathlib.Path('data'))
  args, overrides = experiment.parse_tool_args(p, argv[1:])
  args.networks = [n for n in args.networks.split(',') if n]
  args.curve = _ints(args.curve, '--curve')
  args.tuned_seeds = _ints(args.tuned_seeds, '--tuned-seeds')
  args.pretrained = args.pretrained.split(',') if args.pretrained else None
  if args.pretrained and len(args.pretrained) != 2:
    raise ConfigError('--pretrained: SHAPE_WEIGHTS,FLOW_WEIGHTS (two folders of tools/pretrain_backbone.py)')
  unknown = [n for n in args.networks if n not in estimator.NETWORKS]
  if unknown:
    raise ConfigError(f'--networks: unknown network {unknown[0]!r}; expected some of {", ".join(estimator.NETWORKS)}')
  if args.folds < 2:
    raise ConfigError('--folds: needs at least 2')
  if not 1 <= args.curve_folds <= args.folds:
    raise ConfigError(f'--curve-folds: must be in 1..{args.folds}')
  experiment.enable_compilation_cache()

  def log(msg):
    print(f'cforce: [{time.time() - t_start:6.0f} s] {msg}', file=sys.stderr, flush=True)

  configs, results = {}, {}
  for i, net in enumerate(args.networks):
    c = network_config(args.config, net, overrides, seed=args.seed, num_sequences=args.num_sequences,
                       folds=args.folds, data_root=args.data_root)
    configs[net] = c
    cv = training.train_folds(c, args.workdir / net, progress=f'[{i + 1}/{len(args.networks)}] {net}')
    results[net] = {'cv': cv, 'folds': report.fold_metrics(args.workdir / net, range(args.folds)),
                    'pooled': report.pooled_predictions(args.workdir / net, range(args.folds))}
    log(f'{net}: test MAE {cv["mae"]["mean"]:.4f} ± {cv["mae"]["std"]:.4f} N '
        f'(median {cv["median_mae"]["mean"]:.4f}, ridge {cv["ridge_mae"]["mean"]:.4f})')
  best = min(results, key=lambda n: results[n]['cv']['mae']['mean'])
  curve = _curve(args, best, overrides, log) if args.curve else None
  paper = _paper(args, overrides, log) if args.paper else None
  backbones = _backbones(args, overrides, log) if args.pretrained else None
  page = write_page(args, command, configs, results, curve, paper, time.time() - t_start, backbones)
  log(f'wrote {page}')
  print(page)
  return 0


if __name__ == '__main__':
  sys.exit(main())
