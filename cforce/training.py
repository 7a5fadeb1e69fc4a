"""Training of the Table-III force estimators, as library functions (`cforce.train` is the command).

  train(config, workdir) -> (state, data)   one run, resuming from DIR's latest checkpoint
  train_and_evaluate(config, workdir)       train, then evaluate the best checkpoint on the test split
  train_folds(config, workdir)              every cross-validation fold, mean ± std in DIR/cv.json

and their parts: the optimizer (`schedule`, `make_optimizer`), the run's length (`duration`), the state
before the first step (`init_state`, `load_backbone_weights`), the jitted step (`make_train_step`),
and the loop's named parts: `create_state` (fresh or resumed), `train_epoch`, `evaluate`, and the
host's bookkeeping of epochs, validation and early stopping (`new_progress`, `update_progress`),
checkpointed beside the device state.
The run directory's layout is in `cforce.train`.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys
import time
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from tqdm import tqdm

from cforce import checkpoint as ckpt_lib
from cforce import evaluation
from cforce import experiment
from cforce import lock
from cforce import losses
from cforce import parallel
from cforce.errors import CforceError, ConfigError
from cforce.io import atomic_write_text, to_json
from cforce.models import estimator
from cforce.models import features as features_lib

Batch = experiment.Batch
State = experiment.State


class NonFiniteLossError(CforceError):
  """The training loss became NaN or infinite."""


def schedule(config, total_steps: int) -> optax.Schedule:
  """The learning rate per step: optim.schedule 'constant' (the paper's), or 'warmup_cosine' — linear
  warm-up from 0 over optim.warmup_steps, then a cosine decay to 0 at `total_steps`."""
  o = config.optim
  lr = float(o.learning_rate)
  if o.schedule not in experiment.SCHEDULES:
    raise ConfigError(f'optim.schedule: must be one of {", ".join(map(repr, experiment.SCHEDULES))}, '
                      f'got {o.schedule!r}')
  if o.schedule == 'constant':
    return optax.constant_schedule(lr)
  warmup = int(min(o.warmup_steps, max(total_steps - 1, 0)))
  return optax.warmup_cosine_decay_schedule(0.0, lr, warmup_steps=warmup,
                                            decay_steps=max(total_steps, warmup + 1), end_value=0.0)


def make_optimizer(config, total_steps: int) -> optax.GradientTransformation:
  """Adam (AdamW with optim.weight_decay > 0) on `schedule`, after clipping the gradient's global norm
  at optim.clip_norm (0 = no clipping)."""
  o = config.optim
  lr = schedule(config, total_steps)
  wd = float(o.weight_decay)
  opt = (optax.adamw(lr, b1=o.b1, b2=o.b2, weight_decay=wd) if wd > 0
         else optax.adam(lr, b1=o.b1, b2=o.b2))
  clip = float(o.clip_norm)
  return optax.chain(optax.clip_by_global_norm(clip), opt) if clip > 0 else opt


def duration(config, num_train: int) -> tuple[int, int]:
  """(epochs, steps per epoch) of a run over `num_train` training sequences: train.steps when it is
  set (rounded up to whole epochs), else train.epochs."""
  per_epoch = -(-num_train // config.train.batch_size)
  steps = int(config.train.steps)
  epochs = -(-steps // per_epoch) if steps > 0 else int(config.train.epochs)
  return epochs, per_epoch


def init_state(config, model, tx: optax.GradientTransformation, batch: Batch,
               stats: Mapping[str, np.ndarray] | None = None,
               linear: Mapping[str, np.ndarray] | None = None) -> State:
  """The training state before the first step, a pure function of config.seed (and `stats`, `linear`).

  {'params', 'opt_state', 'step', 'rng'} plus
  'model_state': the estimator's `stats` collection (`stats`, e.g. from `data_statistics`, replacing
  its identity initialisation; entries the model does not read, such as the tip angle's for a
  flow-only network, are left out) and BatchNorm statistics when the model has any.
  `linear`: the linear path's starting kernel and bias (`experiment.linear_start`), else Flax's.
  """
  key = jax.random.PRNGKey(config.seed)
  k_params, k_dropout = jax.random.split(jax.random.fold_in(key, 0))
  # Jitted: an eager init of the scanned recurrent stacks runs op by op and takes far longer.
  init = jax.jit(lambda rngs, b: model.init(rngs, experiment.model_inputs(b, config.model), b['mask'], train=False))
  variables = init({'params': k_params, 'dropout': k_dropout}, batch)
  variables = dict(variables)
  params = variables.pop('params')
  if stats is not None:
    stats = {k: v for k, v in stats.items() if k in variables.get('stats', {})}
    ckpt_lib.check_same_tree(stats, variables.get('stats', {}), 'input statistics')
    variables['stats'] = {k: jnp.asarray(v, jnp.float32) for k, v in stats.items()}
  if linear is not None:
    start = {k: jnp.asarray(v, jnp.float32) for k, v in linear.items()}
    ckpt_lib.check_same_tree(start, params['geometry_skip'], 'linear path start')
    params = {**params, 'geometry_skip': start}
  if not config.model.backbone.frozen:
    params, variables = load_backbone_weights(config, params, variables)
  state = {
      'params': params, 'opt_state': tx.init(params), 'step': jnp.int32(0),
      'rng': jax.random.fold_in(key, 1),
  }
  if variables:
    state['model_state'] = variables
  return state


def load_backbone_weights(config, params: dict, model_state: dict) -> tuple[dict, dict]:
  """Fine-tuning: each stream's pretrained backbone variables put under `{modality}_backbone` of the
  estimator's params and batch_stats (left randomly initialised, with a loud warning, without weights).
  """
  params, model_state = dict(params), dict(model_state)
  for m in config.model.modalities:
    module = estimator.backbone(config.model, m)
    if not features_lib.weights_path(config.model, m):
      features_lib.warn_random_init(m, config.seed)
      continue  # the estimator's own random initialisation stays
    variables, _ = features_lib.backbone_variables(config.model, m, module, module.in_channels, 0, config.seed)
    name = f'{m}_backbone'
    ckpt_lib.check_same_tree(variables['params'], params[name], f'model.backbone weights for {m}')
    params[name] = jax.tree_util.tree_map(jnp.asarray, variables['params'])
    if 'batch_stats' in variables:
      stats = dict(model_state.get('batch_stats', {}))
      stats[name] = jax.tree_util.tree_map(jnp.asarray, variables['batch_stats'])
      model_state['batch_stats'] = stats
  return params, model_state


def make_train_step(model, tx: optax.GradientTransformation, config, telemetry: bool = False):
  """`step(state, batch, alpha, beta) -> (state, loss)`, un-jitted (jit it, or vmap then jit it).

  alpha and beta are traced scalars so one compiled step serves a whole α/β grid. With `telemetry`
  the step returns (state, loss, {'grad_norm', 'param_norm'}) too: the global norms of the step's
  gradient and of the updated parameters.
  """
  kind = config.loss.kind
  model_cfg = config.model

  def step(state: State, batch: Batch, alpha, beta):
    dropout_key = jax.random.fold_in(state['rng'], state['step'])
    model_state = state.get('model_state', {})
    inputs = experiment.model_inputs(batch, model_cfg)

    def loss_fn(params):
      variables = {'params': params, **model_state}
      if model_state:
        pred, new_ms = model.apply(variables, inputs, batch['mask'], train=True,
                                   rngs={'dropout': dropout_key}, mutable=list(model_state))
      else:
        pred, new_ms = model.apply(variables, inputs, batch['mask'], train=True,
                                   rngs={'dropout': dropout_key}), {}
      loss = losses.force_loss(pred, batch['force'], batch['mask'], kind=kind, alpha=alpha, beta=beta)
      return loss, new_ms

    (loss, new_ms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state['params'])
    updates, opt_state = tx.update(grads, state['opt_state'], state['params'])
    new = dict(state, params=optax.apply_updates(state['params'], updates), opt_state=opt_state,
               step=state['step'] + 1)
    if model_state:
      new['model_state'] = dict(new_ms)
    if telemetry:
      return new, loss, {'grad_norm': optax.tree.norm(grads), 'param_norm': optax.tree.norm(new['params'])}
    return new, loss

  return step


class _NoWriter:
  """The TensorBoard writer of a process other than 0: logs nothing."""

  def add_scalar(self, *args, **kwargs):
    pass

  def flush(self):
    pass

  def close(self):
    pass


# The fields of a metrics line that measure the machine, not the run: they differ between a run and its
# rerun or resumption, and only they may.
WALL_CLOCK_FIELDS = ('time_s', 'steps_per_s')


def _log(workdir: pathlib.Path, writer, record: dict) -> None:
  with open(workdir / 'metrics.jsonl', 'a') as f:
    f.write(to_json(record) + '\n')
  for k, v in record.items():
    if k not in ('epoch', 'step', 'devices', 'processes') and isinstance(v, (int, float)) and math.isfinite(v):
      writer.add_scalar(k, v, record['step'])
  writer.flush()


# Fields a resumed run may change (with allow_changes): they decide how long training goes on and what
# it logs, not what a step computes. With a warm-up + cosine schedule the length sets the schedule, so
# there it may not change either.
# The interval is fitted after training: a finished run rerun with other settings of these only
# evaluates again (and a finished cross-validation fold is evaluated again, not trained).
EVALUATION_FIELDS = ('interval.level', 'interval.method', 'interval.scale_fraction', 'interval.calibration',
                     'interval.crossfit_folds')
RESUMABLE = ('train.epochs', 'train.steps', 'train.evaluate', 'train.eval_every', 'train.log_train_mae',
             'train.keep_checkpoints', 'train.early_stopping_patience', 'train.devices', *EVALUATION_FIELDS)


def _flat(d: Mapping, prefix: str = '') -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, Mapping):
      out.update(_flat(v, f'{prefix}{k}.'))
    else:
      out[f'{prefix}{k}'] = v
  return out


def config_differences(saved: ml_collections.ConfigDict, config: ml_collections.ConfigDict) -> dict:
  """{field: (saved value, new value)} of every field where two configs differ, compared as their JSON.

  A field the saved config lacks counts as unchanged while the new config has it off (0, False, '',
  empty): cforce adds options that way, so runs saved before an option existed still resume.
  """
  a = _flat(json.loads(saved.to_json_best_effort()))
  b = _flat(json.loads(config.to_json_best_effort()))
  return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b))
          if a.get(k) != b.get(k) and not (k not in a and b[k] in (0, False, '', None, [], {}))}


def check_rerun(workdir: pathlib.Path, config: ml_collections.ConfigDict, allow_changes: bool) -> bool:
  """Compares `config` with the run's saved config.json, if any. Returns whether it must be rewritten.

  Raises ConfigError listing the differing fields — before anything is written — when they differ,
  unless every difference is in RESUMABLE and `allow_changes` is set.
  """
  if not (workdir / ckpt_lib.CONFIG_FILE).exists():
    return True
  diff = config_differences(ckpt_lib.load_config(workdir), config)
  if not diff:
    return False
  fixed = [k for k in diff if k not in RESUMABLE]
  if config.optim.schedule != 'constant':
    fixed += [k for k in ('train.epochs', 'train.steps') if k in diff]
  shown = '; '.join(f'{k}: {a!r} -> {b!r}' for k, (a, b) in list(diff.items())[:4])
  more = f' and {len(diff) - 4} more' if len(diff) > 4 else ''
  if fixed:
    raise ConfigError(f'{workdir}: this run was trained with another config ({shown}{more}); '
                      'a run directory is one experiment: use a new --workdir')
  if not allow_changes:
    raise ConfigError(f'{workdir}: the config differs from the run\'s ({shown}{more}); these fields may change '
                      'on resume: pass --allow_changes to resume with them, or use a new --workdir')
  print(f'cforce: resuming {workdir} with changed {", ".join(diff)}', file=sys.stderr)
  return True


def _truncate_log(workdir: pathlib.Path, epoch: int) -> None:
  """Drops metrics.jsonl lines after `epoch` (the restored checkpoint's): an epoch whose line was
  written but whose checkpoint was not is trained and logged again, once."""
  path = workdir / 'metrics.jsonl'
  if not path.exists():
    return
  lines = path.read_text().splitlines()
  keep = []
  for line in lines:
    try:
      if int(json.loads(line)['epoch']) <= epoch:
        keep.append(line)
    except (ValueError, KeyError, TypeError):
      continue  # a line cut short by a kill
  if len(keep) != len(lines):
    atomic_write_text(path, ''.join(l + '\n' for l in keep))


def train(config: ml_collections.ConfigDict, workdir: str | os.PathLike,
          data: experiment.Data | None = None, allow_changes: bool = False) -> tuple[State, experiment.Data]:
  """Trains (or resumes) one run; returns the final state and the data it used.

  A rerun on an existing run directory must bring the same config, or one that differs only in
  RESUMABLE fields with `allow_changes` (see `check_rerun`).
  """
  workdir = pathlib.Path(workdir)
  if workdir.exists() and not workdir.is_dir():
    raise ConfigError(f'{workdir}: is a file, not a run directory')
  workdir.mkdir(parents=True, exist_ok=True)
  if not parallel.is_primary():  # process 0 holds the run directory's lock for the whole job
    return _train(config, workdir, data, allow_changes)
  with lock.exclusive(workdir / lock.LOCK_NAME, 'run directory'):
    return _train(config, workdir, data, allow_changes)


# --------------------------------------------------------------------------------------------------
# Progress: the host's bookkeeping of a run (epochs done, validation, early stopping), checkpointed
# beside the device state under the same names as before it moved to the host.

PROGRESS = {'epoch': np.int32, 'epoch_logged': np.int32, 'best_val': np.float32, 'bad_epochs': np.int32,
            'stopped': np.int32}


def new_progress() -> dict:
  """The bookkeeping before the first epoch: epochs trained and logged, the best validation MAE so
  far, the epochs since it improved, and whether early stopping has ended the run."""
  return {'epoch': 0, 'epoch_logged': 0, 'best_val': float('inf'), 'bad_epochs': 0, 'stopped': False}


def _progress_arrays(progress: Mapping) -> dict:
  return {k: np.asarray(progress[k], dtype) for k, dtype in PROGRESS.items()}


def update_progress(progress: Mapping, val: float, epoch: int, patience: int) -> tuple[dict, bool]:
  """The bookkeeping after validating at the end of `epoch` (1-based): (new progress, improved)."""
  since = epoch - int(progress['epoch_logged'])
  improved = val < float(progress['best_val'])
  bad = 0 if improved else int(progress['bad_epochs']) + since
  return {'epoch': epoch, 'epoch_logged': epoch, 'best_val': min(val, float(progress['best_val'])),
          'bad_epochs': bad, 'stopped': bool(patience) and bad >= patience}, improved


# --------------------------------------------------------------------------------------------------
# The parts of a run.


INIT_STATS = ('source', 'data')
INIT_LINEAR = ('source', 'refit')


def warm_start(config, state: State, model, tx, batch: Batch, data: experiment.Data | None = None) -> State:
  """A fresh `state` whose parameters (and, with train.init_stats 'source', standardisation and
  BatchNorm statistics) are those of the run at train.init_from; the optimiser starts afresh.

  With train.init_linear 'refit' the linear path (model.geometry_skip) is refitted on `data`'s
  training split under the statistics the run uses, as a grouped-CV ridge fit of its change from
  the source's (`experiment.linear_start` with `prior`): on a rig whose catheter answers a force with
  another deflection the readout of the deflection changes most, and a few recordings fix a linear
  map in closed form better than a few hundred steps move it, while the shrinkage keeps one or two
  recordings from throwing the source's away.

  Raises CheckpointError naming the source when it is not a run or holds another network."""
  src = pathlib.Path(config.train.init_from)
  if config.train.init_stats not in INIT_STATS:
    raise ConfigError(f"train.init_stats: {config.train.init_stats!r} is not one of {', '.join(INIT_STATS)}")
  init_linear = config.train.get('init_linear', 'source')
  if init_linear not in INIT_LINEAR:
    raise ConfigError(f"train.init_linear: {init_linear!r} is not one of {', '.join(INIT_LINEAR)}")
  src_config = ckpt_lib.load_config(src)
  b, sb = config.model.backbone, src_config.model.backbone
  if b.frozen and not b.weights and src_config.seed != config.seed:
    raise ConfigError(f'train.init_from: {src} was trained on the features of a random backbone drawn '
                      f'with seed {src_config.seed}; this run draws it with seed {config.seed}: use --config.seed='
                      f'{src_config.seed}')
  if (b.frozen, b.weights, b.get('weights_flow', '')) != (sb.frozen, sb.weights, sb.get('weights_flow', '')):
    raise ConfigError(f'train.init_from: {src} has other backbone settings (model.backbone.frozen/weights)')
  checkpoint = config.train.init_checkpoint
  checkpoint = int(checkpoint) if str(checkpoint).isdigit() else str(checkpoint)
  variables, step = experiment.restore_variables(src, config, model, batch, checkpoint)
  variables = dict(variables)
  params = variables.pop('params')
  model_state = dict(state.get('model_state', {}))
  for k, v in variables.items():
    if k != 'stats' or config.train.init_stats == 'source':
      model_state[k] = v
  what = ('its standardisation statistics' if config.train.init_stats == 'source' else
          "standardisation statistics re-estimated on this run's training split")
  if init_linear == 'refit':
    if 'geometry_skip' not in params or data is None or 'stats' not in model_state:
      raise ConfigError('train.init_linear=refit: the network has no linear path to refit '
                        '(model.geometry_skip and model.standardize)')
    stats = {k: np.asarray(v) for k, v in model_state['stats'].items()}
    linear = experiment.linear_start(data, config, stats, prior=jax.device_get(params['geometry_skip']))
    params = {**params, 'geometry_skip': {k: jnp.asarray(v, jnp.float32) for k, v in linear.items()}}
    what += ", the linear path refitted on this run's training split"
  print(f'cforce: starting from {src} (step {step}): its parameters, {what}', file=sys.stderr)
  out = {**state, 'params': params, 'opt_state': tx.init(params)}
  if model_state:
    out['model_state'] = model_state
  return out


def create_state(config, workdir: pathlib.Path, model, tx, data: experiment.Data, ckpts) -> tuple[State, dict]:
  """(device state, progress): the latest checkpoint's; else fresh, or started from train.init_from."""
  _, first = experiment.batches_of(data, data.split.train[:1], config)
  batch = next(first)
  stats = experiment.data_statistics(data, config)
  resuming = ckpts.latest_step() is not None
  linear = None if config.train.init_from else experiment.linear_start(data, config, stats)
  state = init_state(config, model, tx, batch, stats, linear)
  if config.train.init_from and not resuming:
    state = warm_start(config, state, model, tx, batch, data)
  progress = new_progress()
  if resuming:
    saved, step = ckpts.restore({**state, **_progress_arrays(progress)}, 'latest')
    state = {k: v for k, v in saved.items() if k not in PROGRESS}
    progress = {k: (bool(saved[k]) if k == 'stopped' else PROGRESS[k](saved[k]).item()) for k in PROGRESS}
    print(f'cforce: resuming {workdir} from step {step} (epoch {progress["epoch"]})', file=sys.stderr)
  return state, progress


def train_epoch(step_fn, state: State, data: experiment.Data, config, epoch: int, *, mesh, rows, alpha, beta,
                bar, workdir: pathlib.Path, ckpts) -> tuple[State, dict]:
  """One epoch of steps: (state, {'losses', 'grad_norms', 'param_norm', 'seconds'}). A non-finite loss
  stops the run with one line naming the last good checkpoint."""
  start, losses, grad_norms, param_norm = time.time(), [], [], float('nan')
  for batch in experiment.batches_of(data, data.split.train, config, epoch=epoch, rows=rows)[1]:
    state, loss, telemetry = step_fn(state, parallel.shard_batch(batch, mesh), alpha, beta)
    loss = float(loss)
    if not math.isfinite(loss):
      last = ckpts.latest_step()
      kept = f'the last good checkpoint is step {last}' if last is not None else 'no checkpoint was written'
      raise NonFiniteLossError(f'{workdir}: training loss is {loss} at step {int(state["step"])} '
                               f'(epoch {epoch + 1}); stopped, {kept}')
    losses.append(loss)
    grad_norms.append(float(telemetry['grad_norm']))
    param_norm = float(telemetry['param_norm'])
    bar.update(1)
    bar.set_postfix(epoch=epoch + 1, loss=f'{loss:.4f}')
  return state, {'losses': losses, 'grad_norms': grad_norms, 'param_norm': param_norm,
                 'seconds': time.time() - start}


def evaluate(predict_fn, state: State, data: experiment.Data, config) -> dict:
  """The MAE of the training split (train.log_train_mae) and the validation metrics, N."""
  variables = experiment.variables_of(state)
  if jax.process_count() > 1:  # each process validates on its own device, without collectives
    variables = parallel.local_copy(variables)
  out = {}
  if config.train.log_train_mae:
    out['train_mae'] = experiment.split_metrics(
        experiment.predict_sequences(predict_fn, variables, data, data.split.train, config), data, data.split.train)['mae']
  if data.split.val:
    vm = experiment.split_metrics(experiment.predict_sequences(predict_fn, variables, data, data.split.val, config),
                                  data, data.split.val)
    out.update(val_mae=vm['mae'], val_mse=vm['mse'], val_rmse=vm['rmse'])
  return out


def _train(config, workdir: pathlib.Path, data, allow_changes: bool) -> tuple[State, experiment.Data]:
  """The body of `train`, run under the run directory's lock."""
  # --- mesh, run directory, data
  mesh = parallel.make_mesh(int(config.train.devices))
  parallel.check_batch_size(int(config.train.batch_size), mesh)  # before anything is written
  primary = parallel.is_primary()
  if check_rerun(workdir, config, allow_changes) and primary:
    ckpt_lib.save_config(workdir, config)
  # Process 0 builds what is missing (dataset, feature cache) before the others read it.
  with parallel.primary_first('cforce-data'):
    data = data or experiment.load_data(config)
  if primary and data.info.get('params') and not (workdir / 'preprocess.json').exists():
    # What cforce.stream must do to a live frame to feed this run exactly what training saw.
    atomic_write_text(workdir / 'preprocess.json', json.dumps(data.info['params'], indent=2) + '\n')
  if not data.split.train:
    raise ConfigError(f'{config.data.dir}: the {config.data.split} split leaves no training sequence')

  # --- model, optimizer, state
  epochs, steps_per_epoch = duration(config, len(data.split.train))
  model, tx = experiment.build_model(config), make_optimizer(config, epochs * steps_per_epoch)
  learning_rate = schedule(config, epochs * steps_per_epoch)
  ckpts = ckpt_lib.Checkpoints(workdir, keep=config.train.keep_checkpoints)
  state, progress = create_state(config, workdir, model, tx, data, ckpts)
  if primary:
    _truncate_log(workdir, int(progress['epoch_logged']))
  where = parallel.describe(mesh)
  state = parallel.replicate(parallel.agree(state), mesh)

  # --- the update step: one jit over the mesh, the state replicated, batches split along sequences
  step_fn = jax.jit(make_train_step(model, tx, config, telemetry=True), donate_argnums=0,
                    in_shardings=(parallel.replicated(mesh), parallel.batch_sharding(mesh),
                                  parallel.replicated(mesh), parallel.replicated(mesh)),
                    out_shardings=(parallel.replicated(mesh),) * 3)
  predict_fn = jax.jit(experiment.make_predict(model, config))
  alpha, beta = jnp.float32(config.loss.alpha), jnp.float32(config.loss.beta)
  every = max(1, int(config.train.eval_every))

  # --- logging: on resume, TensorBoard hides what the previous process logged after the checkpoint
  # it resumes from (those steps are trained again), as the metrics log is truncated to it.
  resumed = int(state['step'])
  from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top  (0.3 s, with Cloud Storage)
  writer = (SummaryWriter(str(workdir / 'tensorboard'), purge_step=resumed + 1 if resumed else None)
            if primary else _NoWriter())
  rows = parallel.process_rows(int(config.train.batch_size)) if jax.process_count() > 1 else None
  bar = tqdm(total=steps_per_epoch * epochs, initial=resumed, unit='step',
             desc=config.model.name, file=sys.stderr, dynamic_ncols=True, disable=not primary)

  # --- the loop: epochs of steps; every `every` epochs (and after the last) evaluate, log, checkpoint
  interval = None
  try:
    for epoch in range(int(progress['epoch']), epochs):
      if progress['stopped']:
        break
      if interval is None:  # the first epoch since the last log line
        interval = {'start': time.time(), 'losses': [], 'grad_norms': [], 'seconds': 0.0}
      state, stats = train_epoch(step_fn, state, data, config, epoch, mesh=mesh, rows=rows, alpha=alpha,
                                 beta=beta, bar=bar, workdir=workdir, ckpts=ckpts)
      for k in ('losses', 'grad_norms'):
        interval[k] += stats[k]
      interval['seconds'] += stats['seconds']
      progress = {**progress, 'epoch': epoch + 1}
      if (epoch + 1) % every and epoch + 1 < epochs:
        continue
      n = len(interval['losses'])
      record = {'epoch': epoch + 1, 'step': int(state['step']),
                'train_loss': sum(interval['losses']) / max(n, 1),
                'learning_rate': float(learning_rate(max(int(state['step']) - 1, 0))),
                'grad_norm': float(np.mean(interval['grad_norms'])) if n else float('nan'),
                'param_norm': stats['param_norm'],
                'steps_per_s': n / interval['seconds'] if interval['seconds'] > 0 else float('nan'),
                'devices': where['devices'], 'processes': where['processes']}
      record.update(evaluate(predict_fn, state, data, config))
      val = record['val_mae'] if data.split.val else -float(epoch)  # no validation: the latest is the best
      progress, improved = update_progress(progress, val, epoch + 1, config.train.early_stopping_patience)
      record['time_s'] = time.time() - interval['start']
      interval = None
      if primary:
        _log(workdir, writer, record)  # before the checkpoint: a kill between the two repeats this epoch
      ckpts.save(int(state['step']), {**state, **_progress_arrays(progress)}, metrics={'val_mae': float(val)},
                 is_best=improved)
      bar.set_postfix(epoch=epoch + 1, loss=f'{record["train_loss"]:.4f}',
                      val_mae=f'{record.get("val_mae", float("nan")):.4f}')
      if progress['stopped']:
        print(f'cforce: early stopping after epoch {epoch + 1} (no val MAE improvement in '
              f'{config.train.early_stopping_patience})', file=sys.stderr)
  finally:
    bar.close()
    writer.close()
    ckpts.close()
  return {**state, **_progress_arrays(progress)}, data


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike,
                       allow_changes: bool = False) -> dict:
  """Trains one run (resuming when DIR has checkpoints) and evaluates its best checkpoint on the test
  split (when train.evaluate). Returns {'workdir', 'step', 'epochs', 'best_val_mae', 'test': metrics}."""
  config = experiment.resolve_config(config)
  state, data = train(config, workdir, allow_changes=allow_changes)
  out = {'workdir': str(workdir), 'step': int(state['step']), 'epochs': int(state['epoch']),
         'best_val_mae': float(state['best_val']) if data.split.val else float('nan')}
  if config.train.evaluate and jax.process_count() == 1:
    out['test'] = evaluation.evaluate(workdir, checkpoint='best', split='test', data=data)
  elif config.train.evaluate and parallel.is_primary():
    print(f'cforce: a multi-process run is evaluated afterwards, in one process: python -m cforce.evaluate '
          f'--workdir {workdir}', file=sys.stderr)
  return out


