"""The whole dataset: `prepare(raw_dir, out_dir, ...)` finds or builds it (see the package doc)."""

from __future__ import annotations

import os
import pathlib
import shutil
import sys
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import tqdm

import cforce
from cforce import lock
from cforce.data import dataset
from cforce.data import recording as recording_lib
from cforce.errors import ConfigError, RecordingError
from cforce.preparation import beam as beam_lib
from cforce.preparation import cache as cache_lib
from cforce.preparation import compute
from cforce.preparation import params as params_lib
from cforce.preprocess import flow_encoding
from cforce.preprocess import stages as stages_lib


def _compute_locally(todo: list[pathlib.Path], entries: Mapping[str, pathlib.Path],
                     params: Mapping[str, Any], *, progress: bool, done: int) -> None:
  """Computes each recording of `todo` into its cache entry, one after another."""
  with tqdm.tqdm(total=done + len(todo), initial=done, desc="prepare", unit="rec",
                 disable=not progress) as bar:
    for p in todo:
      rec = recording_lib.load_recording(p)
      bar.set_postfix_str(p.name)
      with tqdm.tqdm(total=rec.num_frames, desc=f"flow {p.name}", unit="frame",
                     leave=False, disable=not progress) as frame_bar:
        example, stats = compute.compute_example(rec, params, frame_bar if progress else None)
      cache_lib.save_example(entries[p.name], example, stats)
      bar.update(1)


def prepare(raw_dir: str | os.PathLike, out_dir: str | os.PathLike, *, image_size: int = 224,
            flow_stack: int = 1, flow_bound: float = flow_encoding.DEFAULT_BOUND,
            flow_scale: float = 1.0, seed: int = 0,
            vibe_params: Mapping[str, Any] | None = None,
            tvl1_params: Mapping[str, Any] | None = None,
            tip_angle_params: Mapping[str, Any] | None = None,
            shape_params: Mapping[str, Any] | None = None,
            stage_names: Sequence[str] = stages_lib.DEFAULT,
            stage_params: Mapping[str, Mapping[str, Any]] | None = None, keep_cache: bool = True,
            force: bool = False, progress: bool = True, skip_bad: bool = False,
            beam: str | None = None) -> pathlib.Path:
  """Builds (or finds) the prepared dataset of the recordings in raw_dir.

  Args:
    raw_dir: folder of recording folders.
    out_dir: TFDS data_dir of the dataset (config.data.dir); see cforce.data.dataset for the layout.
    image_size: S, side of the square shape and flow images (224 for the paper's ResNets).
    flow_stack: L, steps stacked per flow input at read time (metadata only; 1 = the paper's flow of
      two frames; 10 = the UCF101 two-stream networks' 20-channel input).
    flow_bound: flow clip bound in px of the S x S crop (flow_encoding.DEFAULT_BOUND = 4).
    flow_scale: resolution factor at which TV-L1 runs (1.0 = full resolution, as the paper).
    seed: seed of the ViBe randomness (each recording folds in a hash of its name).
    vibe_params, tvl1_params, tip_angle_params, shape_params: keyword overrides of vibe.init,
      tvl1.tvl1_flow, tip_angle.tip_angle and shape.shape_images (paper values by default).
    stage_names: the frame pipeline, registered `cforce.preprocess.stages` in order (default: vibe,
      shape, tip_angle, flow); stage_params: {stage: parameters} of the stages beyond those four.
    keep_cache: keep <out>/cache after a successful build (lets a later build with more recordings
      reuse the finished ones); False deletes it.
    force: rebuild even when a finished dataset with the same parameters is there.
    progress: tqdm bars over recordings and flow frames.
    skip_bad: leave out, and list on stderr, folders under raw_dir that are not valid recordings
      (default: stop at the first, so the dataset never shrinks without a word).
    beam: None computes the recordings one after another in this process; a string runs that work,
      and the dataset's writing, as an Apache Beam pipeline with these options (`beam_options`:
      comma-separated KEY=VALUE, "" for the defaults: the DirectRunner, one worker process per core).
      The raw and output folders must be reachable at the same paths from every worker.

  Returns:
    out_dir as a Path; read it with cforce.data.dataset.read_all(out_dir).

  Raises:
    RecordingError: the first invalid recording or non-recording folder (all are validated before any
      is processed); with `skip_bad` those are left out, each named on stderr, instead.
    ConfigError: an unknown or invalid parameter or Beam option, or `beam` without Apache Beam.
  """
  options = None if beam is None else beam_lib.beam_options(beam)
  params = params_lib.make_params(image_size=image_size, flow_stack=flow_stack, flow_bound=flow_bound,
                       flow_scale=flow_scale, seed=seed, vibe_params=vibe_params,
                       tvl1_params=tvl1_params, tip_angle_params=tip_angle_params,
                       shape_params=shape_params, stage_names=stage_names, stage_params=stage_params)
  out = pathlib.Path(out_dir)
  if out.exists() and not out.is_dir():
    raise ConfigError(f"{out}: is a file, not a dataset folder")
  # Beside the dataset, not in it: --force deletes and rebuilds the dataset's folder.
  with lock.exclusive(out.absolute().parent / f".{out.name}{lock.LOCK_NAME}", "dataset"):
    return _build(pathlib.Path(raw_dir).resolve(), out, params, keep_cache=keep_cache, force=force,
                  progress=progress, skip_bad=skip_bad, beam_options=options)


