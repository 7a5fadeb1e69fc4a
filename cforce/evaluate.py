"""Evaluation of a trained run: `python -m cforce.evaluate --workdir DIR [--checkpoint best|latest|STEP]
[--split test|val|train | --data RECORDINGS]`, and comparison of runs: `python -m cforce.evaluate
--compare DIR1 DIR2 ...`.

Evaluating restores the checkpoint and the run's saved config and replaces DIR/eval/ with metrics.json
(network and baselines), predictions.csv and the figures of Figs 6, 7 and 9; comparing draws the Fig 8
box plot and prints a Table-IV-style table. What each file holds: `cforce.evaluation`. With `--data`,
every recording of that folder (another rig's, another session's) is prepared as the run's data were
and evaluated, into DIR/eval-<folder name>/ (or --out), beside the baselines fitted on the run's own
training split.
"""

from __future__ import annotations

import pathlib
import sys
from typing import Sequence

from cforce import baselines as baselines_lib
from cforce import calibration
from cforce import evaluation
from cforce import experiment
from cforce.errors import ConfigError, cli_main, print_help_if_asked


def _define_flags():
  from absl import flags  # pylint: disable=g-import-not-at-top
  fv = flags.FlagValues()
  flags.DEFINE_string('workdir', None, 'run directory of cforce.train', flag_values=fv)
  flags.DEFINE_string('checkpoint', 'best', "'best', 'latest' or a step number", flag_values=fv)
  flags.DEFINE_enum('split', 'test', ['test', 'val', 'train'], 'which split to evaluate', flag_values=fv)
  flags.DEFINE_string('data', None, 'a folder of recordings to evaluate on instead of a split of the run',
                      flag_values=fv)
  flags.DEFINE_boolean('compare', False, 'compare the evaluated run directories given as arguments',
                       flag_values=fv)
  flags.DEFINE_string('out', None, 'output folder of --compare (default: <parent of DIR1>/compare) or of '
                      '--data (default: DIR/eval-<folder name>)', flag_values=fv)
  return fv


@cli_main
def main(argv: Sequence[str] | None = None) -> int:
  from absl import flags  # pylint: disable=g-import-not-at-top
  argv = list(sys.argv if argv is None else argv)
  fv = _define_flags()
  print_help_if_asked(argv, fv, 'python -m cforce.evaluate --workdir DIR [--checkpoint best|latest|STEP] '
                      '[--split test|val|train | --data RECORDINGS [--out DIR]]\n       python -m cforce.evaluate --compare DIR1 DIR2 ... [--out DIR]')
  try:
    rest = fv(argv)[1:]
  except flags.Error as e:
    raise ConfigError(str(e).splitlines()[0]) from None
  if fv.compare:
    if not rest:
      raise ConfigError('--compare: name the run directories to compare')
    out = fv.out or str(pathlib.Path(rest[0]).absolute().parent / 'compare')
    print(evaluation.compare(rest, out), end='')
    print(f'box plot: {pathlib.Path(out) / "boxplot.png"}')
    return 0
  if rest:
    raise ConfigError(f'unexpected argument {rest[0]!r} (did you mean --compare?)')
  if not fv.workdir:
    raise ConfigError('--workdir: required (a run directory of cforce.train)')
  experiment.enable_compilation_cache()
  m = evaluation.evaluate(fv.workdir, checkpoint=fv.checkpoint, split=fv.split, on=fv.data, out=fv.out)
  print(f'{m["network"]} step {m["step"]} on {m["split"]} ({len(m["sequences"])} sequences, '
        f'{m["num_frames"]} frames): MAE {m["mae"]:.4f} N  MSE {m["mse"]:.6f} N²  RMSE {m["rmse"]:.4f} N')
  for axis in ('x', 'z'):
    a = m[axis]
    print(f'  {axis.upper()}: MAE {a["mae"]:.4f} N  MSE {a["mse"]:.6f} N²  RMSE {a["rmse"]:.4f} N  '
          f'MAE {a["mae_pct_range"]:.2f} % of range')
  print(baselines_lib.summary(m))
  if calibration.summary(m):
    print(calibration.summary(m))
  print(f'metrics: {m["files"]["metrics"]}')
  print(f'figures: {", ".join(m["files"]["figures"])}')
  return 0



if __name__ == '__main__':
  sys.exit(main())
