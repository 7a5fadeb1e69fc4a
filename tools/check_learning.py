"""Does a network learn? Cross-validated test MAE beside the median and ridge baselines, on a fresh
simulated dataset.

  python tools/check_learning.py --config experiments/demo.py --seed 21 [--num_sequences 32]
      [--folds 4] [--workdir runs/check] [--config.FIELD=VALUE ...]

Simulates `--num_sequences` sequences of the config's preset at `--seed` (use seeds the config was not
tuned on), prepares them with the config's data settings, trains every fold of sequence-grouped k-fold
CV and prints, per fold and as mean ± std, the network's test MAE, the median and ridge baselines' on
the same frames, and the ratios. Exits 1 when the network does not beat the median on average.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import numpy as np

from cforce import experiment
from cforce import training
from cforce.errors import ConfigError, cli_main


@cli_main
def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  p = argparse.ArgumentParser(prog='check_learning', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--config', required=True, help='an experiments/*.py file (FILE or FILE:ARG)')
  p.add_argument('--seed', type=int, default=21, help='simulator seed (one the config was not tuned on)')
  p.add_argument('--num-sequences', type=int, default=0, help="0 = the preset's")
  p.add_argument('--folds', type=int, default=4)
  p.add_argument('--workdir', default='')
  args, overrides = experiment.parse_tool_args(p, argv[1:])
  seed, num, folds = args.seed, args.num_sequences, args.folds
  workdir = pathlib.Path(args.workdir or f'runs/check-seed{seed}')
  config = experiment.config_from_file(args.config, overrides)
  d = config.data
  d.sim_seed = seed
  if num:
    d.sim_num_sequences = num
  tag = f'{d.sim_preset}-seed{seed}-n{d.sim_num_sequences or "default"}'
  d.raw_dir = os.path.join('data', 'raw', f'check-{tag}')
  d.dir = os.path.join('data', 'prepared', f'check-{tag}-s{d.image_size}')
  d.features_dir = ''
  d.split, d.num_folds = 'kfold', folds
  if folds < 2:
    raise ConfigError('--folds: needs at least 2')
  experiment.enable_compilation_cache()
  summary = training.train_folds(config, workdir)
  rows = summary['folds']
  print(f'\n{config.model.name} on {tag}, {folds}-fold CV (test MAE, N):')
  print('| fold | network | median | ridge | network / median | network / ridge |')
  print('|---|---|---|---|---|---|')
  for r in rows:
    print(f'| {r["fold"]} | {r["mae"]:.4f} | {r["median_mae"]:.4f} | {r["ridge_mae"]:.4f} | '
          f'{r["mae"] / r["median_mae"]:.2f} | {r["mae"] / r["ridge_mae"]:.2f} |')
  net, med, ridge = (np.mean([r[k] for r in rows]) for k in ('mae', 'median_mae', 'ridge_mae'))
  print(f'| mean | {net:.4f} ± {summary["mae"]["std"]:.4f} | {med:.4f} | {ridge:.4f} | '
        f'{net / med:.2f} | {net / ridge:.2f} |')
  result = {'seed': seed, 'folds': rows, 'network_mae': net, 'median_mae': med, 'ridge_mae': ridge,
            'ratio_median': net / med, 'ratio_ridge': net / ridge}
  if all('oracle_mae' in r for r in rows):  # the simulator's ground truth: the limits of the video
    oracle, floor = (np.mean([r[k] for r in rows]) for k in ('oracle_mae', 'noise_floor_mae'))
    print(f'true-configuration oracle {oracle:.4f} N (network / oracle {net / oracle:.2f}), '
          f'sensor noise floor {floor:.4f} N')
    result.update(oracle_mae=oracle, noise_floor_mae=floor, ratio_oracle=net / oracle)
  (workdir / 'check.json').write_text(json.dumps(result, indent=2) + '\n')
  return 0 if net < med else 1


if __name__ == '__main__':
  sys.exit(main())
