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
  if config.model.backbone.frozen:
    feats = features_lib.load_or_compute(examples, info=info, model_cfg=config.model,
                                     flow_stack=config.data.flow_stack,
                                     cache_dir=config.data.features_dir, seed=config.seed)
    if config.data.get('standardize_features', False):
      feats = {m: standardize(feats[m], split.train) for m in mods}
    items = [pipeline.sequence_inputs(e, mods, features={m: feats[m][i] for m in mods})
             for i, e in enumerate(examples)]
    return Data(examples, split, items, None, info)

  def prepare(example):
    return pipeline.sequence_inputs(example, mods, flow_stack=config.data.flow_stack)

  return Data(examples, split, examples, prepare, info)


def standardize(feats: Sequence[np.ndarray], train: Sequence[int]) -> list[np.ndarray]:
  """Per-dimension z-scores of cached features, with the mean and std of the training frames.

  A frozen backbone's pooled features can sit on any scale (a randomly initialised ResNet101 gives
  values ~1e4 with tiny frame-to-frame variation); fixed statistics of the training split bring
  them to unit scale without looking at validation or test frames. Dimensions constant over the
  training frames become 0.
  """
  x = np.concatenate([feats[i] for i in train]).astype(np.float64)
  mean, std = x.mean(0), x.std(0)
  scale = np.where(std > 1e-6 * max(float(np.abs(mean).max()), 1.0), std, np.inf)
  return [((f - mean) / scale).astype(np.float32) for f in feats]


def batches_of(data: Data, indices: Sequence[int], config, *, epoch: int | None = None):
  """Padded batches of `indices`: shuffled (and length-bucketed) for a training epoch when `epoch`
  is given, in order otherwise."""
  if epoch is None:
    order = [list(indices[s:s + config.train.batch_size])
             for s in range(0, len(indices), config.train.batch_size)]
  else:
    order = pipeline.epoch_batches(indices, config.train.batch_size, seed=config.seed, epoch=epoch,
                                   lengths=data.lengths, bucket_batches=config.data.bucket_batches)
  return order, pipeline.iterate_batches(data.items, order, config.train.batch_size,
                                         config.data.pad_multiple, data.prepare)


# --------------------------------------------------------------------------------------------------
# Model and optimizer.


def build_model(config):
  return estimator.build(config.model)


def model_inputs(batch: Mapping[str, jnp.ndarray], model_cfg) -> dict[str, jnp.ndarray]:
  """The estimator's `inputs` from a batch: features as they are, uint8 images normalised."""
  out = {'angle': batch['angle']}
  for m in model_cfg.modalities:
    x = batch[m]
    if not model_cfg.backbone.frozen:
      kind = model_cfg.backbone.normalization_shape if m == 'shape' else model_cfg.backbone.normalization_flow
      x = resnet.normalize(x, kind)
    out[m] = x
  return out


def make_optimizer(config) -> optax.GradientTransformation:
  return optax.adam(config.optim.learning_rate, b1=config.optim.b1, b2=config.optim.b2)


def init_state(config, model, tx: optax.GradientTransformation, batch: Batch) -> State:
  """The training state before the first step, a pure function of config.seed.

  {'params', 'opt_state', 'step', 'epoch', 'best_val', 'bad_epochs', 'stopped', 'rng'} plus
  'model_state' (e.g. BatchNorm statistics) when the model has any.
  """
  key = jax.random.PRNGKey(config.seed)
  k_params, k_dropout = jax.random.split(jax.random.fold_in(key, 0))
  # Jitted: an eager init of the scanned recurrent stacks runs op by op and takes far longer.
  init = jax.jit(lambda rngs, b: model.init(rngs, model_inputs(b, config.model), b['mask'], train=False))
  variables = init({'params': k_params, 'dropout': k_dropout}, batch)
  variables = dict(variables)
  params = variables.pop('params')
  if not config.model.backbone.frozen:
    params, variables = load_backbone_weights(config, params, variables)
  state = {
      'params': params, 'opt_state': tx.init(params), 'step': jnp.int32(0), 'epoch': jnp.int32(0),
      'best_val': jnp.float32(np.inf), 'bad_epochs': jnp.int32(0), 'stopped': jnp.int32(0),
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
  model, tx = build_model(config), make_optimizer(config)
  _, first = batches_of(data, data.split.train[:1], config)
  state = init_state(config, model, tx, next(first))
  ckpts = ckpt_lib.Checkpoints(workdir, keep=config.train.keep_checkpoints)
  if ckpts.latest_step() is not None:
    state, step = ckpts.restore(state, 'latest')
    print(f'cforce: resuming {workdir} from step {step} (epoch {int(state["epoch"])})', file=sys.stderr)

  step_fn = jax.jit(make_train_step(model, tx, config), donate_argnums=0)
  predict_fn = jax.jit(make_predict(model, config))
  alpha, beta = jnp.float32(config.loss.alpha), jnp.float32(config.loss.beta)
  steps_per_epoch = -(-len(data.split.train) // config.train.batch_size)
  patience = config.train.early_stopping_patience
  writer = SummaryWriter(str(workdir / 'tensorboard'))
  bar = tqdm(total=steps_per_epoch * config.train.epochs, initial=int(state['step']), unit='step',
             desc=config.model.name, file=sys.stderr, dynamic_ncols=True)
  try:
    for epoch in range(int(state['epoch']), config.train.epochs):
      if int(state['stopped']):
        break
      t0 = time.time()
      total, count = 0.0, 0
      for batch in batches_of(data, data.split.train, config, epoch=epoch)[1]:
        state, loss = step_fn(state, batch, alpha, beta)
        loss = float(loss)
        if not math.isfinite(loss):
          last = ckpts.latest_step()
          kept = f'the last good checkpoint is step {last}' if last is not None else 'no checkpoint was written'
          raise NonFiniteLossError(f'{workdir}: training loss is {loss} at step {int(state["step"])} '
                                   f'(epoch {epoch + 1}); stopped, {kept}')
        total, count = total + loss, count + 1
        bar.update(1)
        bar.set_postfix(epoch=epoch + 1, loss=f'{loss:.4f}')
      record = {'epoch': epoch + 1, 'step': int(state['step']), 'train_loss': total / max(count, 1)}
      if data.split.val:
        vm = split_metrics(predict_sequences(predict_fn, variables_of(state), data, data.split.val,
                                             config), data, data.split.val)
        record.update(val_mae=vm['mae'], val_mse=vm['mse'], val_rmse=vm['rmse'])
        val = vm['mae']
      else:  # no validation sequences: the latest epoch is the best one
        val = -float(epoch)
      improved = val < float(state['best_val'])
      state['best_val'] = jnp.float32(min(val, float(state['best_val'])))
      state['bad_epochs'] = jnp.int32(0 if improved else int(state['bad_epochs']) + 1)
      state['stopped'] = jnp.int32(bool(patience) and int(state['bad_epochs']) >= patience)
      state['epoch'] = jnp.int32(epoch + 1)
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
    from cforce import evaluate  # pylint: disable=g-import-not-at-top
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
    rows.append({'fold': k, **{m: res['test'][m] for m in ('mae', 'mse', 'rmse')}})
  summary = {'folds': rows}
  for m in ('mae', 'mse', 'rmse'):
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
    for m in ('mae', 'mse', 'rmse'):
      print(f'cv {m.upper()}: {s[m]["mean"]:.4f} ± {s[m]["std"]:.4f}')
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
