#!/usr/bin/env python
"""The paper's comparison on the simulator: all ten Table-III networks with sequence-grouped k-fold
cross-validation, beside the median and ridge baselines, written up as a markdown page.

  python tools/reproduce_table4.py --out docs [--seed 31] [--num_sequences 32] [--folds 4]
      [--config experiments/small.py] [--networks lstm_mfn,lstm_concat,...]
      [--curve 8,16,32,64,0] [--curve_sequences 128] [--curve_folds 2] [--paper]
      [--pretrained weights/sim-shape,weights/sim-flow]
      [--workdir runs/table4] [--data_root data] [--tuned_seeds 0,7,21,22] [--config.FIELD=VALUE ...]

Steps (each resumable: a rerun reads the folds already finished and trains the rest):
  1. simulate `--num_sequences` sequences of the config's preset at `--seed` (pick a seed the configs
     were not tuned on), prepare them, and train every network of `--networks` on every fold of
     `--folds`-fold CV (`--config FILE:<network>` gives each network's config, default the CPU-sized
     `cforce.configs.small`);
  2. the learning curve: the best network (lowest mean test MAE) retrained on `--curve` training
     sequences (0 = all of them) of a `--curve_sequences` dataset of the same seed, on its first
     `--curve_folds` folds, with the baselines fitted on the same sequences;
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
import json
import pathlib
import shlex
import sys
import time

import ml_collections

from cforce import checkpoint as ckpt_lib
from cforce import experiment
from cforce import report
from cforce import training
from cforce.errors import ConfigError, cli_main
from cforce.io import atomic_write_text, to_json
from cforce.models import estimator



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
  args.tuned_seeds = _ints(args.tuned_seeds, '--tuned_seeds')
  args.pretrained = args.pretrained.split(',') if args.pretrained else None
  if args.pretrained and len(args.pretrained) != 2:
    raise ConfigError('--pretrained: SHAPE_WEIGHTS,FLOW_WEIGHTS (two folders of tools/pretrain_backbone.py)')
  unknown = [n for n in args.networks if n not in estimator.NETWORKS]
  if unknown:
    raise ConfigError(f'--networks: unknown network {unknown[0]!r}; expected some of {", ".join(estimator.NETWORKS)}')
  if args.folds < 2:
    raise ConfigError('--folds: needs at least 2')
  if not 1 <= args.curve_folds <= args.folds:
    raise ConfigError(f'--curve_folds: must be in 1..{args.folds}')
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
  page = report.write_page(args, command, configs, results, curve, paper, time.time() - t_start, backbones)
  log(f'wrote {page}')
  print(page)
  return 0


if __name__ == '__main__':
  sys.exit(main())
