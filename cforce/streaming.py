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

from cforce import calibration as calibration_lib
from cforce import checkpoint as ckpt_lib
from cforce import experiment
from cforce.data import dataset
from cforce.data import pipeline as pipeline_lib
from cforce.errors import CheckpointError, ConfigError, RecordingError
from cforce.models import estimator
from cforce.models import features as features_lib
from cforce.models import resnet
from cforce.preprocess import flow_encoding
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
  calibration: dict[str, Any] | None = None  # RUN/calibration.json when it is this checkpoint's
  notes: tuple[str, ...] = ()   # what the stream runs without, one line each (no calibration, ...)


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

  cal, notes = calibration_lib.load(workdir), []
  if cal is None:
    notes.append(f'{workdir}: no {calibration_lib.FILE}: no intervals and no out-of-distribution flags '
                 f'(python -m cforce.evaluate --workdir {workdir} writes it)')
  elif int(cal['checkpoint_step']) != int(step):
    notes.append(f"{workdir / calibration_lib.FILE}: calibrated for step {cal['checkpoint_step']}, the stream "
                 f"runs step {step}: no intervals and no flags (evaluate that checkpoint first)")
    cal = None
  elif cal['intervals'] is None:
    notes.append(f"{workdir}: {cal.get('note') or 'no intervals'}")
  return Run(workdir=workdir, config=config, params=params, model=model, variables=variables, carry0=carry0,
             checkpoint_step=int(step), backbones=backbones, network_step=jax.jit(network), calibration=cal,
             notes=tuple(notes))


def stream_stages(run: Run, extra: Sequence[str] = ()) -> tuple[str, ...]:
  """The stages of the run's frame pipeline that the network reads (a flow-only network skips ViBe,
  the shape image and the tip angle), and those that `extra` outputs need."""
  wanted = list(extra)
  if run.calibration is not None:  # the out-of-distribution score reads the frame's geometry
    wanted += ['shape', 'angle'] + ['links'] * ('links' in stages_lib.names_of(run.params))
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
  sizes = (run.calibration or {}).get('frame_sizes') or []
  if sizes and list(frame.shape[:2]) not in [list(hw) for hw in sizes]:
    trained = ', '.join(f'{w}x{h}' for h, w in sizes)
    raise RecordingError('frame 0', f'is {frame.shape[1]}x{frame.shape[0]}, but {run.workdir} was trained on '
                         f'{trained} frames: the shape and flow would not mean what they meant in training '
                         '(record at that size, or train on this rig)')
  for k in ('tissue_angle_deg', 'mm_per_px'):
    if k not in meta:
      raise ConfigError(f'stream metadata: {k} is required')
  if background is not None and np.asarray(background).shape != frame.shape:
    raise RecordingError('the background plate', f'is {np.asarray(background).shape}, the frames are {frame.shape}')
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
    batch['geometry'] = pipeline_lib.geometry_inputs(
        raw['shape'][None], np.asarray(out['links'])[None] if cfg.model.use_links else None,
        use_moments=cfg.model.use_moments, use_links=cfg.model.use_links)[None]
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


FLAGS = ('tip_not_found', 'unlike_training')  # the CSV's flag column: why an estimate is doubtful
CSV_HEADER = ('frame', 't', 'fx', 'fz', 'fx_lo', 'fx_hi', 'fz_lo', 'fz_hi', 'ood', 'flag', 'latency_s')


@dataclasses.dataclass(frozen=True)
class Assessment:
  """How far to trust one frame's estimate: the interval at the run's nominal level (None without
  a calibration), the out-of-distribution score and the flag ('' when nothing is wrong)."""
  lo: np.ndarray | None
  hi: np.ndarray | None
  ood: float | None
  flag: str


def assess(run: Run, state: Mapping[str, Any], force: np.ndarray) -> Assessment:
  """The interval and the out-of-distribution score of the frame `step` just estimated `force` for,
  as `cforce.evaluate` computes them offline (`cforce.calibration`)."""
  cal = run.calibration
  if cal is None:
    return Assessment(None, None, None, '')
  out = state['outputs']
  example = {'shape': np.asarray(out['shape'])[None], 'angle': np.asarray(out['angle'], np.float64).reshape(1)}
  if 'links' in out:
    example['links'] = np.asarray(out['links'])[None]
  score = calibration_lib.ood_score(cal['ood'], calibration_lib.ood_features(example))
  lo = hi = None
  if cal['intervals'] is not None:
    lo, hi = (x[0] for x in calibration_lib.interval(cal['intervals'], np.asarray(force)[None], score, cal['level']))
  score = float(score[0])
  flag = ('tip_not_found' if not bool(out.get('angle_valid', True)) else
          'unlike_training' if score > cal['ood']['threshold'] else '')
  return Assessment(lo, hi, score, flag)


def ood_scores(run: Run, frames: Sequence[np.ndarray], meta: Mapping[str, Any], *, background=None,
               name: str = '') -> tuple[np.ndarray, list[str]]:
  """(T,) out-of-distribution scores of `frames` streamed through `run` (inf where the tip electrode is
  not found, the frames the stream doubts most) and their (T,) flags ('' where none)."""
  state, scores, flags = init(run, frames[0], meta, background=background, name=name), [], []
  for frame in frames:
    state, force = step(run, state, frame)
    a = assess(run, state, force)
    scores.append(np.inf if a.flag == 'tip_not_found' else a.ood)
    flags.append(a.flag)
  return np.asarray(scores, np.float64), flags


def csv_row(n: int, t: float, force: np.ndarray, a: Assessment, latency: float) -> list[str]:
  """One row of the stream's CSV (`CSV_HEADER`); the interval and score are empty without a calibration."""
  band = [''] * 4 if a.lo is None else [f'{v:.7f}' for v in (a.lo[0], a.hi[0], a.lo[1], a.hi[1])]
  return [str(n), f'{float(t):.6f}', f'{force[0]:.7f}', f'{force[1]:.7f}', *band,
          '' if a.ood is None else f'{a.ood:.4f}', a.flag, f'{latency:.6f}']


def stream_frames(run: Run, frames, meta, *, background=None, name: str = '', writer=None,
                  video_out=None, plot=None) -> dict[str, Any]:
  """Streams `frames` ((t, frame) pairs) through `run`; each row (`CSV_HEADER`) goes to the csv
  `writer`, each annotated frame to `video_out(frame, force, assessment)` and each force to
  `plot(t, force)`. Returns a latency summary and the count of each flag."""
  state, latencies, timings, n = None, [], {}, 0
  flags = dict.fromkeys(FLAGS, 0)
  for t, frame in frames:
    start = time.perf_counter()
    if state is None:
      state = init(run, frame, meta, background=background, name=name)
    state, force = step(run, state, frame, timings)
    a = assess(run, state, force)
    latency = time.perf_counter() - start
    latencies.append(latency)
    if a.flag:
      flags[a.flag] += 1
    if writer is not None:
      writer.writerow(csv_row(n, t, force, a, latency))
    if video_out is not None:
      video_out(frame, force, a)
    if plot is not None:
      plot(float(t), force)
    n += 1
  if n == 0:
    raise RecordingError(name or 'the source', 'no frames to stream')
  lat = np.asarray(latencies[1:] or latencies)  # the first frame pays for compilation
  return {'frames': n, 'latency_median_s': float(np.median(lat)), 'latency_p95_s': float(np.percentile(lat, 95)),
          'first_frame_s': float(latencies[0]), 'stage_s': {k: v / n for k, v in timings.items()},
          'flags': flags}
