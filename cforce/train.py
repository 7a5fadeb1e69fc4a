"""Training of the Table-III force estimators: `python -m cforce.train --config experiments/X.py --workdir DIR`.

`cforce.training.train_and_evaluate(config, workdir)` is the whole run as a library function; this module
only parses flags.
The run directory DIR holds everything the run writes:

  DIR/config.json          the resolved config (evaluate and resume read it back)
  DIR/preprocess.json      the training dataset's preprocessing parameters (cforce.stream reads them)
  DIR/checkpoints/latest/  the last `train.keep_checkpoints` epochs (cforce.checkpoint)
  DIR/checkpoints/best/    the epoch with the lowest validation MAE
  DIR/metrics.jsonl        one JSON object per epoch: epoch, step, train_loss, val_mae, val_rmse, ...
  DIR/tensorboard/         the same scalars as TensorBoard event files
  DIR/eval/                the test-split evaluation when training ends (cforce.evaluate)
  DIR/calibration.json     the interval and out-of-distribution models of that evaluation
                           (cforce.calibration; cforce.stream reads it)

Running the same command again resumes from the latest checkpoint: same step, same parameters, and the
same batches from there on (an epoch's batch order is a pure function of (seed, epoch)). A NaN or
infinite loss stops the run at once with one line naming the step (exit 2); the checkpoints of the
epochs before it stay as they were.

A run directory is one experiment: a rerun with another config is refused, before anything is written,
with the differing fields listed. Only the run's length and logging (`cforce.training.RESUMABLE`: more
epochs or steps under a constant schedule, evaluation, logging and checkpoint-keeping fields) may change
on resume, and only with `--allow_changes`. An epoch's metrics line is written before its checkpoint, and
a resumed run drops lines after the checkpoint it resumes from, so the log never loses or repeats an
epoch. A second `cforce.train` on the same run directory while one runs is refused (`cforce.lock`).

`--config.train.init_from=RUN` starts from another run's parameters (fine-tuning it on new recordings;
train.init_stats says whose standardisation statistics); otherwise it is a normal run.

`--folds` trains every cross-validation fold (data.split='kfold') in DIR/fold<k> and reports the mean ±
std of the test metrics in DIR/cv.json.

Devices and processes (cforce.parallel): a run is data-parallel over every device JAX sees
(`train.devices` for fewer). Several processes — one per host, or per GPU — join one run with
`--coordinator_address HOST:PORT --num_processes N --process_id I` (JAX's distributed runtime), or with
`--distributed_auto` where JAX detects the job (SLURM, Open MPI, Cloud TPU). Every process runs the
same command on the same DIR, which must be on a shared file system. Each process builds only its
own rows of every batch. Process 0 holds the lock and writes the config, the log and TensorBoard.
All of them write the Orbax checkpoints together, and resume from them together. The test-split
evaluation then runs in one process: `python -m cforce.evaluate --workdir DIR`. A process waits
`--join_timeout` seconds for the others to join, then stops with one line.
"""

from __future__ import annotations

import pathlib
import sys
import time
from typing import Sequence

from absl import flags
from ml_collections import config_flags

from cforce import baselines as baselines_lib
from cforce import calibration
from cforce import experiment
from cforce import parallel
from cforce import training
from cforce.errors import ConfigError, cli_main, print_help_if_asked


def _define_flags(argv: Sequence[str]):
  fv = flags.FlagValues()
  # sys_argv: the `--config.*` override flags are defined from the argv being parsed, not sys.argv.
  holder = config_flags.DEFINE_config_file('config', None, 'experiment config file (experiments/*.py)',
                                           flag_values=fv, sys_argv=list(argv))
  flags.DEFINE_string('workdir', None, 'run directory (checkpoints, metrics, evaluation)', flag_values=fv)
  flags.DEFINE_boolean('allow_changes', False, 'resume an existing run with changed train.epochs / steps / '
                       'logging fields (any other change is refused)', flag_values=fv)
  flags.DEFINE_boolean('folds', False, 'train every cross-validation fold (data.split=kfold) and report '
                       'mean ± std', flag_values=fv)
  flags.DEFINE_string('coordinator_address', '', 'multi-process run: host:port of process 0 '
                      '(jax.distributed)', flag_values=fv)
  flags.DEFINE_integer('num_processes', 0, 'multi-process run: number of processes', flag_values=fv)
  flags.DEFINE_integer('process_id', -1, 'multi-process run: this process, 0 .. num_processes-1', flag_values=fv)
  flags.DEFINE_integer('join_timeout', parallel.JOIN_TIMEOUT_S, 'multi-process run: seconds to wait for every '
                       'process to join before stopping with a message', flag_values=fv)
  flags.DEFINE_boolean('distributed_auto', False, 'multi-process run described by the cluster (SLURM, Open MPI, '
                       'TPU): jax.distributed detects it', flag_values=fv)
  return fv, holder


def _print_summary(res: dict) -> None:
  t = res.get('test')
  if t:
    print(f'test  MAE {t["mae"]:.4f} N   MSE {t["mse"]:.6f} N²   RMSE {t["rmse"]:.4f} N   '
          f'(X MAE {t["x"]["mae"]:.4f}, Z MAE {t["z"]["mae"]:.4f}; MAE {t["mae_pct_range"]:.2f} % of range)')
    print(baselines_lib.summary(t))
    if calibration.summary(t):
      print(calibration.summary(t))
    print(f'metrics: {t["files"]["metrics"]}')
    print(f'figures: {", ".join(t["files"]["figures"])}')


@cli_main
def main(argv: Sequence[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  fv, holder = _define_flags(argv)
  print_help_if_asked(argv, fv, 'python -m cforce.train --config experiments/X.py --workdir DIR '
                      '[--config.FIELD=VALUE ...] [--folds] [--allow_changes]')
  config = experiment.parse_config_flags(argv, fv, holder)
  if not fv.workdir:
    raise ConfigError('--workdir: required (the run directory)')
  experiment.enable_compilation_cache()
  distributed = parallel.initialize(fv.coordinator_address, fv.num_processes, fv.process_id,
                                    fv.distributed_auto, fv.join_timeout)
  if distributed and fv.folds:
    raise ConfigError('--folds: one process at a time (train the folds one after the other instead)')
  if fv.folds:
    s = training.train_folds(config, fv.workdir, allow_changes=fv.allow_changes)
    for m in [k for k in s if k != 'folds']:
      print(f'cv {m.upper().replace("_", " ")}: {s[m]["mean"]:.4f} ± {s[m]["std"]:.4f}')
    print(f'summary: {pathlib.Path(fv.workdir) / "cv.json"}')
    return 0
  t0 = time.time()
  res = training.train_and_evaluate(config, fv.workdir, allow_changes=fv.allow_changes)
  best = (f'best val MAE {res["best_val_mae"]:.4f} N' if res['best_val_mae'] == res['best_val_mae']
          else 'no validation split (the last epoch is kept)')
  print(f'{config.model.name}: {res["epochs"]} epochs ({res["step"]} steps), {best}; '
        f'{time.time() - t0:.0f} s in all (data, features, training, evaluation)')
  if parallel.is_primary():
    _print_summary(res)
  return 0



if __name__ == '__main__':
  sys.exit(main())
