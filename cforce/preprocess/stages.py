"""The frame pipeline: every preprocessing stage declared once, run over a recording by `cforce.prepare`
and frame by frame by `cforce.stream`, so the two cannot compute different things.

A `Stage` is a pure pair with explicit state, as a live estimator needs it:

  init(ctx) -> state                      from the sequence's `Context` (first frame, metadata,
                                          background plate, parameters, name)
  step(state, inputs) -> (state, outputs) one frame: `inputs` holds 'frame' (H, W, 3) uint8 and the
                                          outputs of the stages it `needs`; `outputs` is a dict

Outputs named in the stage's `features` are written to the prepared dataset (one array per frame,
stacked over the sequence; their `FeatureSpec` gives shape and dtype) and handed to the network; the
others (a mask, an electrode's pose) only feed later stages. A stage may add `finish(stacked) ->
stacked`, which runs offline only, on the whole sequence's stacked outputs (the links fill the
frames before an entry is first read with its first reading, a look-ahead a live stream cannot
make). The tip angle is NaN where its electrode is not found, offline and live alike.

Stages are registered by name (`register`); a pipeline is an ordered tuple of names (`DEFAULT`:
vibe, shape, tip_angle, links, flow; `PAPER`, the paper's, lacks the links), recorded in the dataset's parameters (`params['stages']`). Each
stage's own parameters live under its name in those parameters. A new stage is one module (its
function), one `register` call and its name in the pipeline.

Running (`run_sequence`): stages are grouped by `group`; each group runs in its own thread, its
stages one after another over all frames (a stage's state stays on its own, so stage-major and
frame-major orders give the same values). TV-L1 ('flow') runs beside ViBe, the shape image and the tip
angle, whose small XLA programs alone would leave a second core idle.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import sys
import zlib
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cforce import registry
from cforce.data import dataset
from cforce.errors import ConfigError, RecordingError
from cforce.preprocess import flow_encoding, links, shape, tip_angle, tvl1
from cforce.preprocess import frames as frames_lib

KEY_CHUNK = 4096  # per-frame PRNG keys are split in chunks of this many (any sequence length)


FeatureSpec = dataset.FeatureSpec


@dataclasses.dataclass(frozen=True)
class Context:
  """What a stage's `init` may read about the sequence."""
  params: Mapping[str, Any]       # the dataset's parameters (cforce.prepare.make_params)
  first_frame: np.ndarray         # (H, W, 3) uint8
  meta: Mapping[str, Any]         # tissue_angle_deg, mm_per_px, ...
  background: np.ndarray | None   # the empty scene, (H, W, 3) uint8, when the recording has one
  name: str                       # the sequence name (seeds the stages' randomness)

  @property
  def frame_hw(self) -> tuple[int, int]:
    return tuple(self.first_frame.shape[:2])

  def box(self) -> shape.Box:
    """The crop window of the shape image, which the flow images share."""
    p = self.params['shape']
    return shape.crop_box(self.frame_hw, p.get('crop', 'full'), p.get('roi'))


@dataclasses.dataclass(frozen=True)
class Stage:
  name: str
  init: Callable[[Context], Any]
  step: Callable[[Any, Mapping[str, Any]], tuple[Any, dict[str, Any]]]
  needs: tuple[str, ...] = ()                  # outputs of earlier stages it reads
  features: Mapping[str, FeatureSpec] = dataclasses.field(default_factory=dict)
  finish: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None
  group: str = 'main'
  transient: tuple[str, ...] = ()              # outputs that only feed later stages


REGISTRY: registry.Registry[Stage] = registry.Registry('preprocessing stage', 'stages')
PAPER = ('vibe', 'shape', 'tip_angle', 'flow')
DEFAULT = ('vibe', 'shape', 'tip_angle', 'links', 'flow')


def names_of(params: Mapping[str, Any]) -> tuple[str, ...]:
  """The pipeline of a dataset's parameter record (records from before it was recorded: `PAPER`)."""
  return tuple(params.get('stages', PAPER))


