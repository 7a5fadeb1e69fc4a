"""Training of the Table-III force estimators: `python -m cforce.train --config experiments/X.py --workdir DIR`.

`train_and_evaluate(config, workdir)` is the whole run as a library function; `main` only parses flags.
The run directory DIR holds everything the run writes:

  DIR/config.json          the resolved config (evaluate and resume read it back)
  DIR/checkpoints/latest/  the last `train.keep_checkpoints` epochs (cforce.checkpoint)
  DIR/checkpoints/best/    the epoch with the lowest validation MAE
  DIR/metrics.jsonl        one JSON object per epoch: epoch, step, train_loss, val_mae, val_rmse, ...
  DIR/tensorboard/         the same scalars as TensorBoard event files
  DIR/eval/                the test-split evaluation when training ends (cforce.evaluate)

Running the same command again resumes from the latest checkpoint: same step, same parameters, and the
same batches from there on (an epoch's batch order is a pure function of (seed, epoch)). A NaN or
infinite loss stops the run at once with one line naming the step (exit 2); the checkpoints of the
epochs before it stay as they were.

`--folds` trains every cross-validation fold (data.split='kfold') in DIR/fold<k> and reports the mean ±
std of the test metrics in DIR/cv.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from typing import Any, Callable, Mapping, Sequence

from absl import flags
import jax
import jax.numpy as jnp
import ml_collections
from ml_collections import config_flags
import numpy as np
import optax
from tensorboardX import SummaryWriter
from tqdm import tqdm

from cforce import baselines as baselines_lib
from cforce import checkpoint as ckpt_lib
from cforce import losses
from cforce import metrics as metrics_lib
from cforce import prepare as prepare_lib
from cforce.data import dataset
from cforce.models import features as features_lib
from cforce.data import pipeline
from cforce.data import recording
from cforce.data import sim
from cforce.errors import CforceError, ConfigError, cli_main, print_help_if_asked
from cforce.models import estimator
from cforce.models import resnet
from cforce.io import atomic_write_text

Batch = dict[str, np.ndarray]
State = dict[str, Any]


class NonFiniteLossError(CforceError):
  """The training loss became NaN or infinite."""


# --------------------------------------------------------------------------------------------------
# Config.


def resolve_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A copy with derived paths filled in (absolute) and the fields the trainer reads checked.

  Empty data.raw_dir / data.dir / data.features_dir get their defaults (see cforce.configs).
  Raises ConfigError naming the first bad field.
  """
  c = ml_collections.ConfigDict(config.to_dict())
  d = c.data
  tag = f'{d.sim_preset}-seed{d.sim_seed}' + (f'-n{d.sim_num_sequences}' if d.sim_num_sequences else '')
  if not d.raw_dir:
    d.raw_dir = os.path.join('data', 'raw', tag)
  if not d.dir:
    d.dir = os.path.join('data', 'prepared', f'{tag}-s{d.image_size}')
  if not d.features_dir:
    d.features_dir = os.path.join(d.dir, 'features')
  for k in ('raw_dir', 'dir', 'features_dir'):
    d[k] = os.path.abspath(d[k])
  checks = [
      ('model.name', c.model.name in estimator.NETWORKS, f'one of {", ".join(estimator.NETWORKS)}'),
      ('loss.kind', c.loss.kind in losses.KINDS, f'one of {losses.KINDS}'),
      ('data.split', d.split in ('paper', 'kfold'), "'paper' or 'kfold'"),
      ('train.batch_size', c.train.batch_size >= 1, '≥ 1'),
      ('train.epochs', c.train.epochs >= 1, '≥ 1'),
      ('optim.learning_rate', c.optim.learning_rate > 0, '> 0'),
      ('data.flow_stack', d.flow_stack >= 1, '≥ 1'),
  ]
  for field, ok, want in checks:
    if not ok:
      raise ConfigError(f'{field}: must be {want}')
  return c


# --------------------------------------------------------------------------------------------------
# Input.