def train_folds(config: ml_collections.ConfigDict, workdir: str | os.PathLike, allow_changes: bool = False,
                folds: Sequence[int] | None = None, progress: str = '') -> dict:
  """Cross-validation: each fold of data.num_folds (or those in `folds`) trained in DIR/fold<k> and
  evaluated on its test sequences; mean ± std in DIR/cv.json.

  DIR/cv.json is rewritten after every fold, so a rerun reads the folds already finished (with an
  unchanged config) instead of training them again; a finished fold whose row an earlier version of
  the evaluation wrote (`evaluation.VERSION`), or whose config differs only in EVALUATION_FIELDS, is
  evaluated again. Each row holds the fold's test MAE,
  MSE, RMSE, per-axis MAE, the baselines' MAE, the interval's coverage and widths at its nominal
  level (per axis), the fold's wall time (s, training and evaluation) and the evaluation's version.
  """
  workdir = pathlib.Path(workdir)
  ks = list(range(config.data.num_folds)) if folds is None else [int(k) for k in folds]
  done = {}
  if (workdir / 'cv.json').is_file():
    try:
      done = {int(r['fold']): r for r in json.loads((workdir / 'cv.json').read_text()).get('folds', [])}
    except (ValueError, KeyError, TypeError, AttributeError):
      done = {}  # unreadable: every fold is trained (each resumes from its own checkpoints)
  rows = []
  for k in ks:
    c = ml_collections.ConfigDict(config.to_dict())
    c.data.split, c.data.fold, c.train.evaluate = 'kfold', k, True
    fold_dir = workdir / f'fold{k}'
    resolved = experiment.resolve_config(c)
    diff = (config_differences(ckpt_lib.load_config(fold_dir), resolved)
            if k in done and (fold_dir / ckpt_lib.CONFIG_FILE).is_file() else None)
    if diff is not None and set(diff) <= set(EVALUATION_FIELDS):
      if not diff and done[k].get('evaluation', 1) == evaluation.VERSION:
        rows.append(done[k])
        continue
      # Trained as asked, but evaluated by code that reported otherwise or with other interval
      # settings: evaluated again, not trained.
      why = (f'with changed {", ".join(diff)}' if diff
             else f'its row in {workdir / "cv.json"} is from an earlier evaluation')
      print(f'cforce: {progress + " " if progress else ""}fold {k + 1}/{config.data.num_folds}: trained, '
            f'evaluated again ({why})', file=sys.stderr, flush=True)
      if diff:
        ckpt_lib.save_config(fold_dir, resolved)
      rows.append(_cv_row(k, evaluation.evaluate(fold_dir, checkpoint='best', split='test'), done[k]['wall_s']))
    else:
      if progress:
        print(f'cforce: {progress} fold {k + 1}/{config.data.num_folds}', file=sys.stderr, flush=True)
      t0 = time.time()
      res = train_and_evaluate(c, fold_dir, allow_changes=allow_changes)
      rows.append(_cv_row(k, res['test'], time.time() - t0))
    atomic_write_text(workdir / 'cv.json', to_json(_fold_summary(rows), indent=2) + '\n')
  summary = _fold_summary(rows)
  atomic_write_text(workdir / 'cv.json', to_json(summary, indent=2) + '\n')
  return summary