def _build(raw_dir: pathlib.Path, out_dir: pathlib.Path, params: Mapping[str, Any], *, keep_cache: bool,
           force: bool, progress: bool, skip_bad: bool, beam_options: Any) -> pathlib.Path:
  """The body of `prepare` (parameters from `make_params`), run under the dataset's lock."""
  rec_dirs = recording_lib.list_recordings(raw_dir, skip_bad=skip_bad)
  if skip_bad:  # leave out the recordings that do not validate, and say which and why
    good = []
    for p in rec_dirs:
      try:
        recording_lib.load_recording(p)
        good.append(p)
      except RecordingError as e:
        print(f"cforce: skipping {p.name}: {e}", file=sys.stderr)
    if not good:
      raise RecordingError(raw_dir, "no valid recording left after skipping the bad ones")
    rec_dirs = good
  prints = {p.name: params_lib.fingerprint(p) for p in rec_dirs}
  identity = {"params": params, "recordings": prints}
  identity_digest = params_lib.digest(identity)
  if not force and dataset.is_complete(out_dir):
    if dataset.dataset_info(out_dir).get("identity") == identity_digest:
      return out_dir

  cache = out_dir / cache_lib.CACHE_DIR
  cache.mkdir(parents=True, exist_ok=True)
  dataset.remove_incomplete(out_dir)
  # flow_stack only tells readers how to stack, so it does not key the per-recording work.
  work = {k: v for k, v in params.items() if k != "flow_stack"}
  entries = {p.name: cache / f"{p.name}-{params_lib.digest(work, prints[p.name])}.npz" for p in rec_dirs}
  todo = [p for p in rec_dirs if not entries[p.name].exists()]
  # Validate every recording still to do before the long work starts, so a bad one fails fast.
  for p in todo:
    recording_lib.load_recording(p)

  if beam_options is None:
    _compute_locally(todo, entries, params, progress=progress, done=len(rec_dirs) - len(todo))
  elif todo:
    beam_lib.compute_all(todo, entries, params, beam_options)
  for p in todo:
    for stale in cache.glob(f"{p.name}-*.npz"):
      if stale.name.rsplit("-", 1)[0] == p.name and stale != entries[p.name]:  # other parameters
        stale.unlink()

  lengths, angle_missing = {}, {}
  for p in rec_dirs:
    with np.load(entries[p.name], allow_pickle=False) as z:  # reads only the members asked for
      lengths[p.name] = int(z["length"])
      angle_missing[p.name] = int(z[cache_lib.STAT_PREFIX + "angle_missing"])
  for p in rec_dirs:  # the tip reading's failures enter the model imputed: say where they are many
    if lengths[p.name] and angle_missing[p.name] > TIP_FAIL_REPORT * lengths[p.name]:
      print(f"cforce: {p.name}: tip angle not read on {angle_missing[p.name] / lengths[p.name]:.1%} of its frames",
            file=sys.stderr)
  # A recording without the tip electrode in any frame has no angle at all.
  blind = [p for p in rec_dirs if angle_missing[p.name] >= lengths[p.name]]
  if blind and skip_bad and len(blind) < len(rec_dirs):
    for p in blind:
      print(f"cforce: skipping {p.name}: the tip electrode is found in none of its frames", file=sys.stderr)
    rec_dirs = [p for p in rec_dirs if p not in blind]
    prints, lengths, angle_missing = ({p.name: d[p.name] for p in rec_dirs} for d in (prints, lengths, angle_missing))
    identity_digest = params_lib.digest({"params": params, "recordings": prints})
  elif blind:
    raise RecordingError(blind[0], f"the tip electrode is found in none of its {lengths[blind[0].name]} frames "
                         "(is the catheter in view, and the tip_angle thresholds right for this rig?)" +
                         (f"; {len(blind) - 1} more recordings alike" if len(blind) > 1 else ""))
  frame_sizes = sorted({recording_lib.frame_size(p) for p in rec_dirs})
  metadata = {
      **{k: params[k] for k in ("image_size", "flow_stack", "flow_bound", "flow_scale")},
      "params": params,
      "recordings": prints,
      "raw_dir": str(raw_dir),
      "num_sequences": len(rec_dirs),
      "num_frames": int(sum(lengths.values())),
      "lengths": lengths,
      "angle_missing": angle_missing,
      "frame_sizes": [list(hw) for hw in frame_sizes],
      "cforce_version": cforce.__version__,
      "identity": identity_digest,
  }

  def cached_examples() -> Iterator[dict[str, Any]]:
    for p in rec_dirs:
      yield cache_lib.load_example(entries[p.name])[0]

  examples = cached_examples
  if beam_options is not None:
    beam = beam_lib.import_beam()
    examples = ("CachedExamples" >> beam.Create([str(entries[p.name]) for p in rec_dirs])
                | "Spread" >> beam.Reshuffle() | "Load" >> beam.Map(beam_lib.load_cached))
  dataset.write(out_dir, image_size=params["image_size"], metadata=metadata, examples=examples,
                progress=progress, beam_options=beam_options,
                stage_features=stages_lib.feature_specs(stages_lib.names_of(params)))
  if not keep_cache:
    shutil.rmtree(cache, ignore_errors=True)
  return out_dir


_GROUPS = ('vibe', 'tvl1', 'tip_angle', 'shape')
TIP_FAIL_REPORT = 0.05  # fraction of a recording's frames without a tip reading that prepare reports


def prepare_like(raw_dir: str | os.PathLike, out_dir: str | os.PathLike, params: Mapping[str, Any],
                 **kwargs) -> pathlib.Path:
  """`prepare` with the parameter record of another dataset (`make_params`, its info's 'params'):
  recordings prepared exactly as a run's training data were. kwargs: `prepare`'s other options."""
  stage_names = tuple(params.get('stages', stages_lib.DEFAULT))
  core = {'image_size', 'flow_stack', 'flow_bound', 'flow_scale', 'seed', 'stages', 'format', *_GROUPS}
  return prepare(raw_dir, out_dir, image_size=int(params['image_size']), flow_stack=int(params['flow_stack']),
                 flow_bound=float(params['flow_bound']), flow_scale=float(params['flow_scale']),
                 seed=int(params.get('seed', 0)),
                 **{f'{g}_params': dict(params.get(g, {})) for g in _GROUPS},
                 stage_names=stage_names,
                 stage_params={k: dict(v) for k, v in params.items() if k not in core} or None, **kwargs)