def ensure_dataset(data_cfg: ml_collections.ConfigDict) -> pathlib.Path:
  """The prepared dataset at data.dir, built on demand.

  When data.dir holds no complete dataset: simulate recordings into data.raw_dir (if that holds
  none) with the `sim_preset`, `sim_seed` and `sim_num_sequences` of the config, then prepare them at
  `image_size` with `flow_stack`, TV-L1 at `flow_scale` of the frame resolution.
  """
  out = pathlib.Path(data_cfg.dir)
  if dataset.is_complete(out):
    return out
  raw = pathlib.Path(data_cfg.raw_dir)
  if not (raw.is_dir() and recording.list_recordings(raw)):
    print(f'cforce: no recordings in {raw}; simulating the {data_cfg.sim_preset!r} preset '
          f'(seed {data_cfg.sim_seed}) there', file=sys.stderr, flush=True)
    sim.simulate_dataset(raw, data_cfg.sim_num_sequences or None, data_cfg.sim_seed, data_cfg.sim_preset)
  print(f'cforce: preparing {raw} into {out} (image size {data_cfg.image_size})', file=sys.stderr,
        flush=True)
  prepare_lib.prepare(raw, out, image_size=data_cfg.image_size, flow_stack=data_cfg.flow_stack,
                  flow_scale=data_cfg.flow_scale, tvl1_params=dict(data_cfg.get('tvl1', {})))
  return out


@dataclasses.dataclass
class Data:
  """A dataset ready for batching.

  items: per-sequence model inputs (`pipeline.sequence_inputs`): cached features when the backbone is
    frozen, else the examples themselves with `prepare` turning one into inputs per batch.
  """
  examples: list[dict[str, Any]]
  split: pipeline.Split
  items: Sequence[Mapping[str, np.ndarray]]
  prepare: Callable[[Mapping[str, np.ndarray]], dict[str, np.ndarray]] | None
  info: dict[str, Any]

  @property
  def lengths(self) -> list[int]:
    return [int(e['length']) for e in self.examples]


def load_data(config: ml_collections.ConfigDict) -> Data:
  """Reads (building if needed) the dataset, splits it and, for a frozen backbone, its features."""
  data_dir = ensure_dataset(config.data)
  examples = dataset.read_all(data_dir)
  info = dataset.dataset_info(data_dir)
  split = pipeline.make_split(examples, config.data, config.seed)
  mods = tuple(config.model.modalities)
  geometry = bool(config.model.get('use_geometry', False))
  if config.model.backbone.frozen:
    feats = features_lib.load_or_compute(examples, info=info, model_cfg=config.model,
                                     flow_stack=config.data.flow_stack,
                                     cache_dir=config.data.features_dir, seed=config.seed)
    items = [pipeline.sequence_inputs(e, mods, features={m: feats[m][i] for m in mods}, geometry=geometry)
             for i, e in enumerate(examples)]
    return Data(examples, split, items, None, info)

  def prepare(example):
    return pipeline.sequence_inputs(example, mods, flow_stack=config.data.flow_stack, geometry=geometry)

  return Data(examples, split, examples, prepare, info)


def data_statistics(data: Data, config) -> dict[str, np.ndarray] | None:
  """The estimator's `stats` collection from the training split (None when model.standardize is off):
  tip angle and force always, cached features of a frozen backbone per modality, the shape moments
  (model.use_geometry) and their history (model.geometry_history). `init_state` keeps the ones the
  model reads."""
  if not config.model.get('standardize', False):
    return None
  model_cfg = config.model
  keys = tuple(model_cfg.modalities) if model_cfg.backbone.frozen else ()
  geometry = bool(model_cfg.get('use_geometry', False))
  if geometry:
    keys += ('geometry',)
  history_of = ()
  if model_cfg.get('geometry_history', False):
    history_of = ('geometry',) * geometry + ('angle',) * bool(model_cfg.use_angle)
  items = data.items
  if data.prepare is not None:  # images: only angle, force (and moments) are needed, no flow stacking
    items = {i: pipeline.sequence_inputs(data.examples[i], (), geometry=geometry) for i in data.split.train}
  return pipeline.input_statistics(items, data.split.train, keys, history_of=history_of)


def batches_of(data: Data, indices: Sequence[int], config, *, epoch: int | None = None):
  """Padded batches of `indices`: shuffled (and length-bucketed) for a training epoch when `epoch`
  is given, in order otherwise. In a training epoch with train.window = W > 0 every sequence is cut
  to a random window of W consecutive frames (`pipeline.random_windows`)."""
  prepare = data.prepare
  if epoch is None:
    order = [list(indices[s:s + config.train.batch_size])
             for s in range(0, len(indices), config.train.batch_size)]
  else:
    order = pipeline.epoch_batches(indices, config.train.batch_size, seed=config.seed, epoch=epoch,
                                   lengths=data.lengths, bucket_batches=config.data.bucket_batches)
    window = int(config.train.get('window', 0))
    if window > 0:
      prepare = pipeline.random_windows(window, seed=config.seed, epoch=epoch, prepare=data.prepare)
  return order, pipeline.iterate_batches(data.items, order, config.train.batch_size,
                                         config.data.pad_multiple, prepare)