register = REGISTRY.register


def resolve(names: Sequence[str]) -> tuple[Stage, ...]:
  """The stages of a pipeline, checked: known names, each need met by an earlier stage of its group."""
  stages, produced = [], {}
  for n in names:
    if n not in REGISTRY:
      raise ConfigError(f'stages: unknown preprocessing stage {n!r}; registered: {", ".join(REGISTRY)}')
    s = REGISTRY[n]
    for need in s.needs:
      if need not in produced:
        raise ConfigError(f'stages: {n!r} needs {need!r}, which no earlier stage produces')
      if produced[need] != s.group:
        raise ConfigError(f'stages: {n!r} (group {s.group!r}) needs {need!r} from group {produced[need]!r}')
    stages.append(s)
    for out in _outputs_of(s):
      produced[out] = s.group
  return tuple(stages)


def _outputs_of(stage: Stage) -> tuple[str, ...]:
  return tuple(stage.features) + stage.transient


def needed(names: Sequence[str], wanted: Sequence[str]) -> tuple[str, ...]:
  """The stages of pipeline `names` that the outputs `wanted` depend on, in pipeline order."""
  stages = resolve(names)
  producer = {out: s for s in stages for out in _outputs_of(s)}
  keep, todo = set(), [producer[w].name for w in wanted if w in producer]
  while todo:
    n = todo.pop()
    if n not in keep:
      keep.add(n)
      todo += [producer[need].name for need in REGISTRY[n].needs]
  return tuple(s.name for s in stages if s.name in keep)


def feature_specs(names: Sequence[str]) -> dict[str, FeatureSpec]:
  """Every dataset feature the pipeline `names` writes, in order."""
  return {k: v for s in resolve(names) for k, v in s.features.items()}


def init(names: Sequence[str], ctx: Context) -> dict[str, Any]:
  """{stage name: its state} before the sequence's first frame."""
  return {s.name: s.init(ctx) for s in resolve(names)}


def step(names: Sequence[str], states: Mapping[str, Any], frame: np.ndarray,
         timings: dict[str, float] | None = None, clock=None) -> tuple[dict[str, Any], dict[str, Any]]:
  """One frame through the pipeline, frame-major: (new states, every stage's outputs of this frame).
  With `timings` and `clock` (a `(name, fn) -> fn()` that times), each stage is timed."""
  values = {'frame': frame}
  new = dict(states)
  for s in resolve(names):
    run = (lambda s=s: s.step(new[s.name], values))
    new[s.name], out = run() if clock is None else clock(timings, s.name, run)
    values.update(out)
  values.pop('frame')
  return new, values


def _run_group(stages: Sequence[Stage], ctx: Context, frames: np.ndarray,
               on_frame: Callable[[str], None] | None) -> dict[str, np.ndarray]:
  columns: dict[str, list] = {'frame': list(frames)}
  for s in stages:
    state = s.init(ctx)
    outs: dict[str, list] = {}
    for t in range(len(frames)):
      state, out = s.step(state, {k: columns[k][t] for k in ('frame', *s.needs)})
      for k, v in out.items():
        outs.setdefault(k, []).append(v)
      if on_frame is not None:
        on_frame(s.name)
    columns.update(outs)
  columns.pop('frame')
  return columns


def run_sequence(names: Sequence[str], ctx: Context, frames: np.ndarray,
                 on_frame: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
  """The pipeline over a whole sequence (`frames` (T, H, W, 3) uint8): {output: (T, ...) array}
  for every feature and every transient output that is an array, after each stage's `finish`. `on_frame(stage name)` is called after each stage's step (progress bars)."""
  stages = resolve(names)
  groups: dict[str, list[Stage]] = {}
  for s in stages:
    groups.setdefault(s.group, []).append(s)
  ordered = list(groups.values())
  with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(ordered) - 1)) as pool:
    futures = [pool.submit(_run_group, g, ctx, frames, on_frame) for g in ordered[1:]]
    columns = _run_group(ordered[0], ctx, frames, on_frame)
    for f in futures:
      columns.update(f.result())
  out = {}
  for s in stages:
    stacked = {k: np.stack([np.asarray(v) for v in columns[k]]) for k in _outputs_of(s)
               if isinstance(columns[k][0], (np.ndarray, np.generic, jax.Array))}
    if s.finish is not None:
      stacked = s.finish(stacked)
    out.update(stacked)
  return out


