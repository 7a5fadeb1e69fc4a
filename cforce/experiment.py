"""Experiment assembly: from a config to the dataset, its split, the model, a run's restored variables
and the predict function — what `cforce.train`, `cforce.evaluate`, `cforce.sweep` and
`cforce.stream` share, so that none of those entry points imports another.

  resolve_config(config)            derived paths filled in, the fields the trainer reads checked
  load_data(config) -> Data         the prepared dataset (simulated and prepared on demand), its split
                                    and, for a frozen backbone, the cached features
  data_statistics(data, config)     the standardisation statistics of the training split
  batches_of(data, indices, config) padded batches (shuffled for a training epoch)
  build_model(config)               the estimator of config.model
  restore_variables(workdir, ...)   a checkpoint's variables, checked against the model's tree
  make_predict(model, config)       predict(variables, batch) -> (B, T, 2) force
  predict_sequences(...)            per-sequence predictions of a split
  parse_config_flags(...)           absl `--config` flags, every failure one line
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
from typing import Any, Callable, Mapping, Sequence

from absl import flags
from ml_collections import config_flags
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cforce import baselines
from cforce import calibration
from cforce import checkpoint as ckpt_lib
from cforce import cli
from cforce import losses
from cforce import metrics as metrics_lib
from cforce import preparation as prepare_lib
from cforce.data import dataset
from cforce.data import pipeline
from cforce.data import recording
from cforce.data import sim
from cforce.data import worlds
from cforce.errors import ConfigError, RecordingError
from cforce.models import estimator
from cforce.models import features as features_lib
from cforce.models import fusion as fusion_lib
from cforce.models import resnet
from cforce.models import temporal as temporal_lib
from cforce.preprocess import history

Batch = dict[str, np.ndarray]
State = dict[str, Any]

SCHEDULES = ('constant', 'warmup_cosine')  # optim.schedule (cforce.training.schedule)
SPLITS = ('paper', 'kfold')                # data.split (cforce.data.pipeline.make_split)
CALIBRATIONS = ('validation', 'crossfit')  # interval.calibration (cforce.evaluation.calibrate)


def resolve_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A copy with derived paths filled in (absolute) and the fields the trainer reads checked.

  Empty data.raw_dir / data.dir / data.features_dir get their defaults (see cforce.configs).
  Raises ConfigError naming the first bad field.
  """
  c = ml_collections.ConfigDict(config.to_dict())
  d = c.data
  tag = f'{d.sim_preset}-seed{d.sim_seed}' + (f'-n{d.sim_num_sequences}' if d.sim_num_sequences else '')
  rig, randomize = d.get('sim_rig', 'nominal'), bool(d.get('sim_randomize', False))  # runs from before rigs
  world = d.get('sim_world', 'prb')  # runs from before the rod world
  tag += ('-randomized' if randomize else '') + (f'-rig{rig}' if rig != 'nominal' else '')
  tag += f'-{world}' if world != 'prb' else ''
  if not d.raw_dir:
    d.raw_dir = os.path.join('data', 'raw', tag)
  if not d.dir:
    d.dir = os.path.join('data', 'prepared', f'{tag}-s{d.image_size}')
  if not d.features_dir:
    d.features_dir = os.path.join(d.dir, 'features')
  for k in ('raw_dir', 'dir', 'features_dir'):
    d[k] = os.path.abspath(d[k])
  m = c.model
  # Every enumerated field, with its choices: an unknown value is one line here, before anything runs.
  choices = [
      ('model.name', m.name, estimator.NETWORKS),
      ('model.temporal', m.temporal, tuple(temporal_lib.REGISTRY)),
      ('model.fusion', m.fusion, tuple(fusion_lib.REGISTRY)),
      ('model.backbone.variant', m.backbone.variant, resnet.VARIANTS),
      ('model.backbone.normalization_shape', m.backbone.normalization_shape, resnet.NORMALIZATIONS),
      ('model.backbone.normalization_flow', m.backbone.normalization_flow, resnet.NORMALIZATIONS),
      ('loss.kind', c.loss.kind, losses.KINDS),
      ('optim.schedule', c.optim.schedule, SCHEDULES),
      ('data.split', d.split, SPLITS),
      ('data.sim_preset', d.sim_preset, tuple(sim.presets.PRESETS)),
      ('data.sim_world', world, worlds.WORLDS),
      ('data.sim_rig', rig, tuple(sim.rig.NAMED)),
      ('interval.method', c.interval.method, calibration.METHODS + ('off',)),
      ('interval.calibration', c.interval.calibration, CALIBRATIONS),
  ]
  if m.backbone.variant_flow:
    choices.append(('model.backbone.variant_flow', m.backbone.variant_flow, resnet.VARIANTS))
  for field, value, allowed in choices:
    if value not in allowed:
      raise ConfigError(f'{field}: must be one of {", ".join(map(repr, allowed))}, got {value!r}')
  checks = [
      ('train.batch_size', c.train.batch_size >= 1, '≥ 1'),
      ('train.epochs', c.train.epochs >= 1, '≥ 1'),
      ('optim.learning_rate', c.optim.learning_rate > 0, '> 0'),
      ('data.flow_stack', d.flow_stack >= 1, '≥ 1'),
      ('train.keep_checkpoints', c.train.keep_checkpoints >= 1, '≥ 1'),
      ('loss.alpha', math.isfinite(c.loss.alpha) and c.loss.alpha >= 0, 'a finite number ≥ 0'),
      ('loss.beta', math.isfinite(c.loss.beta) and c.loss.beta > 0, '> 0 (N)'),
      ('interval.level', 0 < c.interval.level < 1, 'in (0, 1), a coverage such as 0.9'),
      ('interval.crossfit_folds', c.interval.crossfit_folds >= 2, '≥ 2'),
      ('data.sim_rig', not (world != 'prb' and rig != 'nominal'),
       f"'nominal' with data.sim_world={world!r} (that world draws its own rigs: data.sim_randomize)"),
      ('data.sim_randomize', not (randomize and rig != 'nominal'),
       f"False with data.sim_rig={rig!r} (randomizing draws every sequence's rig)"),
      ('train.window', not (c.model.geometry_history and c.train.window > 0),
       '0 with model.geometry_history (the history is relative to a sequence\'s first frame, which a '
       'random window cuts off)'),
  ]
  for field, ok, want in checks:
    if not ok:
      raise ConfigError(f'{field}: must be {want}')
  return c