# --------------------------------------------------------------------------------------------------
# Model and optimizer.


def build_model(config):
  return estimator.build(config.model)


def model_inputs(batch: Mapping[str, jnp.ndarray], model_cfg) -> dict[str, jnp.ndarray]:
  """The estimator's `inputs` from a batch: features as they are, uint8 images normalised."""
  out = {'angle': batch['angle']}
  if 'geometry' in batch:
    out['geometry'] = batch['geometry']
  for m in model_cfg.modalities:
    x = batch[m]
    if not model_cfg.backbone.frozen:
      kind = model_cfg.backbone.normalization_shape if m == 'shape' else model_cfg.backbone.normalization_flow
      x = resnet.normalize(x, kind)
    out[m] = x
  return out


def schedule(config, total_steps: int) -> optax.Schedule:
  """The learning rate per step: optim.schedule 'constant' (the paper's), or 'warmup_cosine' — linear
  warm-up from 0 over optim.warmup_steps, then a cosine decay to 0 at `total_steps`."""
  o = config.optim
  lr = float(o.learning_rate)
  if o.get('schedule', 'constant') == 'constant':
    return optax.constant_schedule(lr)
  warmup = int(min(o.get('warmup_steps', 0), max(total_steps - 1, 0)))
  return optax.warmup_cosine_decay_schedule(0.0, lr, warmup_steps=warmup,
                                            decay_steps=max(total_steps, warmup + 1), end_value=0.0)


def make_optimizer(config, total_steps: int) -> optax.GradientTransformation:
  """Adam (AdamW with optim.weight_decay > 0) on `schedule`, after clipping the gradient's global norm
  at optim.clip_norm (0 = no clipping)."""
  o = config.optim
  lr = schedule(config, total_steps)
  wd = float(o.get('weight_decay', 0.0))
  opt = (optax.adamw(lr, b1=o.b1, b2=o.b2, weight_decay=wd) if wd > 0
         else optax.adam(lr, b1=o.b1, b2=o.b2))
  clip = float(o.get('clip_norm', 0.0))
  return optax.chain(optax.clip_by_global_norm(clip), opt) if clip > 0 else opt


