"""α/β sweep of the loss: `python -m cforce.sweep --config experiments/X.py --workdir DIR
[--alpha 0,1,10,100] [--beta 1.5,2.75,5] [--vmapped | --sequential | --speedup]`.

Every (α, β) grid point (flags, else config.sweep.alpha × config.sweep.beta) is trained with the run's
config otherwise unchanged. The points share data and architecture, so they train together as ONE
vmapped model: K parameter sets and optimizer states stacked on a leading axis, the same batches, one
jitted step with (α, β) as vmapped loss arguments. `--sequential` trains them one after the other with
the plain (un-vmapped) train step instead; `--speedup` does both, checks that they agree and prints the
measured speed-up, overall and per epoch after compilation (the sequential baseline may find its step
already compiled in the persistent cache, the K-wide vmapped step rarely).

On several devices (`train.devices`, 0 = every device JAX sees) the vmapped grid is spread over them:
the K axis of the stacked state and of (α, β) is sharded over a one-axis mesh, each device trains
its K / D points, and the batches are replicated. K is padded to a multiple of D with copies of the
last point, whose results are dropped.

The vmapped step pays off where one small model leaves the device idle (an accelerator, or a CPU
whose cores a small model's step does not fill), or where there are several devices to spread the
points over. On one CPU device a large model's step is compute-bound: K stacked models cost about K
single steps, and the K-wide step takes longer to compile. So by default (`auto_mode`) a sweep on a
single CPU device measures both ways (`measure_modes`: each step compiled and timed on one batch)
and trains the one whose predicted total is smaller; elsewhere it trains vmapped. `--vmapped` /
`--sequential` choose either, and `--speedup` trains both and reports the ratio.

Each point keeps the parameters of its best validation epoch (early stopping per point, exactly as
`cforce.train` would); its test MAE is measured with those. Writes:

  DIR/config.json      the resolved base config
  DIR/results.json     one row per point: alpha, beta, best_epoch, val_mae, test_mae, diverged; timing
                       (total, first epochs with compilation, steady seconds per epoch), the mesh,
                       the measured choice (by default on a CPU) and the speed-up (--speedup)
  DIR/results.md       the same as a markdown table
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import sys
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cforce import checkpoint as ckpt_lib
from cforce import experiment
from cforce import parallel
from cforce import training
from cforce.errors import ConfigError, cli_main, print_help_if_asked
from cforce.io import atomic_write_text, to_json


def grid_points(alphas: Sequence[float], betas: Sequence[float]) -> list[tuple[float, float]]:
  """The (α, β) grid in α-major order."""
  if not alphas or not betas:
    raise ConfigError('sweep: the α and β lists must not be empty')
  bad_a = [a for a in alphas if not (math.isfinite(float(a)) and float(a) >= 0)]
  bad_b = [b for b in betas if not (math.isfinite(float(b)) and float(b) > 0)]
  if bad_a:
    raise ConfigError(f'--alpha: the MSLE weight α must be ≥ 0, got {bad_a[0]:g}')
  if bad_b:
    raise ConfigError(f'--beta: the MSLE offset β must be > 0 N (log(|F| + β) needs it), got {bad_b[0]:g}')
  return [(float(a), float(b)) for a in alphas for b in betas]


def _masked_mae(pred: np.ndarray, batch: dict) -> tuple[np.ndarray, float]:
  """Per-model sum of |error| over valid steps (K,), and the number of valid values."""
  err = np.abs(pred - batch['force'][None]) * batch['mask'][None, ..., None]
  return err.reshape(len(pred), -1).sum(1), float(batch['mask'].sum() * 2)


def _split_mae(predict_k, params_k, data, indices, config) -> np.ndarray:
  """(K,) MAE of every model over the sequences in `indices`."""
  total, count = 0.0, 0.0
  for batch in experiment.batches_of(data, indices, config)[1]:
    s, c = _masked_mae(np.asarray(predict_k(params_k, batch)), batch)
    total, count = total + s, count + c
  return total / count


@dataclasses.dataclass(frozen=True)
class Programs:
  """The compiled pieces of one way of training a grid (built once, reused by every group).

  Per-model values carry a leading K axis on the host side in both ways; one by one, the device
  state stays un-stacked so the baseline runs exactly the trainer's step.
  """
  vmapped: bool
  groups: list[list[tuple[float, float]]]  # points trained together; vmapped: padded to the mesh
  step_k: Callable  # (states, batch, alphas (K,), betas (K,)) -> (states, losses (K,))
  predict_k: Callable  # (variables, batch) -> (K, B, T, 2)
  stacked: Callable  # device variables -> K-stacked
  start: Callable  # k -> the initial states of a group of k points
  epochs: int
  steps_per_epoch: int


def make_programs(config: ml_collections.ConfigDict, data: experiment.Data,
                  points: Sequence[tuple[float, float]], *, vmapped: bool) -> Programs:
  """The train/predict steps of the grid, vmapped (K points spread over `train.devices`) or one by one."""
  epochs, steps_per_epoch = training.duration(config, len(data.split.train))
  model = experiment.build_model(config)
  tx = training.make_optimizer(config, epochs * steps_per_epoch)
  _, first = experiment.batches_of(data, data.split.train[:1], config)
  stats = experiment.data_statistics(data, config)
  state0 = training.init_state(config, model, tx, next(first), stats, experiment.linear_start(data, config, stats))
  step = training.make_train_step(model, tx, config)
  predict = experiment.make_predict(model, config)
  if vmapped:
    mesh = parallel.make_mesh(config.train.devices)
    spread, whole = parallel.batch_sharding(mesh), parallel.replicated(mesh)
    # Every device trains the same number of points: pad with copies of the last one.
    groups = [list(points) + [points[-1]] * (-len(points) % mesh.size)]
    step_k = jax.jit(jax.vmap(step, in_axes=(0, None, 0, 0)), donate_argnums=0,
                     in_shardings=(spread, whole, spread, spread), out_shardings=(spread, spread))
    predict_k = jax.jit(jax.vmap(predict, in_axes=(0, None)), in_shardings=(spread, whole),
                        out_shardings=spread)

    def stacked(tree):
      return tree

    def start(k):
      return jax.device_put(
          jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x)] * k), state0), spread)
  else:
    groups = [[p] for p in points]
    step_1 = jax.jit(step, donate_argnums=0)
    predict_1 = jax.jit(predict)

    def step_k(state, batch, a, b):
      new, loss = step_1(state, batch, a[0], b[0])
      return new, loss[None]

    def predict_k(variables, batch):
      return predict_1(jax.tree_util.tree_map(lambda x: x[0], variables), batch)[None]

    def stacked(tree):
      return jax.tree_util.tree_map(lambda x: x[None], tree)

    def start(k):
      del k
      return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state0)
  return Programs(vmapped, groups, step_k, predict_k, stacked, start, epochs, steps_per_epoch)


def measure_modes(config: ml_collections.ConfigDict, data: experiment.Data,
                  points: Sequence[tuple[float, float]], *, repeats: int = 3) -> tuple[str, dict, Programs]:
  """Which way trains this grid faster here, by measurement: each way's step is compiled and run
  `repeats` more times on the first training batch, and the totals are predicted as
  compile + (steps per point) x (one vmapped step, or K single steps).

  Returns:
    (mode, measurement, programs): 'vmapped' or 'sequential'; {mode: {'compile_s', 'step_s',
    'predicted_s'}}; the chosen way's programs, already compiled, for `fit_grid`.
  """
  _, batches = experiment.batches_of(data, data.split.train, config, epoch=0)
  batch = next(batches)
  k = len(points)
  measured, programs = {}, {}
  for mode in ('sequential', 'vmapped'):
    progs = make_programs(config, data, points, vmapped=mode == 'vmapped')
    group = progs.groups[0]
    states = progs.start(len(group))
    alphas = jnp.array([a for a, _ in group], jnp.float32)
    betas = jnp.array([b for _, b in group], jnp.float32)
    times = []
    for _ in range(repeats + 1):
      t = time.perf_counter()
      states, loss = progs.step_k(states, batch, alphas, betas)
      jax.block_until_ready(loss)
      times.append(time.perf_counter() - t)
    step_s = float(np.median(times[1:]))
    steps = progs.epochs * progs.steps_per_epoch * (k if mode == 'sequential' else 1)
    measured[mode] = {'compile_s': times[0] - step_s, 'step_s': step_s,
                      'predicted_s': times[0] - step_s + steps * step_s}
    programs[mode] = progs
  mode = min(measured, key=lambda m: measured[m]['predicted_s'])
  return mode, measured, programs[mode]


def fit_grid(config: ml_collections.ConfigDict, data: experiment.Data,
             points: Sequence[tuple[float, float]], *, vmapped: bool = True,
             progress: bool = True, programs: Programs | None = None) -> tuple[list[dict], dict]:
  """Trains every (α, β) point (with `programs` from `make_programs`/`measure_modes` when given).

  Returns:
    (rows, timing): one dict per point (alpha, beta, best_epoch, val_mae, test_mae, diverged, params —
    the best-validation parameters as NumPy arrays); timing {'total_s', 'first_epochs_s' (the first
    epoch of every group, which includes compilation), 'steady_epoch_s' (seconds per later epoch,
    summed over groups)}.
  """
  t_start = time.time()
  first_epochs, steady = 0.0, 0.0
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  progs = programs or make_programs(config, data, points, vmapped=vmapped)
  vmapped = progs.vmapped
  groups, step_k, predict_k, stacked, start = (progs.groups, progs.step_k, progs.predict_k,
                                               progs.stacked, progs.start)
  epochs, steps_per_epoch = progs.epochs, progs.steps_per_epoch
  num_points = len(points)

  patience = config.train.early_stopping_patience
  results = []
  for group in groups:
    k = len(group)
    states = start(k)
    alphas = jnp.array([a for a, _ in group], jnp.float32)
    betas = jnp.array([b for _, b in group], jnp.float32)
    best_val = np.full(k, np.inf)
    best_epoch = np.zeros(k, int)
    bad = np.zeros(k, int)
    stopped = np.zeros(k, bool)
    diverged = np.zeros(k, bool)
    best_vars = jax.device_get(stacked(experiment.variables_of(states)))
    desc = f'{num_points} points vmapped' if vmapped else f'alpha={group[0][0]:g} beta={group[0][1]:g}'
    bar = tqdm(total=steps_per_epoch * epochs, desc=desc, unit='step', file=sys.stderr,
               disable=not progress, dynamic_ncols=True)
    t_group = time.time()
    epoch_ends = []
    for epoch in range(epochs):
      for batch in experiment.batches_of(data, data.split.train, config, epoch=epoch)[1]:
        states, loss = step_k(states, batch, alphas, betas)
        loss = np.asarray(loss)
        diverged |= ~np.isfinite(loss)
        bar.update(1)
        bar.set_postfix(epoch=epoch + 1, loss=np.array2string(loss, precision=4, max_line_width=60))
      if diverged.all():
        break
      variables = stacked(experiment.variables_of(states))
      if data.split.val:
        val = _split_mae(predict_k, variables, data, data.split.val, config)
      else:
        val = np.full(k, -float(epoch))
      improved = (val < best_val) & ~stopped & ~diverged
      if improved.any():
        host = jax.device_get(variables)
        best_vars = jax.tree_util.tree_map(
            lambda old, new: np.where(improved.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
            best_vars, host)
      best_val = np.where(improved, val, best_val)
      best_epoch = np.where(improved, epoch + 1, best_epoch)
      bad = np.where(improved, 0, bad + 1)
      if patience:
        stopped |= bad >= patience
      epoch_ends.append(time.time())
      if (stopped | diverged).all():
        break
    bar.close()
    if epoch_ends:
      first_epochs += epoch_ends[0] - t_group
      if len(epoch_ends) > 1:
        steady += (epoch_ends[-1] - epoch_ends[0]) / (len(epoch_ends) - 1)
    test = (_split_mae(predict_k, best_vars, data, data.split.test, config) if data.split.test
            else np.full(k, np.nan))
    for j, (a, b) in enumerate(group[:num_points] if vmapped else group):
      results.append({
          'alpha': a, 'beta': b, 'best_epoch': int(best_epoch[j]), 'diverged': bool(diverged[j]),
          'val_mae': float(best_val[j]) if data.split.val and not diverged[j] else float('nan'),
          'test_mae': float(test[j]) if not diverged[j] else float('nan'),
          'params': jax.tree_util.tree_map(lambda x, j=j: x[j], best_vars['params']),
      })
  return results, {'total_s': time.time() - t_start, 'first_epochs_s': first_epochs,
                   'steady_epoch_s': steady}


def results_table(rows: Sequence[dict]) -> str:
  lines = ['| α | β | best epoch | val MAE (N) | test MAE (N) |', '|---|---|---|---|---|']
  for r in rows:
    note = ' (diverged)' if r['diverged'] else ''
    lines.append(f'| {r["alpha"]:g} | {r["beta"]:g} | {r["best_epoch"]} | {r["val_mae"]:.4f} | '
                 f'{r["test_mae"]:.4f}{note} |')
  return '\n'.join(lines) + '\n'


def auto_mode(platform: str | None = None, num_devices: int | None = None) -> str:
  """How a sweep trains by default: 'measure' on a single CPU device (whether stacking the points
  pays depends on the model's size there; `measure_modes` picks), 'vmapped' on an accelerator or over
  several devices. `platform` and `num_devices` default to JAX's devices'."""
  platform = platform or jax.devices()[0].platform
  num_devices = len(jax.devices()) if num_devices is None else num_devices
  return 'measure' if platform == 'cpu' and num_devices == 1 else 'vmapped'


def run_sweep(config: ml_collections.ConfigDict, workdir: str | os.PathLike, *,
              alphas: Sequence[float] | None = None, betas: Sequence[float] | None = None,
              mode: str = 'auto') -> dict:
  """Trains the grid ('vmapped', 'sequential', 'both' to measure the speed-up, 'measure' to pick the
  faster of the first two by `measure_modes`, or 'auto' = `auto_mode()`) and writes DIR's results;
  returns {'mode', 'points', 'mesh', 'rows', 'timing_s', 'measured' (with 'measure'), 'speedup' and
  'max_abs_diff_val_mae' (with 'both')}."""
  if mode not in ('auto', 'measure', 'vmapped', 'sequential', 'both'):
    raise ConfigError("sweep mode: one of 'auto', 'measure', 'vmapped', 'sequential', 'both', "
                      f"got {mode!r}")
  config = experiment.resolve_config(config)
  mesh = parallel.make_mesh(config.train.devices)
  if mode == 'auto':
    mode = auto_mode(num_devices=mesh.size)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  ckpt_lib.save_config(workdir, config)
  points = grid_points(alphas if alphas is not None else config.sweep.alpha,
                       betas if betas is not None else config.sweep.beta)
  data = experiment.load_data(config)
  extra, programs = {}, None
  if mode == 'measure':
    t = time.time()
    mode, measured, programs = measure_modes(config, data, points)
    extra['measured'] = {**measured, 'chosen': mode, 'measure_s': time.time() - t}
  timing, rows = {}, {}
  for m in (('vmapped', 'sequential') if mode == 'both' else (mode,)):
    rows[m], timing[m] = fit_grid(config, data, points, vmapped=m == 'vmapped', programs=programs)
  main_rows = rows.get('vmapped') or rows['sequential']
  out = {'mode': mode, 'points': len(points), 'mesh': parallel.describe(mesh),
         'rows': [{k: v for k, v in r.items() if k != 'params'} for r in main_rows], 'timing_s': timing,
         **extra}
  if mode == 'both':
    out['speedup'] = timing['sequential']['total_s'] / timing['vmapped']['total_s']
    if timing['vmapped']['steady_epoch_s'] > 0:
      out['speedup_steady'] = timing['sequential']['steady_epoch_s'] / timing['vmapped']['steady_epoch_s']
    diffs = [abs(a['val_mae'] - b['val_mae']) for a, b in zip(rows['vmapped'], rows['sequential'])
             if math.isfinite(a['val_mae']) and math.isfinite(b['val_mae'])]
    out['max_abs_diff_val_mae'] = max(diffs) if diffs else float('nan')
  atomic_write_text(workdir / 'results.json', to_json(out, indent=2) + '\n')
  table = results_table(out['rows'])
  atomic_write_text(workdir / 'results.md', table)
  out['table'] = table
  return out


def _floats(text: str | None, flag: str) -> list[float] | None:
  if text is None:
    return None
  try:
    return [float(v) for v in text.split(',') if v.strip()]
  except ValueError:
    raise ConfigError(f'--{flag}: expected comma-separated numbers, got {text!r}') from None


@cli_main
def main(argv: Sequence[str] | None = None) -> int:
  from absl import flags  # pylint: disable=g-import-not-at-top
  from ml_collections import config_flags  # pylint: disable=g-import-not-at-top
  argv = list(sys.argv if argv is None else argv)
  fv = flags.FlagValues()
  holder = config_flags.DEFINE_config_file('config', None, 'experiment config file', flag_values=fv,
                                           sys_argv=argv)
  flags.DEFINE_string('workdir', None, 'output folder of the sweep', flag_values=fv)
  flags.DEFINE_string('alpha', None, 'comma-separated α values (default config.sweep.alpha)', flag_values=fv)
  flags.DEFINE_string('beta', None, 'comma-separated β values, N (default config.sweep.beta)', flag_values=fv)
  flags.DEFINE_boolean('sequential', False, 'train the points one by one (no vmap)', flag_values=fv)
  flags.DEFINE_boolean('vmapped', False, 'train the points as one vmapped model', flag_values=fv)
  flags.DEFINE_boolean('speedup', False, 'train both ways and report the vmap speed-up', flag_values=fv)
  print_help_if_asked(argv, fv, 'python -m cforce.sweep --config experiments/X.py --workdir DIR '
                      '[--alpha 0,1,10,100] [--beta 1.5,2.75,5] [--vmapped | --sequential | --speedup]')
  config = experiment.parse_config_flags(argv, fv, holder)
  if not fv.workdir:
    raise ConfigError('--workdir: required (the sweep output folder)')
  if fv.sequential + fv.speedup + fv.vmapped > 1:
    raise ConfigError('--vmapped, --sequential and --speedup exclude each other')
  experiment.enable_compilation_cache()
  mode = 'both' if fv.speedup else 'sequential' if fv.sequential else 'vmapped' if fv.vmapped else 'auto'
  out = run_sweep(config, fv.workdir, alphas=_floats(fv.alpha, 'alpha'), betas=_floats(fv.beta, 'beta'),
                  mode=mode)
  print(out['table'], end='')
  for m, t in out['timing_s'].items():
    print(f'{m}: {t["total_s"]:.1f} s for {out["points"]} points (first epochs, with compilation, '
          f'{t["first_epochs_s"]:.1f} s; then {t["steady_epoch_s"]:.2f} s per epoch)')
  if 'measured' in out:
    m = out['measured']
    print(f'chose {m["chosen"]} by measurement ({m["measure_s"]:.1f} s): predicted '
          + ', '.join(f'{k} {m[k]["predicted_s"]:.0f} s' for k in ('sequential', 'vmapped')))
  if 'speedup' in out:
    steady = out.get('speedup_steady', float('nan'))
    print(f'speed-up of the vmapped sweep for K={out["points"]}: {out["speedup"]:.2f}x overall, '
          f'{steady:.2f}x per epoch after compilation (goal ≥ {0.7 * out["points"]:.1f}x); '
          f'max |Δ val MAE| vmapped vs sequential: {out["max_abs_diff_val_mae"]:.2e} N')
  print(f'results: {pathlib.Path(fv.workdir) / "results.md"}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