def ensure_dataset(data_cfg: ml_collections.ConfigDict) -> pathlib.Path:
  """The prepared dataset at data.dir, built on demand.

  When data.dir holds no complete dataset: simulate recordings into data.raw_dir (if that holds
  none) with the `sim_preset`, `sim_seed` and `sim_num_sequences` of the config, then prepare them at
  `image_size` with `flow_stack`, TV-L1 at `flow_scale` of the frame resolution. A complete dataset
  that an earlier cforce prepared (another `cforce.preparation.FORMAT`) is prepared again from
  data.raw_dir, and simulated recordings of an earlier simulator are named on stderr
  (`warn_stale_simulation`): neither is reused without a word.
  """
  out = pathlib.Path(data_cfg.dir)
  raw = pathlib.Path(data_cfg.raw_dir)
  try:
    have_raw = raw.is_dir() and bool(recording.list_recordings(raw))
  except RecordingError:
    have_raw = False  # said below, where the recordings are needed
  if have_raw:
    check_world(raw, data_cfg.get('sim_world', 'prb'))
    warn_stale_simulation(raw)
  if dataset.is_complete(out):
    info = dataset.dataset_info(out)
    made_by = (info.get('params') or {}).get('format')
    if 'params' not in info or made_by == prepare_lib.FORMAT:
      return out  # current, or written directly rather than prepared from recordings
    same_raw = have_raw and pathlib.Path(str(info.get('raw_dir', ''))).resolve() == raw.resolve()
    if not same_raw:
      print(f'cforce: WARNING: {out} was prepared by an earlier cforce (format {made_by}; this one writes '
            f'{prepare_lib.FORMAT}) and {raw} does not hold the recordings it was prepared from: using it as it is',
            file=sys.stderr, flush=True)
      return out
    print(f'cforce: {out} was prepared by an earlier cforce (format {made_by}; this one writes '
          f'{prepare_lib.FORMAT}): preparing it again', file=sys.stderr, flush=True)
  if not (raw.is_dir() and recording.list_recordings(raw)):
    rig, randomize = data_cfg.get('sim_rig', 'nominal'), bool(data_cfg.get('sim_randomize', False))
    world = data_cfg.get('sim_world', 'prb')
    print(f'cforce: no recordings in {raw}; simulating the {data_cfg.sim_preset!r} preset '
          f'(seed {data_cfg.sim_seed}, {world} world, {"randomized" if randomize else rig} rig) there',
          file=sys.stderr, flush=True)
    worlds.simulate_dataset(raw, data_cfg.sim_num_sequences or None, data_cfg.sim_seed, data_cfg.sim_preset,
                            rig=rig, randomize=randomize, world=world)
  print(f'cforce: preparing {raw} into {out} (image size {data_cfg.image_size})', file=sys.stderr,
        flush=True)
  links = data_cfg.get('links', {})
  prepare_lib.prepare(raw, out, image_size=data_cfg.image_size, flow_stack=data_cfg.flow_stack,
                      flow_scale=data_cfg.flow_scale, tvl1_params=dict(data_cfg.get('tvl1', {})),
                      stage_params={'links': links.to_dict() if hasattr(links, 'to_dict') else dict(links)}
                      if links else None)
  return out


