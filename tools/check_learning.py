"""Does a network learn, and is its interval calibrated? Cross-validated test MAE beside the baselines
and the simulator's limits, and the interval's coverage, on fresh simulated datasets.

  python tools/check_learning.py --config experiments/demo.py --seeds 107,108 [--num_sequences N]
      [--folds 4] [--workdir runs/check] [--data_root data] [--out docs] [--config.FIELD=VALUE ...]

For each seed (use seeds the config was not tuned on): simulates the config's preset (`--num_sequences`,
0 = the config's), prepares it with the config's data settings into DATA_ROOT/{raw,prepared}/check-…,
trains every fold of sequence-grouped k-fold CV in WORKDIR/seed<S>/ and prints, per fold and as the
mean, the network's test MAE, the median and ridge baselines' on the same frames, the
true-configuration oracle and the noise floor, and the nominal interval's coverage and mean width
beside the narrowest constant band with that coverage (`cforce.calibration.coverage`). A rerun reads
the folds already finished. `--out DIR` writes DIR/fresh_seeds.json and the "fresh seeds" section of
DIR/results.md (the rest of the page stays). Exits 1 when the network does not beat the median on
average at some seed.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import numpy as np

from cforce import experiment
from cforce import report
from cforce import training
from cforce.errors import ConfigError, cli_main
from cforce.io import atomic_write_text, to_json

ROOT = pathlib.Path(__file__).resolve().parents[1]
INTERVAL_KEYS = tuple(f'{a}_{m}' for a in 'xz' for m in ('coverage', 'mean_width', 'constant_width'))


def run_seed(args, overrides, seed: int) -> dict:
  """One seed's k-fold CV: {'seed', 'tag', 'folds': rows of cv.json, 'mean': {metric: mean}}."""
  config = experiment.config_from_file(args.config, overrides)
  d = config.data
  d.sim_seed = seed
  if args.num_sequences:
    d.sim_num_sequences = args.num_sequences
  world = d.get('sim_world', 'prb')
  tag = f'{d.sim_preset}-seed{seed}-n{d.sim_num_sequences or "default"}' + (f'-{world}' if world != 'prb' else '')
  d.raw_dir = os.path.join(args.data_root, 'raw', f'check-{tag}')
  d.dir = os.path.join(args.data_root, 'prepared', f'check-{tag}-s{d.image_size}')
  d.features_dir = ''
  d.split, d.num_folds = 'kfold', args.folds
  workdir = pathlib.Path(args.workdir) / f'seed{seed}'
  summary = training.train_folds(config, workdir, progress=f'seed {seed}')
  rows = summary['folds']
  keys = [k for k in rows[0] if k not in ('fold', 'wall_s', 'evaluation') and all(k in r for r in rows)]
  return {'seed': seed, 'tag': tag, 'world': world, 'network': config.model.name, 'level': float(config.interval.level),
          'calibration': config.interval.calibration, 'folds': rows,
          'mean': {k: float(np.mean([r[k] for r in rows])) for k in keys}}


def _row(label: str, m: dict) -> str:
  cells = [label, f'{m["mae"]:.4f}', f'{m["median_mae"]:.4f}', f'{m["ridge_mae"]:.4f}']
  cells += [f'{m[k]:.4f}' if k in m else '–' for k in ('oracle_mae', 'noise_floor_mae')]
  cells += [f'{m["mae"] / m["median_mae"]:.2f}×', f'{m["mae"] / m["ridge_mae"]:.2f}×',
            f'{m["mae"] / m["oracle_mae"]:.2f}×' if 'oracle_mae' in m else '–']
  if all(k in m for k in INTERVAL_KEYS):
    cells += [f'{100 * m["x_coverage"]:.1f} %', f'{100 * m["z_coverage"]:.1f} %',
              f'{m["x_mean_width"] / m["x_constant_width"]:.2f}', f'{m["z_mean_width"] / m["z_constant_width"]:.2f}']
  else:
    cells += ['–'] * 4
  return '| ' + ' | '.join(cells) + ' |'


def table(results: list[dict], per_fold: bool) -> list[str]:
  level = results[0]['level']
  out = [f'| seed | network | median | ridge | oracle | noise floor | / median | / ridge | / oracle | '
         f'{100 * level:.0f} % covers X | covers Z | width / constant X | width / constant Z |',
         '|---|' + '---|' * 12]
  for r in results:
    if per_fold:
      out += [_row(f'{r["seed"]} fold {f["fold"]}', f) for f in r['folds']]
    out.append(_row(f'**{r["seed"]}**' if per_fold else str(r['seed']), r['mean']))
  if len(results) > 1:
    mean = {k: float(np.mean([r['mean'][k] for r in results])) for k in results[0]['mean']}
    out.append(_row('mean', mean))
  return out


def section(args, results: list[dict]) -> str:
  r0 = results[0]
  seeds = ','.join(str(r['seed']) for r in results)
  data = r0['tag'].replace(f'seed{r0["seed"]}', 'seedS')
  return '\n'.join([
      f'## {r0["network"]} on fresh simulator seeds ({args.folds}-fold CV)',
      '',
      f'`{pathlib.Path(args.config).name}` as shipped, on datasets simulated at seeds it was not developed on '
      f'(`{data}`), each sequence tested once by a network that never saw '
      'it. Test MAE in N, the mean over the folds; the ratios divide the network\'s MAE by each '
      f'baseline\'s on the same frames. The interval is calibrated by `interval.calibration={r0["calibration"]}`; '
      '"width / constant" divides its mean width by that of the narrowest constant band covering as many test '
      'frames (under 1: it is narrower where the estimate is surer).',
      '',
      *table(results, per_fold=False),
      '',
      f'Command: `python tools/check_learning.py --config {args.config} --seeds {seeds} --folds {args.folds}'
      + ''.join(f' {o}' for o in args.overrides) + '`. Per fold:',
      '',
      *table(results, per_fold=True),
      '',
  ])


@cli_main
def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  p = argparse.ArgumentParser(prog='check_learning', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--config', required=True, help='an experiments/*.py file (FILE or FILE:ARG)')
  p.add_argument('--seeds', default='21', help='simulator seeds, comma-separated (ones the config was not tuned on)')
  p.add_argument('--num_sequences', type=int, default=0, help="0 = the config's")
  p.add_argument('--folds', type=int, default=4)
  p.add_argument('--workdir', default='runs/check')
  p.add_argument('--data_root', default='data')
  p.add_argument('--out', default='', help='write OUT/fresh_seeds.json and the section of OUT/results.md')
  args, args.overrides = experiment.parse_tool_args(p, argv[1:])
  if args.folds < 2:
    raise ConfigError('--folds: needs at least 2')
  try:
    seeds = [int(s) for s in args.seeds.split(',')]
  except ValueError:
    raise ConfigError(f'--seeds: a comma-separated list of integers, got {args.seeds!r}') from None
  experiment.enable_compilation_cache()
  results = [run_seed(args, args.overrides, s) for s in seeds]
  text = section(args, results)
  print('\n' + text)
  if args.out:
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / 'fresh_seeds.json', to_json(results, indent=2) + '\n')
    report.write_section(out / 'results.md', report.FRESH_BEGIN, report.FRESH_END, text)
    print(f'wrote {out / "fresh_seeds.json"} and the fresh-seeds section of {out / "results.md"}')
  return 0 if all(r['mean']['mae'] < r['mean']['median_mae'] for r in results) else 1


if __name__ == '__main__':
  sys.exit(main())