def _cv_row(k: int, t: dict, wall_s: float) -> dict:
  """Fold k's row of cv.json from its test metrics `t` (`evaluation.evaluate`)."""
  return {'fold': k, **{m: t[m] for m in ('mae', 'mse', 'rmse')},
          **{f'{a}_mae': t[a]['mae'] for a in ('x', 'z')},
          **{f'{b}_mae': t['baselines'][b]['mae'] for b in t['baselines']},
          **_interval_row(t), 'wall_s': float(wall_s), 'evaluation': evaluation.VERSION}


def _interval_row(t: dict) -> dict:
  """A fold's interval at its nominal level: coverage, mean width and the narrowest constant band
  of that coverage, per axis (nothing when the run has no interval)."""
  iv = t.get('interval')
  if not iv:
    return {}
  key = str(float(iv['level']))
  return {f'{a}_{m}': iv['coverage'][a][key][m] for a in ('x', 'z')
          for m in ('coverage', 'mean_width', 'constant_width')}


def _fold_summary(rows: list[dict]) -> dict:
  summary = {'folds': rows}
  for m in [k for k in rows[0] if k not in ('fold', 'evaluation') and all(k in r for r in rows)]:
    v = np.array([r[m] for r in rows], np.float64)
    summary[m] = {'mean': float(v.mean()), 'std': float(v.std(ddof=1)) if len(v) > 1 else 0.0}
  return summary