def world_of(raw: pathlib.Path) -> str | None:
  """The simulated world the first recording under `raw` comes from (meta.json 'source'), or None
  for a real rig's recordings (or unreadable metadata, reported where the recordings are read)."""
  try:
    source = json.loads((recording.list_recordings(raw)[0] / recording.META).read_text()).get('source')
  except (OSError, ValueError, AttributeError, IndexError):
    return None
  return next((w for w, s in worlds.SOURCES.items() if s == source), None)


def check_world(raw: pathlib.Path, world: str) -> None:
  """Refuses, in one line, recordings in `raw` that another simulated world made than the config's
  data.sim_world: training on them would measure the wrong world without a word. Recordings of a
  real rig (no cforce simulator in meta.json 'source') pass."""
  want = worlds.SOURCES[world]
  for p in recording.list_recordings(raw):
    try:
      source = json.loads((p / recording.META).read_text()).get('source')
    except (OSError, ValueError, AttributeError):
      continue  # reading the recording itself reports what is wrong with it
    if source in worlds.SOURCES.values() and source != want:
      other = next(w for w, s in worlds.SOURCES.items() if s == source)
      raise ConfigError(f'{p}: simulated in the {other!r} world, but data.sim_world is {world!r}; point '
                        f'data.raw_dir and data.dir elsewhere (experiments/demo.py:{world} does) or set '
                        f'data.sim_world={other!r}')


def warn_stale_simulation(raw: pathlib.Path) -> bool:
  """Says, in one line on stderr, when the recordings in `raw` were simulated by an earlier cforce
  (meta.json 'simulator_version' other than `sim.VERSION`): the same seed now gives other frames, so
  figures measured on them are not this version's. Returns whether it did."""
  stale = []
  for p in recording.list_recordings(raw):
    try:
      meta = json.loads((p / recording.META).read_text())
    except (OSError, ValueError):
      continue  # reading the recording itself reports what is wrong with it
    if meta.get('source') == sim.SOURCE and meta.get('simulator_version') != sim.VERSION:
      stale.append((p, meta.get('simulator_version', 1)))
  if stale:
    print(f'cforce: WARNING: {raw}: {len(stale)} recording(s) simulated by an earlier cforce (simulator version '
          f'{stale[0][1]}; this one is {sim.VERSION}); delete {raw} and the data prepared from it to simulate '
          'them again', file=sys.stderr, flush=True)
  return bool(stale)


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