# --------------------------------------------------------------------------------------------------
# The paper's stages.


def _vibe_init(ctx: Context):
  key = jax.random.fold_in(jax.random.key(int(ctx.params['seed'])), zlib.crc32(ctx.name.encode()))
  init_key, step_key = jax.random.split(key)
  base = ctx.first_frame if ctx.background is None else np.asarray(ctx.background)
  if base.shape != ctx.first_frame.shape:
    raise RecordingError('background', f'{base.shape} differs in size from the frames {ctx.first_frame.shape}')
  return {'model': frames_lib.vibe_init(init_key, base, **ctx.params['vibe']), 'step_key': step_key,
          'keys': jax.random.split(step_key, KEY_CHUNK), 't': 0}


def _vibe_step(state, inputs):
  t, keys = state['t'], state['keys']
  if t >= len(keys):
    keys = jax.random.split(state['step_key'], (t // KEY_CHUNK + 1) * KEY_CHUNK)
  model, mask = frames_lib.vibe_step(state['model'], inputs['frame'], keys[t])
  return {**state, 'model': model, 'keys': keys, 't': t + 1}, {'mask': mask}


def _shape_init(ctx: Context):
  p = ctx.params['shape']
  return {'box': jnp.asarray(ctx.box(), jnp.float32), 'size': int(ctx.params['image_size']),
          'opts': {k: p[k] for k in ('method', 'antialias') if k in p}}


def _shape_step(state, inputs):
  image = shape.masked_frame(inputs['frame'], inputs['mask'], state['box'], state['size'], **state['opts'])
  return state, {'shape': image}


def _tip_init(ctx: Context):
  """The reading's static sizes, once per sequence: the electrode width from params['tip_angle']
  (`electrode_width_mm`), else the recording's metadata checked against the tube width measured on
  the first frame against the background plate (`tip_angle.electrode_width`)."""
  opts = dict(ctx.params['tip_angle'])
  scale = float(ctx.meta['mm_per_px'])
  background = None if ctx.background is None else np.asarray(ctx.background)
  if background is not None and background.shape != ctx.first_frame.shape:
    raise RecordingError('background', f'{background.shape} differs in size from the frames {ctx.first_frame.shape}')
  if opts.get('electrode_width_mm') is None and opts.get('method', 'measured') == 'measured':
    measured = tip_angle.measure_width_px(ctx.first_frame, background)
    opts['electrode_width_mm'], source = tip_angle.electrode_width(ctx.meta, scale, measured)
    if source == 'nominal':
      print(f'cforce: {ctx.name}: tip electrode width neither given nor measurable on the first frame; '
            f'using {tip_angle.ELECTRODE_WIDTH_MM} mm', file=sys.stderr)
  return {'tissue': float(ctx.meta['tissue_angle_deg']), 'scale': scale, 'opts': opts,
          'background': None if background is None else jnp.asarray(background)}


def _tip_step(state, inputs):
  """A frame whose electrode is not found reads NaN with angle_valid False (live and offline alike:
  no held value, no 0); the consumers impute it (cforce.models.estimator)."""
  res = tip_angle.tip_angle(inputs['frame'], state['tissue'], state['scale'], state['background'], **state['opts'])
  valid = bool(res.valid)
  angle = np.float32(res.angle_deg) if valid else np.float32(np.nan)
  return state, {'angle': angle, 'angle_valid': np.bool_(valid), 'tip': res}


LINKS_PARAMS = ('windows_mm', 'electrode_length_mm')


def _links_init(ctx: Context):
  """The reading's catheter (params['links']: `windows_mm`, the straight stretches of its long links in
  mm behind the electrode's centre, as many as `links.WINDOWS_MM`, whose count fixes the feature's
  width; `electrode_length_mm`); the simulated catheter's when not given."""
  given = dict(ctx.params.get('links', {}))
  unknown = sorted(set(given) - set(LINKS_PARAMS))
  if unknown:
    raise ConfigError(f"links: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(LINKS_PARAMS)}")
  windows = tuple(tuple(float(v) for v in w) for w in given.get('windows_mm', links.WINDOWS_MM))
  if len(windows) != len(links.WINDOWS_MM) or not all(len(w) == 2 and 0 < w[0] < w[1] for w in windows):
    raise ConfigError(f'links.windows_mm: {len(links.WINDOWS_MM)} windows (start, end) with 0 < start < end '
                      f'mm behind the electrode, got {given.get("windows_mm")}')
  return {'tissue': float(ctx.meta['tissue_angle_deg']), 'scale': float(ctx.meta['mm_per_px']), 'last': None,
          'windows': windows,
          'electrode_mm': float(given.get('electrode_length_mm', links.ELECTRODE_LENGTH_MM))}


def _links_step(state, inputs):
  tip, frame = inputs['tip'], inputs['frame']
  values, ok = links.read(frame, np.asarray(tip.centroid_xy, np.float64), float(tip.axis_deg), bool(tip.valid),
                          state['tissue'], state['scale'], windows_mm=state['windows'],
                          electrode_length_mm=state['electrode_mm'])
  filled, last = links.carry_forward(values, ok, state['last'])
  out = np.concatenate([filled, [math.radians(state['tissue'])]]).astype(np.float32)
  return {**state, 'last': last}, {'links': out, 'links_ok': np.concatenate([ok, [True]])}


def _links_finish(stacked):
  """Offline, frames before an entry is first read take its first reading (live: 0 until then)."""
  return {**stacked, 'links': links.fill_leading(stacked['links'], stacked['links_ok'])}


def _flow_init(ctx: Context):
  p = ctx.params
  h, w = ctx.frame_hw
  grid = frames_lib.flow_grid(h, w, float(p['flow_scale']))
  s = int(p['image_size'])
  return {'grid': grid, 'box': frames_lib.flow_window(ctx.box(), h, w, grid), 'size': s,
          'bound': float(p['flow_bound']), 'tvl1': dict(p['tvl1']),
          'method': p['shape'].get('method', 'linear'), 'antialias': bool(p['shape'].get('antialias', True)),
          'prev': None, 'zero': np.full((s, s, 2), flow_encoding.ZERO_CODE, np.uint8)}


def _flow_step(state, inputs):
  gray = frames_lib.flow_gray(inputs['frame'], state['grid'])
  if state['prev'] is None:
    code = state['zero']  # no motion before the first frame
  else:
    field = tvl1.tvl1_flow(state['prev'], gray, **state['tvl1'])
    code = frames_lib.crop_encode(field, state['box'], state['size'], state['bound'], state['method'],
                                  state['antialias'])
  return {**state, 'prev': gray}, {'flow': code}


register(Stage('vibe', _vibe_init, _vibe_step, transient=('mask',)))
register(Stage('shape', _shape_init, _shape_step, needs=('mask',),
               features={'shape': dataset.DEFAULT_FEATURES['shape']}))
register(Stage('tip_angle', _tip_init, _tip_step, transient=('angle_valid', 'tip'),
               features={'angle': dataset.DEFAULT_FEATURES['angle']}))
register(Stage('links', _links_init, _links_step, needs=('tip',), finish=_links_finish, transient=('links_ok',),
               features={'links': FeatureSpec(lambda s: (links.num_features() + 1,), np.float32,
                                              'link bending (cforce.preprocess.links) and the tissue '
                                              'angle, radians')}))
register(Stage('flow', _flow_init, _flow_step, group='flow', features={'flow': dataset.DEFAULT_FEATURES['flow']}))
