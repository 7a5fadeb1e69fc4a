"""Live force estimation as a library: a trained run, one frame at a time (`cforce.stream` is the
command, with the frame sources, drawing and plotting).

The offline pipeline (`cforce.prepare` then the network over the whole sequence) is causal frame by
frame, so it can run live:

  run = load_run(workdir)                 the trained network in streaming form, its checkpoint's
                                          variables (standardisation statistics included) and the
                                          preprocessing parameters of the dataset it was trained on
  state = init(run, first_frame, meta)    the frame pipeline's state (`cforce.preprocess.stages`:
                                          ViBe from the background plate when given, else the first
                                          frame; the previous gray frame; the last detected tip
                                          angle), a ring buffer of the last L flow codes, and the
                                          network's carried state (LSTM/GRU carries, MFN memory,
                                          geometry history, transformer cache)
  state, force = step(run, state, frame)  one frame in, (Fx, Fz) in N out
  stream_frames(run, frames, meta, ...)   a whole source of (t, frame) pairs, each estimate handed to
                                          callbacks (a CSV writer, a video writer, a plot)

The stages are the ones `cforce.prepare` runs, declared once, with the parameters recorded in the run
(RUN/preprocess.json, written by the trainer, else the training dataset's metadata), so a stream
cannot preprocess differently from training. Streamed forces equal `cforce.evaluate`'s per-frame
predictions, with one exception: offline, frames before the first detected tip electrode take the
first detected angle (a look ahead); live, they take 0° until one is detected. Transformer networks
attend to the last `model.transformer.stream_window` steps (exact for sequences up to that length + 1).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Any, Mapping, Sequence

import jax
import numpy as np

from cforce import checkpoint as ckpt_lib
from cforce import experiment
from cforce.data import dataset
from cforce.errors import CheckpointError, ConfigError, RecordingError
from cforce.models import estimator
from cforce.models import features as features_lib
from cforce.models import resnet
from cforce.preprocess import flow_encoding, moments
from cforce.preprocess import stages as stages_lib

PREPROCESS_FILE = 'preprocess.json'
STAGES = ('vibe', 'shape', 'tip_angle', 'flow', 'backbone', 'network')  # what `step` times


@dataclasses.dataclass
class Run:
  """A trained run, ready to stream (`load_run`)."""
  workdir: pathlib.Path
  config: Any
  params: dict[str, Any]        # the preprocessing parameters of cforce.prepare.make_params
  model: estimator.Estimator    # built with streaming=True
  variables: dict[str, Any]     # params and stats (and batch_stats), without the carry
  carry0: Any                   # the network's carried state before the first frame
  checkpoint_step: int
  backbones: dict[str, Any]     # frozen backbones: modality -> (jitted apply, variables)
  network_step: Any             # jitted (variables, carry, batch) -> (force (1, 1, 2), carry)


def preprocess_params(workdir: pathlib.Path, config) -> dict[str, Any]:
  """The run's preprocessing parameters: RUN/preprocess.json, else the training dataset's metadata."""
  path = workdir / PREPROCESS_FILE
  if path.is_file():
    try:
      return json.loads(path.read_text())
    except json.JSONDecodeError as e:
      raise ConfigError(f'{path}: not valid JSON ({e.msg})') from None
  data_dir = pathlib.Path(config.data.dir)
  if dataset.is_complete(data_dir):
    params = dataset.dataset_info(data_dir).get('params')
    if params:
      return params
  raise ConfigError(f'{workdir}: no {PREPROCESS_FILE} and no prepared dataset at {data_dir} to read the '
                    'preprocessing parameters from')


def _one_step_batch(config, params: Mapping[str, Any], in_dims: Mapping[str, int]) -> dict[str, np.ndarray]:
  """A (1, 1) batch of zeros with the shapes the network reads."""
  s = int(params['image_size'])
  batch = {'angle': np.zeros((1, 1), np.float32),
           'geometry': np.zeros((1, 1, estimator.geometry_width(config.model)), np.float32),
           'mask': np.ones((1, 1), bool)}
  for m in config.model.modalities:
    if config.model.backbone.frozen:
      batch[m] = np.zeros((1, 1, in_dims[m]), np.float32)
    else:
      channels = 3 if m == 'shape' else 2 * int(config.model.flow_stack)
      batch[m] = np.zeros((1, 1, s, s, channels), np.uint8)
  return batch


def load_run(workdir: str | os.PathLike, checkpoint: str | int = 'best') -> Run:
  """The run at `workdir` (a `cforce.train` directory) in streaming form (see module doc)."""
  workdir = pathlib.Path(workdir)
  config = ckpt_lib.load_config(workdir)
  params = preprocess_params(workdir, config)
  if int(params['flow_stack']) != int(config.model.flow_stack):
    raise ConfigError(f'{workdir}: model.flow_stack {config.model.flow_stack} differs from the '
                      f"preprocessing's flow_stack {params['flow_stack']}")
  model = estimator.build(config.model, streaming=True)
  image_size = int(params['image_size'])
  backbones, in_dims = {}, {}
  if config.model.backbone.frozen:
    for m in config.model.modalities:
      module = estimator.backbone(config.model, m)
      variables, _ = features_lib.backbone_variables(config.model, m, module, module.in_channels, image_size,
                                                     config.seed)
      norm = config.model.backbone.normalization_shape if m == 'shape' else config.model.backbone.normalization_flow
      apply = jax.jit(lambda v, x, mod=module, k=norm: mod.apply(v, resnet.normalize(x, k), train=False))
      backbones[m] = (apply, variables)
      in_dims[m] = resnet.feature_dim(module.depth, module.width)
  batch = _one_step_batch(config, params, in_dims)
  ckpts = ckpt_lib.Checkpoints(workdir, keep=max(1, int(config.train.keep_checkpoints)))
  try:
    has_any = ckpts.latest_step() is not None
  finally:
    ckpts.close()
  if not has_any:
    raise CheckpointError(f'{workdir}: no checkpoint to stream (train the run first)')
  variables, step = experiment.restore_variables(workdir, config, model, batch, checkpoint)
  carry0 = jax.jit(lambda b: model.init({'params': jax.random.PRNGKey(0)}, experiment.model_inputs(b, config.model),
                                        b['mask'], train=False)['carry'])(batch)
  model_cfg = config.model

  def network(variables, carry, b):
    force, new = model.apply({**variables, 'carry': carry}, experiment.model_inputs(b, model_cfg), b['mask'],
                             train=False, mutable=['carry'])
    return force, new['carry']

  return Run(workdir=workdir, config=config, params=params, model=model, variables=variables, carry0=carry0,
             checkpoint_step=int(step), backbones=backbones, network_step=jax.jit(network))


def stream_stages(run: Run, extra: Sequence[str] = ()) -> tuple[str, ...]:
  """The stages of the run's frame pipeline that the network reads (a flow-only network skips ViBe,
  the shape image and the tip angle), and those that `extra` outputs need."""
  wanted = list(extra)
  if 'shape' in run.config.model.modalities:
    wanted += ['shape', 'angle'] + ['links'] * bool(run.config.model.use_links)
  if 'flow' in run.config.model.modalities:
    wanted += ['flow']
  return stages_lib.needed(stages_lib.names_of(run.params), wanted)


def init(run: Run, first_frame: np.ndarray, meta: Mapping[str, Any], *, background: np.ndarray | None = None,
         name: str = '', extra: Sequence[str] = ()) -> dict[str, Any]:
  """The stream's state before `first_frame` (H, W, 3) uint8 is stepped (see module doc).

  meta: the recording's metadata (tissue_angle_deg, mm_per_px). name: the sequence name that seeds
  ViBe's randomness as `cforce.prepare` does (any string for a live camera). extra: outputs of further
  stages of the run's pipeline to compute too; every frame's outputs are in `state['outputs']`.
  """
  frame = np.asarray(first_frame)
  if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
    raise RecordingError('frame 0', f'must be (H, W, 3) uint8 RGB, got {frame.shape} {frame.dtype}')
  for k in ('tissue_angle_deg', 'mm_per_px'):
    if k not in meta:
      raise ConfigError(f'stream metadata: {k} is required')
  p = run.params
  names = stream_stages(run, extra)
  ctx = stages_lib.Context(params=p, first_frame=frame, meta=dict(meta), background=background, name=name)
  s, flow_stack = int(p['image_size']), int(p['flow_stack'])
  return {
      'frame_hw': frame.shape[:2], 't': 0, 'stages': names, 'pipeline': stages_lib.init(names, ctx),
      'outputs': {},
      'flow_ring': np.full((flow_stack, s, s, 2), flow_encoding.ZERO_CODE, np.uint8),
      'carry': run.carry0,
  }


def _timed(timings: dict | None, name: str, fn):
  """fn(); with `timings`, waits for its result and adds its seconds under `name` (otherwise the
  stages stay asynchronous)."""
  if timings is None:
    return fn()
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn())
  timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
  return out


def step(run: Run, state: dict[str, Any], frame: np.ndarray,
         timings: dict[str, float] | None = None) -> tuple[dict[str, Any], np.ndarray]:
  """One frame (H, W, 3) uint8 -> (new state, (2,) float32 force Fx, Fz in N).

  With `timings`, the seconds of each stage (`STAGES`) are added to it.
  """
  frame = np.asarray(frame)
  if frame.shape[:2] != state['frame_hw'] or frame.ndim != 3 or frame.shape[-1] != 3:
    raise RecordingError(f"frame {state['t']}", f"is {frame.shape}, the stream started with "
                         f"{tuple(state['frame_hw']) + (3,)}")
  cfg = run.config
  state = dict(state)
  pipeline, out = stages_lib.step(state['stages'], state['pipeline'], frame, timings,
                                  _timed if timings is not None else None)
  state['pipeline'], state['outputs'] = pipeline, out
  batch = {'mask': np.ones((1, 1), bool)}
  raw = {}
  if 'shape' in cfg.model.modalities:
    raw['shape'] = np.asarray(out['shape'])
    batch['angle'] = np.full((1, 1), out['angle'], np.float32)
    geometry = moments.shape_moments(raw['shape'][None])
    if cfg.model.use_links:
      geometry = np.concatenate([geometry, np.asarray(out['links'], np.float32)[None]], axis=-1)
    batch['geometry'] = geometry[None]
  else:
    batch['angle'] = np.zeros((1, 1), np.float32)
    batch['geometry'] = np.zeros((1, 1, estimator.geometry_width(cfg.model)), np.float32)
  if 'flow' in cfg.model.modalities:
    state['flow_ring'] = np.concatenate([state['flow_ring'][1:], np.asarray(out['flow'])[None]])
    raw['flow'] = np.concatenate(list(state['flow_ring']), axis=-1)  # (S, S, 2L), oldest first
  for m in cfg.model.modalities:
    if m in run.backbones:
      apply, variables = run.backbones[m]
      batch[m] = np.asarray(_timed(timings, 'backbone', lambda: apply(variables, raw[m][None])))[None]
    else:
      batch[m] = raw[m][None, None]
  force, carry = _timed(timings, 'network', lambda: run.network_step(run.variables, state['carry'], batch))
  state['carry'] = carry
  state['t'] += 1
  return state, np.asarray(force, np.float32)[0, 0]


def stream_frames(run: Run, frames, meta, *, background=None, name: str = '', writer=None,
                  video_out=None, plot=None) -> dict[str, Any]:
  """Streams `frames` ((t, frame) pairs) through `run`; each row goes to the csv `writer`, each
  annotated frame to `video_out(frame, force)` and each force to `plot(t, force)`. Returns a latency
  summary."""
  state, latencies, timings, n = None, [], {}, 0
  for t, frame in frames:
    start = time.perf_counter()
    if state is None:
      state = init(run, frame, meta, background=background, name=name)
    state, force = step(run, state, frame, timings)
    latency = time.perf_counter() - start
    latencies.append(latency)
    if writer is not None:
      writer.writerow([n, f'{float(t):.6f}', f'{force[0]:.7f}', f'{force[1]:.7f}', f'{latency:.6f}'])
    if video_out is not None:
      video_out(frame, force)
    if plot is not None:
      plot(float(t), force)
    n += 1
  if n == 0:
    raise RecordingError(name or 'the source', 'no frames to stream')
  lat = np.asarray(latencies[1:] or latencies)  # the first frame pays for compilation
  return {'frames': n, 'latency_median_s': float(np.median(lat)), 'latency_p95_s': float(np.percentile(lat, 95)),
          'first_frame_s': float(latencies[0]), 'stage_s': {k: v / n for k, v in timings.items()}}