def load_data(config: ml_collections.ConfigDict, *, all_test: bool = False) -> Data:
  """Reads (building if needed) the dataset, splits it and, for a frozen backbone, its features.

  all_test: every sequence in the test split (no training or validation sequences): data a trained
  run is only evaluated on (`external_data`).
  """
  data_dir = ensure_dataset(config.data)
  examples = dataset.read_all(data_dir)
  info = dataset.dataset_info(data_dir)
  for field in ('image_size', 'flow_stack'):
    if field in info and int(info[field]) != int(config.data[field]):
      raise ConfigError(f'data.{field}: {config.data[field]}, but the dataset at {data_dir} was prepared with '
                        f'{info[field]}; prepare it again or point data.dir elsewhere')
  split = (pipeline.Split((), (), tuple(range(len(examples)))) if all_test
           else pipeline.make_split(examples, config.data, config.seed))
  mods = tuple(config.model.modalities)
  geometry, links = bool(config.model.use_geometry), bool(config.model.use_links)
  use_moments = bool(config.model.use_moments)
  if config.model.backbone.frozen:
    feats = features_lib.load_or_compute(examples, info=info, model_cfg=config.model,
                                     flow_stack=config.data.flow_stack,
                                     cache_dir=config.data.features_dir or os.path.join(data_dir, 'features'),
                                     seed=config.seed)
    items = [pipeline.sequence_inputs(e, mods, features={m: feats[m][i] for m in mods}, geometry=geometry,
                                      moments=use_moments, links=links)
             for i, e in enumerate(examples)]
    return Data(examples, split, items, None, info)

  def prepare(example):
    return pipeline.sequence_inputs(example, mods, flow_stack=config.data.flow_stack, geometry=geometry,
                                    moments=use_moments, links=links)

  return Data(examples, split, examples, prepare, info)


def external_data(config: ml_collections.ConfigDict, raw_dir: str | os.PathLike,
                  prepared_dir: str | os.PathLike | None = None, *,
                  params: Mapping[str, Any] | None = None) -> Data:
  """Recordings a run did not see (another rig's, another session's), prepared as the run's data were
  (its dataset's parameter record) and all in the test split.

  Args:
    config: the run's (resolved) config.
    raw_dir: a folder of recordings (cforce.data.recording format).
    prepared_dir: where the prepared dataset goes; default `<raw_dir>-prepared-s<image_size>` beside it.
    params: the run's dataset's parameter record (its info's 'params') when the caller has it; read
      from the run's dataset otherwise.
  """
  raw = pathlib.Path(raw_dir).absolute()
  if not (raw.is_dir() and recording.list_recordings(raw)):
    raise ConfigError(f'{raw}: no recordings there (folders with {recording.META})')
  c = ml_collections.ConfigDict(config.to_dict())
  c.data.raw_dir = str(raw)
  # Recordings of another world are what a test across worlds is for: their world is theirs.
  c.data.sim_world = world_of(raw) or c.data.get('sim_world', 'prb')
  c.data.dir = str(pathlib.Path(prepared_dir).absolute() if prepared_dir else
                   raw.parent / f'{raw.name}-prepared-s{c.data.image_size}')
  c.data.features_dir = os.path.join(c.data.dir, 'features')
  if params is None:
    params = dataset.dataset_info(ensure_dataset(config.data)).get('params')
  if params:
    prepare_lib.prepare_like(raw, c.data.dir, params)
  return load_data(c, all_test=True)


def data_statistics(data: Data, config) -> dict[str, np.ndarray] | None:
  """The estimator's `stats` collection from the training split (None when model.standardize is off):
  tip angle and force always, cached features of a frozen backbone per modality, the shape moments
  (model.use_geometry) and their history (model.geometry_history). `init_state` keeps the ones the
  model reads."""
  if not config.model.standardize:
    return None
  model_cfg = config.model
  keys = tuple(model_cfg.modalities) if model_cfg.backbone.frozen else ()
  geometry = bool(model_cfg.use_geometry)
  if geometry:
    keys += ('geometry',)
  history_of = ()
  if model_cfg.geometry_history:
    history_of = ('geometry',) * geometry + ('angle',) * bool(model_cfg.use_angle)
  items = data.items
  if data.prepare is not None:  # images: only angle, force (and moments) are needed, no flow stacking
    items = {i: pipeline.sequence_inputs(data.examples[i], (), geometry=geometry, links=bool(model_cfg.use_links),
                                         moments=bool(model_cfg.use_moments))
             for i in data.split.train}
  return pipeline.input_statistics(items, data.split.train, keys, history_of=history_of)