def duration(config, num_train: int) -> tuple[int, int]:
  """(epochs, steps per epoch) of a run over `num_train` training sequences: train.steps when it is
  set (rounded up to whole epochs), else train.epochs."""
  per_epoch = -(-num_train // config.train.batch_size)
  steps = int(config.train.get('steps', 0))
  epochs = -(-steps // per_epoch) if steps > 0 else int(config.train.epochs)
  return epochs, per_epoch


def init_state(config, model, tx: optax.GradientTransformation, batch: Batch,
               stats: Mapping[str, np.ndarray] | None = None) -> State:
  """The training state before the first step, a pure function of config.seed (and `stats`).

  {'params', 'opt_state', 'step', 'epoch', 'epoch_logged', 'best_val', 'bad_epochs', 'stopped', 'rng'} plus
  'model_state': the estimator's `stats` collection (`stats`, e.g. from `data_statistics`, replacing
  its identity initialisation; entries the model does not read, such as the tip angle's for a
  flow-only network, are left out) and BatchNorm statistics when the model has any.
  """
  key = jax.random.PRNGKey(config.seed)
  k_params, k_dropout = jax.random.split(jax.random.fold_in(key, 0))
  # Jitted: an eager init of the scanned recurrent stacks runs op by op and takes far longer.
  init = jax.jit(lambda rngs, b: model.init(rngs, model_inputs(b, config.model), b['mask'], train=False))
  variables = init({'params': k_params, 'dropout': k_dropout}, batch)
  variables = dict(variables)
  params = variables.pop('params')
  if stats is not None:
    stats = {k: v for k, v in stats.items() if k in variables.get('stats', {})}
    ckpt_lib.check_same_tree(stats, variables.get('stats', {}), 'input statistics')
    variables['stats'] = {k: jnp.asarray(v, jnp.float32) for k, v in stats.items()}
  if not config.model.backbone.frozen:
    params, variables = load_backbone_weights(config, params, variables)
  state = {
      'params': params, 'opt_state': tx.init(params), 'step': jnp.int32(0), 'epoch': jnp.int32(0),
      'best_val': jnp.float32(np.inf), 'bad_epochs': jnp.int32(0), 'stopped': jnp.int32(0),
      'epoch_logged': jnp.int32(0),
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


# --------------------------------------------------------------------------------------------------
# Update step.


def make_train_step(model, tx: optax.GradientTransformation, config):
  """`step(state, batch, alpha, beta) -> (state, loss)`, un-jitted (jit it, or vmap then jit it).

  alpha and beta are traced scalars so one compiled step serves a whole α/β grid.
  """
  kind = config.loss.kind
  model_cfg = config.model

  def step(state: State, batch: Batch, alpha, beta):
    dropout_key = jax.random.fold_in(state['rng'], state['step'])
    model_state = state.get('model_state', {})
    inputs = model_inputs(batch, model_cfg)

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
    return new, loss

  return step


def make_predict(model, config):
  """`predict(variables, batch) -> (B, T, 2)` force, un-jitted."""
  model_cfg = config.model

  def predict(variables, batch):
    return model.apply(variables, model_inputs(batch, model_cfg), batch['mask'], train=False)

  return predict


def variables_of(state: State) -> dict:
  return {'params': state['params'], **state.get('model_state', {})}


# --------------------------------------------------------------------------------------------------
# Evals.


def predict_sequences(predict_fn, variables, data: Data, indices: Sequence[int], config) -> list[np.ndarray]:
  """(T_i, 2) predicted force of each sequence in `indices`, in that order (jitted `predict_fn`)."""
  order, it = batches_of(data, indices, config)
  out = []
  for idx, batch in zip(order, it):
    pred = np.asarray(predict_fn(variables, batch))
    out.extend(pred[b, :data.lengths[i]] for b, i in enumerate(idx))
  return out


def split_metrics(preds: Sequence[np.ndarray], data: Data, indices: Sequence[int]) -> dict:
  target = np.concatenate([data.examples[i]['force'] for i in indices])
  return metrics_lib.error_metrics(np.concatenate(preds), target)


# --------------------------------------------------------------------------------------------------
# Loop.


def _log(workdir: pathlib.Path, writer, record: dict) -> None:
  with open(workdir / 'metrics.jsonl', 'a') as f:
    f.write(json.dumps(record) + '\n')
  for k, v in record.items():
    if k not in ('epoch', 'step') and isinstance(v, (int, float)) and math.isfinite(v):
      writer.add_scalar(k, v, record['step'])
  writer.flush()


def train(config: ml_collections.ConfigDict, workdir: str | os.PathLike,
          data: Data | None = None) -> tuple[State, Data]:
  """Trains (or resumes) one run; returns the final state and the data it used."""
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  ckpt_lib.save_config(workdir, config)
  data = data or load_data(config)
  if not data.split.train:
    raise ConfigError(f'{config.data.dir}: the {config.data.split} split leaves no training sequence')
  epochs, steps_per_epoch = duration(config, len(data.split.train))
  model, tx = build_model(config), make_optimizer(config, epochs * steps_per_epoch)
  _, first = batches_of(data, data.split.train[:1], config)
  state = init_state(config, model, tx, next(first), data_statistics(data, config))
  ckpts = ckpt_lib.Checkpoints(workdir, keep=config.train.keep_checkpoints)
  if ckpts.latest_step() is not None:
    state, step = ckpts.restore(state, 'latest')
    print(f'cforce: resuming {workdir} from step {step} (epoch {int(state["epoch"])})', file=sys.stderr)

  step_fn = jax.jit(make_train_step(model, tx, config), donate_argnums=0)
  predict_fn = jax.jit(make_predict(model, config))
  alpha, beta = jnp.float32(config.loss.alpha), jnp.float32(config.loss.beta)
  patience = config.train.early_stopping_patience
  every = max(1, int(config.train.get('eval_every', 1)))
  writer = SummaryWriter(str(workdir / 'tensorboard'))
  bar = tqdm(total=steps_per_epoch * epochs, initial=int(state['step']), unit='step',
             desc=config.model.name, file=sys.stderr, dynamic_ncols=True)
  total_count = None
  try:
    for epoch in range(int(state['epoch']), epochs):
      if int(state['stopped']):
        break
      if total_count is None:  # the first epoch since the last log line
        t0, total_count = time.time(), [0.0, 0]
      for batch in batches_of(data, data.split.train, config, epoch=epoch)[1]:
        state, loss = step_fn(state, batch, alpha, beta)
        loss = float(loss)
        if not math.isfinite(loss):
          last = ckpts.latest_step()
          kept = f'the last good checkpoint is step {last}' if last is not None else 'no checkpoint was written'
          raise NonFiniteLossError(f'{workdir}: training loss is {loss} at step {int(state["step"])} '
                                   f'(epoch {epoch + 1}); stopped, {kept}')
        total_count[0] += loss
        total_count[1] += 1
        bar.update(1)
        bar.set_postfix(epoch=epoch + 1, loss=f'{loss:.4f}')
      state['epoch'] = jnp.int32(epoch + 1)
      if (epoch + 1) % every and epoch + 1 < epochs:
        continue  # validation, checkpoint and log line every `every` epochs and after the last
      since = epoch + 1 - int(state['epoch_logged'])
      record = {'epoch': epoch + 1, 'step': int(state['step']),
                'train_loss': total_count[0] / max(total_count[1], 1)}
      total_count = None
      variables = variables_of(state)
      if config.train.get('log_train_mae', True):
        record['train_mae'] = split_metrics(predict_sequences(predict_fn, variables, data, data.split.train,
                                                              config), data, data.split.train)['mae']
      if data.split.val:
        vm = split_metrics(predict_sequences(predict_fn, variables, data, data.split.val, config),
                           data, data.split.val)
        record.update(val_mae=vm['mae'], val_mse=vm['mse'], val_rmse=vm['rmse'])
        val = vm['mae']
      else:  # no validation sequences: the latest epoch is the best one
        val = -float(epoch)
      improved = val < float(state['best_val'])
      state['best_val'] = jnp.float32(min(val, float(state['best_val'])))
      state['bad_epochs'] = jnp.int32(0 if improved else int(state['bad_epochs']) + since)
      state['stopped'] = jnp.int32(bool(patience) and int(state['bad_epochs']) >= patience)
      state['epoch_logged'] = jnp.int32(epoch + 1)
      record['time_s'] = time.time() - t0
      ckpts.save(int(state['step']), state, metrics={'val_mae': float(val)}, is_best=improved)
      _log(workdir, writer, record)
      bar.set_postfix(epoch=epoch + 1, loss=f'{record["train_loss"]:.4f}',
                      val_mae=f'{record.get("val_mae", float("nan")):.4f}')
      if int(state['stopped']):
        print(f'cforce: early stopping after epoch {epoch + 1} (no val MAE improvement in {patience})',
              file=sys.stderr)
  finally:
    bar.close()
    writer.close()
    ckpts.close()
  return state, data


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict:
  """Trains one run (resuming when DIR has checkpoints) and evaluates its best checkpoint on the test
  split (when train.evaluate). Returns {'workdir', 'step', 'epochs', 'best_val_mae', 'test': metrics}."""
  config = resolve_config(config)
  state, data = train(config, workdir)
  out = {'workdir': str(workdir), 'step': int(state['step']), 'epochs': int(state['epoch']),
         'best_val_mae': float(state['best_val'])}
  if config.train.evaluate:
    from cforce import evaluate  # pylint: disable=g-import-not-at-top  (evaluate imports train)
    out['test'] = evaluate.evaluate(workdir, checkpoint='best', split='test', data=data)
  return out


def train_folds(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict:
  """Cross-validation: every fold of data.num_folds trained in DIR/fold<k>; mean ± std in DIR/cv.json."""
  workdir = pathlib.Path(workdir)
  rows = []
  for k in range(config.data.num_folds):
    c = ml_collections.ConfigDict(config.to_dict())
    c.data.split, c.data.fold, c.train.evaluate = 'kfold', k, True
    res = train_and_evaluate(c, workdir / f'fold{k}')
    t = res['test']
    rows.append({'fold': k, **{m: t[m] for m in ('mae', 'mse', 'rmse')},
                 **{f'{b}_mae': t['baselines'][b]['mae'] for b in t['baselines']}})
  summary = {'folds': rows}
  for m in [k for k in rows[0] if k != 'fold']:
    v = np.array([r[m] for r in rows])
    summary[m] = {'mean': float(v.mean()), 'std': float(v.std(ddof=1)) if len(v) > 1 else 0.0}
  atomic_write_text(workdir / 'cv.json', json.dumps(summary, indent=2) + '\n')
  return summary


# --------------------------------------------------------------------------------------------------
# Command line.


def enable_compilation_cache() -> None:
  """Persists XLA compilations (`$CFORCE_JAX_CACHE`, default ~/.cache/cforce/jax): a resumed run,
  `cforce.evaluate` and a sweep's sequential baseline then reuse the train run's compiled steps
  instead of compiling the recurrent networks again (tens of seconds each on a small CPU)."""
  path = os.environ.get('CFORCE_JAX_CACHE') or os.path.join(os.path.expanduser('~'), '.cache', 'cforce', 'jax')
  jax.config.update('jax_compilation_cache_dir', path)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)


def parse_config_flags(argv: Sequence[str], flag_values, config_holder) -> ml_collections.ConfigDict:
  """Parses absl flags with a `config_flags` config flag; every failure is one ConfigError line."""
  try:
    flag_values(list(argv))
  except flags.Error as e:
    raise ConfigError(str(e).splitlines()[0]) from None
  except (AttributeError, KeyError) as e:
    # ml_collections reports an unknown `--config.a.b` field as AttributeError/KeyError with a
    # multi-line "did you mean" message; name the flag instead.
    text = str(e).strip('\'"').replace('\\n', '\n').replace("\\'", "'")
    field = text.splitlines()[0].strip('\'"')
    bad = [a.split('=')[0] for a in argv if a.startswith('--config.') and
           a.split('=')[0].split('.')[-1] == field]
    hint = ''.join(f' ({line.strip()})' for line in text.splitlines()[1:2])
    raise ConfigError(f'{bad[0] if bad else field}: no such config field{hint}') from None
  config = config_holder.value
  if type(config).__name__ == '_ErrorConfig':
    raise ConfigError(f'--config: {str(object.__getattribute__(config, "_error")).splitlines()[0]}')
  if config is None:
    raise ConfigError('--config: required (an experiments/*.py file)')
  return config


def _define_flags(argv: Sequence[str]):
  fv = flags.FlagValues()
  # sys_argv: the `--config.*` override flags are defined from the argv being parsed, not sys.argv.
  holder = config_flags.DEFINE_config_file('config', None, 'experiment config file (experiments/*.py)',
                                           flag_values=fv, sys_argv=list(argv))
  flags.DEFINE_string('workdir', None, 'run directory (checkpoints, metrics, evaluation)', flag_values=fv)
  flags.DEFINE_boolean('folds', False, 'train every cross-validation fold (data.split=kfold) and report '
                       'mean ± std', flag_values=fv)
  return fv, holder


def _print_summary(res: dict) -> None:
  t = res.get('test')
  if t:
    print(f'test  MAE {t["mae"]:.4f} N   MSE {t["mse"]:.6f} N²   RMSE {t["rmse"]:.4f} N   '
          f'(X MAE {t["x"]["mae"]:.4f}, Z MAE {t["z"]["mae"]:.4f}; MAE {t["mae_pct_range"]:.2f} % of range)')
    print(baselines_lib.summary(t))
    print(f'metrics: {t["files"]["metrics"]}')
    print(f'figures: {", ".join(t["files"]["figures"])}')


@cli_main
def main(argv: Sequence[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  fv, holder = _define_flags(argv)
  print_help_if_asked(argv, fv, 'python -m cforce.train --config experiments/X.py --workdir DIR '
                      '[--config.FIELD=VALUE ...] [--folds]')
  config = parse_config_flags(argv, fv, holder)
  if not fv.workdir:
    raise ConfigError('--workdir: required (the run directory)')
  enable_compilation_cache()
  if fv.folds:
    s = train_folds(config, fv.workdir)
    for m in [k for k in s if k != 'folds']:
      print(f'cv {m.upper().replace("_", " ")}: {s[m]["mean"]:.4f} ± {s[m]["std"]:.4f}')
    print(f'summary: {pathlib.Path(fv.workdir) / "cv.json"}')
    return 0
  t0 = time.time()
  res = train_and_evaluate(config, fv.workdir)
  print(f'{config.model.name}: {res["epochs"]} epochs ({res["step"]} steps), best val MAE '
        f'{res["best_val_mae"]:.4f} N; {time.time() - t0:.0f} s in all (data, features, training, '
        'evaluation)')
  _print_summary(res)
  return 0


if __name__ == '__main__':
  sys.exit(main())