# Strengths of a refit towards a source run's linear path: up to ones that leave it as it was.
REFIT_ALPHAS = tuple(float(a) for a in np.logspace(-3, 6, 19))


def linear_start(data: Data, config, stats: Mapping[str, np.ndarray] | None, *, force: bool = False,
                 prior: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray] | None:
  """The starting kernel (7G, 2) and bias (2,) of the estimator's linear path (`geometry_skip`) under
  model.geometry_skip_init='ridge' (or `force`): `cforce.baselines.fit_ridge` (grouped-CV strength) of
  the training split's standardised force on the standardised history the path reads, with `stats`
  (from `data_statistics`, or a source run's). None when the path starts at random.

  prior: another path's {'kernel', 'bias'} (a source run's, fine-tuning): the fit is of the change to
  it, shrunk towards none (strengths up to REFIT_ALPHAS' largest), so a few recordings move it only as
  far as grouped CV over them supports; with fewer than two training sequences it stays as it is.
  """
  m = config.model
  if (m.geometry_skip_init != 'ridge' and not force and prior is None) or stats is None:
    return None
  geometry = bool(m.use_geometry)
  x, y = [], []
  for i in data.split.train:
    item = pipeline.sequence_inputs(data.examples[i], (), geometry=geometry, links=bool(m.use_links),
                                    moments=bool(m.use_moments))
    cols = ([np.asarray(item['geometry'], np.float64)] if geometry else []) + (
        [np.deg2rad(np.asarray(item['angle'], np.float64))[:, None]] if m.use_angle else [])
    signals = np.concatenate(cols, axis=1)
    if m.use_angle:  # an angle not read enters at the mean, as in the estimator (its 'value' block)
      signals[:, -1] = np.where(np.isfinite(signals[:, -1]), signals[:, -1], stats['history_mean'][signals.shape[1] - 1])
    h = history.causal_history(signals)
    x.append((h - stats['history_mean']) / stats['history_std'])
    y.append((np.asarray(item['force'], np.float64) - stats['force_mean']) / stats['force_std'])
  kernel0, bias0, alphas = 0.0, 0.0, baselines.ALPHAS
  if prior is not None:
    kernel0, bias0 = np.asarray(prior['kernel'], np.float64), np.asarray(prior['bias'], np.float64)
    if len(x) < 2:
      return {'kernel': kernel0.astype(np.float32), 'bias': bias0.astype(np.float32)}
    y = [yi - (xi @ kernel0 + bias0) for xi, yi in zip(x, y)]
    alphas = REFIT_ALPHAS
  fit = baselines.fit_ridge(x, y, alphas)
  scaler, ridge = fit.steps[0][1], fit.steps[1][1]
  coef = ridge.coef_ / scaler.scale_  # (2, 7G): back from scikit-learn's own standardisation
  return {'kernel': (kernel0 + coef.T).astype(np.float32),
          'bias': (bias0 + ridge.intercept_ - coef @ scaler.mean_).astype(np.float32)}


def batches_of(data: Data, indices: Sequence[int], config, *, epoch: int | None = None,
               rows: tuple[int, int] | None = None):
  """Padded batches of `indices`: shuffled (and length-bucketed) for a training epoch when `epoch`
  is given, in order otherwise. In a training epoch with train.window = W > 0 every sequence is cut
  to a random window of W consecutive frames (`pipeline.random_windows`). `rows`: build only those
  rows of each batch (`pipeline.iterate_batches`; one process's share in a multi-process run)."""
  prepare = data.prepare
  if epoch is None:
    order = [list(indices[s:s + config.train.batch_size])
             for s in range(0, len(indices), config.train.batch_size)]
  else:
    order = pipeline.epoch_batches(indices, config.train.batch_size, seed=config.seed, epoch=epoch,
                                   lengths=data.lengths, bucket_batches=config.data.bucket_batches)
    window = int(config.train.window)
    if window > 0:
      prepare = pipeline.random_windows(window, seed=config.seed, epoch=epoch, prepare=data.prepare)
  return order, pipeline.iterate_batches(data.items, order, config.train.batch_size,
                                         config.data.pad_multiple, prepare, rows=rows)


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


def make_predict(model, config):
  """`predict(variables, batch) -> (B, T, 2)` force, un-jitted."""
  model_cfg = config.model

  def predict(variables, batch):
    return model.apply(variables, model_inputs(batch, model_cfg), batch['mask'], train=False)

  return predict


def variables_of(state: State) -> dict:
  return {'params': state['params'], **state.get('model_state', {})}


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


def restore_variables(workdir: str | os.PathLike, config, model, batch,
                      checkpoint: str | int = 'best') -> tuple[dict, int]:
  """The model variables of a run's checkpoint, checked against the model's parameter tree."""
  ckpts = ckpt_lib.Checkpoints(workdir, keep=config.train.keep_checkpoints)
  try:
    raw, step = ckpts.restore_raw(checkpoint)
  finally:
    ckpts.close()
  expected = jax.eval_shape(
      lambda: model.init({'params': jax.random.PRNGKey(0), 'dropout': jax.random.PRNGKey(1)},
                         model_inputs(batch, config.model), batch['mask'], train=False))
  ckpt_lib.check_same_tree(raw['params'], expected['params'], f'{workdir}/checkpoints ({checkpoint})')
  return {'params': raw['params'], **raw.get('model_state', {})}, step


def enable_compilation_cache() -> None:
  """Persists XLA compilations (`$CFORCE_JAX_CACHE`, default ~/.cache/cforce/jax): a resumed run,
  `cforce.evaluate` and a sweep's sequential baseline then reuse the train run's compiled steps
  instead of compiling the recurrent networks again (tens of seconds each on a small CPU)."""
  path = os.environ.get('CFORCE_JAX_CACHE') or os.path.join(os.path.expanduser('~'), '.cache', 'cforce', 'jax')
  jax.config.update('jax_compilation_cache_dir', path)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)


def parse_tool_args(parser: argparse.ArgumentParser, argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
  """A tool's own flags, and the `--config.FIELD=VALUE` overrides beside them for `config_from_file`.

  A bad or unknown flag is one ConfigError line instead of argparse's usage text and exit.
  """
  def error(message: str):
    raise ConfigError(f'{parser.prog}: {message}')

  parser.error = error
  dashed = cli.underscore_spellings(parser)
  args, rest = parser.parse_known_args(list(argv))
  bad = [a for a in rest if not a.startswith('--config.')]
  if bad:
    raise ConfigError(f'{bad[0]}: unknown flag (see --help)')
  cli.note_dashed(argv, dashed)
  return args, rest


def config_from_file(spec: str, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
  """The config of `spec` ('experiments/X.py' or 'experiments/X.py:ARG', as `--config` takes it) with
  `--config.FIELD=VALUE` overrides applied; every failure is one ConfigError line."""
  fv = flags.FlagValues()
  argv = ['cforce', f'--config={spec}', *overrides]
  holder = config_flags.DEFINE_config_file('config', None, 'experiment config file', flag_values=fv,
                                           sys_argv=argv)
  bad = [a for a in overrides if not a.startswith('--config.')]
  if bad:
    raise ConfigError(f'{bad[0]}: not a --config.FIELD=VALUE override')
  return parse_config_flags(argv, fv, holder)


def parse_config_flags(argv: Sequence[str], flag_values, config_holder) -> ml_collections.ConfigDict:
  """Parses absl flags with a `config_flags` config flag; every failure is one ConfigError line."""
  for i, a in enumerate(argv):
    spec = a.split('=', 1)[1] if a.startswith('--config=') else (
        argv[i + 1] if a == '--config' and i + 1 < len(argv) else None)
    if spec is not None and not os.path.isfile(spec.split(':', 1)[0]):
      raise ConfigError(f'{spec.split(":", 1)[0]}: no such config file')
  try:
    flag_values(list(argv))
  except flags.Error as e:
    raise ConfigError(str(e).splitlines()[0]) from None
  except SyntaxError as e:
    raise ConfigError(f'{e.filename}:{e.lineno}: {e.msg} (a Python syntax error in the config file)') from None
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

