"""`python -m cforce.prepare --raw DIR --out DIR [--image_size N ...]`: recordings -> the prepared TFDS dataset.

For every recording under --raw (cforce.data.recording.list_recordings), per frame t:
  * shape: ViBe foreground (cforce.preprocess.vibe, initialised from the recording's background plate
    when it has one, else from frame 0) -> the frame masked by it, cropped/resized to S x S
    (cforce.preprocess.shape);
  * angle: tip angle relative to the tissue (cforce.preprocess.tip_angle) from the frame, the
    recording's meta mm_per_px and tissue_angle_deg;
  * flow: TV-L1 (cforce.preprocess.tvl1, paper parameters by default) from gray frame t-1 to t (zeros
    at t = 0), cropped/resized with the same window as the shape image, vectors rescaled to px of the
    S x S crop, encoded to uint8 (cforce.preprocess.flow_encoding, clip +-flow_bound px);
then writes cforce.data.dataset (one example per sequence; flow_stack L is metadata, stacking happens
at read time). These are the stages of the frame pipeline (`cforce.preprocess.stages`), which
`cforce.stream` runs frame by frame; a further registered stage joins with `stage_names`, and its
features are written beside these.

Speed: TV-L1 dominates. `flow_scale` < 1 computes it on frames resized by that factor (antialiased
bilinear) and is the one knob that trades accuracy for time; the default 1.0 is the paper's full
resolution. Every stage is jit-compiled once per frame size and runs frame by frame (TV-L1 per frame
pair), dispatched asynchronously; the flow runs in a second thread beside ViBe, the shape images and
the tip angles (the stages' groups). tools/profile_prepare.py times each stage.

Beam: with `beam` (`--beam`, pipeline options passed through `--beam_options`) the per-recording work
runs as an Apache Beam pipeline, one element per recording, and TFDS's Beam writer shards the
dataset, on the runner the options name: by default the DirectRunner with one worker process per CPU
core. The cache, the identity check and the dataset written are the same as without Beam.

Reruns: each recording's example is cached in <out>/cache/<name>-<key>.npz, the key hashing the
recording's bytes and every parameter, so an interrupted run resumes where it stopped; a finished
dataset whose metadata shows the same parameters and recordings is left alone. The dataset is built in
a hidden temp folder and renamed into place at the end, so an interrupted run never leaves one that
looks complete. The cache may be deleted at any time (--drop_cache deletes it after a build).
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import inspect
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time
from typing import Any, Iterator, Mapping, Sequence

from absl import flags
import numpy as np
import tqdm

import cforce
from cforce import cli
from cforce import lock
from cforce.data import dataset
from cforce.data import recording as recording_lib
from cforce.errors import ConfigError, RecordingError, cli_main, quiet_loggers
from cforce.preprocess import flow_encoding, shape, tip_angle, tvl1, vibe
from cforce.preprocess import stages as stages_lib

# Bumped whenever the meaning of a prepared example changes, so older caches are not reused.
FORMAT = 1
CACHE_DIR = "cache"


# --------------------------------------------------------------------------------------------------
# Parameters.


def _check_keys(group: str, given: Mapping[str, Any], fn) -> dict[str, Any]:
  allowed = [n for n, p in inspect.signature(fn).parameters.items() if p.kind == p.KEYWORD_ONLY]
  unknown = sorted(set(given) - set(allowed))
  if unknown:
    raise ConfigError(f"{group}: unknown parameter(s) {', '.join(unknown)}; "
                      f"known: {', '.join(allowed)}")
  return dict(given)


def make_params(*, image_size: int = 224, flow_stack: int = 1,
                flow_bound: float = flow_encoding.DEFAULT_BOUND, flow_scale: float = 1.0,
                seed: int = 0, vibe_params: Mapping[str, Any] | None = None,
                tvl1_params: Mapping[str, Any] | None = None,
                tip_angle_params: Mapping[str, Any] | None = None,
                shape_params: Mapping[str, Any] | None = None,
                stage_names: Sequence[str] = stages_lib.DEFAULT,
                stage_params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
  """The JSON-serialisable parameter record of a prepared dataset (see `prepare` for the fields)."""
  if image_size < 8:
    raise ConfigError(f"image_size: must be at least 8, got {image_size}")
  if flow_stack < 1:
    raise ConfigError(f"flow_stack: must be at least 1, got {flow_stack}")
  if not flow_bound > 0:
    raise ConfigError(f"flow_bound: must be positive, got {flow_bound}")
  if not 0 < flow_scale <= 1:
    raise ConfigError(f"flow_scale: must lie in (0, 1], got {flow_scale}")
  return {
      "image_size": int(image_size),
      "flow_stack": int(flow_stack),
      "flow_bound": float(flow_bound),
      "flow_scale": float(flow_scale),
      "seed": int(seed),
      "vibe": _check_keys("vibe", vibe_params or {}, vibe.init),
      "tvl1": _check_keys("tvl1", tvl1_params or {}, tvl1.tvl1_flow),
      "tip_angle": _check_keys("tip_angle", tip_angle_params or {}, tip_angle.tip_angle),
      "shape": _check_keys("shape", shape_params or {}, shape.shape_images),
      "stages": list(_check_stages(stage_names, stage_params or {})),
      **{name: dict(v) for name, v in (stage_params or {}).items()},
      "format": FORMAT,
  }


_BUILT_IN_GROUPS = ("vibe", "tvl1", "tip_angle", "shape")


def _check_stages(names: Sequence[str], stage_params: Mapping[str, Any]) -> tuple[str, ...]:
  """The pipeline's stage names, checked (`stages.resolve`); `stage_params` may only name its stages."""
  names = tuple(names)
  stages_lib.resolve(names)
  unknown = sorted(set(stage_params) - set(names) | set(stage_params) & set(_BUILT_IN_GROUPS))
  if unknown:
    raise ConfigError(f"stage parameters for {', '.join(unknown)}: not a further stage of the pipeline "
                      f"{', '.join(names)}")
  return names


def _digest(*parts: Any) -> str:
  h = hashlib.blake2b(digest_size=16)
  for p in parts:
    h.update(json.dumps(p, sort_keys=True).encode())
  return h.hexdigest()


def fingerprint(rec_dir: pathlib.Path) -> str:
  """Hash of every file's relative path and bytes in a recording folder (hidden files skipped)."""
  h = hashlib.blake2b(digest_size=16)
  for p in sorted(rec_dir.rglob("*")):
    rel = p.relative_to(rec_dir)
    if p.is_dir() or any(part.startswith(".") for part in rel.parts):
      continue
    h.update(str(rel).encode() + b"\0")
    with open(p, "rb") as f:
      for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    h.update(b"\0")
  return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# One recording.


def compute_example(rec: recording_lib.Recording, params: Mapping[str, Any],
                    progress: tqdm.tqdm | None = None) -> tuple[dict[str, Any], dict[str, int]]:
  """The prepared example of one recording: the frame pipeline (`cforce.preprocess.stages`) over
  its frames, and the recording's force and metadata.

  Args:
    rec: a loaded recording.
    params: from `make_params`.
    progress: optional bar advanced by one per frame of flow.

  Returns:
    (example, stats): example with every feature of the pipeline (by default shape (T,S,S,3) uint8,
    flow (T,S,S,2) uint8, angle (T,) float32 deg), force (T,2) float32 N, frame_times (T,) float32 s,
    length, amplitude_mm, frequency_hz, tissue_angle_deg, name; stats {'angle_missing': frames
    without a detected tip electrode}.
  """
  names = stages_lib.names_of(params)
  ctx = stages_lib.Context(params=params, first_frame=rec.frames[0], meta=rec.meta, background=rec.background,
                           name=rec.name)
  def on_frame(stage):
    if stage == "flow" and progress is not None:
      progress.update(1)

  outputs = stages_lib.run_sequence(names, ctx, rec.frames, on_frame)
  specs = stages_lib.feature_specs(names)
  example = {k: np.asarray(outputs[k], spec.dtype) for k, spec in specs.items()}
  example.update({
      "force": np.asarray(rec.force, np.float32),
      "frame_times": np.asarray(rec.frame_times, np.float32),
      "length": np.int32(rec.num_frames),
      "amplitude_mm": np.float32(rec.meta["amplitude_mm"]),
      "frequency_hz": np.float32(rec.meta["frequency_hz"]),
      "tissue_angle_deg": np.float32(rec.meta["tissue_angle_deg"]),
      "name": rec.name,
  })
  missing = int((~outputs["angle_valid"]).sum()) if "angle_valid" in outputs else 0
  return example, {"angle_missing": missing}


# --------------------------------------------------------------------------------------------------
# Cache of finished examples.


_STAT_PREFIX = "stat_"


def _save_example(path: pathlib.Path, example: Mapping[str, Any], stats: Mapping[str, int]) -> None:
  fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent)
  arrays = {**{k: np.asarray(v) for k, v in example.items()},
            **{_STAT_PREFIX + k: np.asarray(v) for k, v in stats.items()}}
  try:
    with os.fdopen(fd, "wb") as f:
      np.savez_compressed(f, **arrays)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


def _load_example(path: pathlib.Path) -> tuple[dict[str, Any], dict[str, int]]:
  with np.load(path, allow_pickle=False) as z:
    ex = {k: z[k] for k in z.files if not k.startswith(_STAT_PREFIX)}
    stats = {k[len(_STAT_PREFIX):]: int(z[k]) for k in z.files if k.startswith(_STAT_PREFIX)}
  ex["name"] = str(ex["name"])
  for k in ("length", "amplitude_mm", "frequency_hz", "tissue_angle_deg"):
    ex[k] = ex[k][()]
  return ex, stats


# --------------------------------------------------------------------------------------------------
# Computing the examples: in this process, or as a Beam pipeline.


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
        example, stats = compute_example(rec, params, frame_bar if progress else None)
      _save_example(entries[p.name], example, stats)
      bar.update(1)


# The DirectRunner's multi-process mode: every core works on its own recordings. Its workers log
# every bundle and their own start-up flags; errors still show. The options a user passes override
# these, so any other runner takes them as given.
DEFAULT_BEAM_OPTIONS = {"runner": "DirectRunner", "direct_running_mode": "multi_processing",
                        "direct_num_workers": "0", "default_sdk_harness_log_level": "ERROR"}


def _import_beam():
  try:
    with quiet_loggers(""):  # Beam warns at import about Google Cloud clients a local pipeline never uses
      import apache_beam as beam
  except ImportError as e:
    raise ConfigError("--beam needs Apache Beam, which is not installed: "
                      "pip install 'cforce[beam]'") from e
  return beam


def beam_options(spec: str) -> Any:
  """Beam pipeline options from TFDS's comma-separated form, over `DEFAULT_BEAM_OPTIONS`.

  Args:
    spec: e.g. "direct_num_workers=2" or "runner=FlinkRunner,flink_master=host:8081"; "" for the
      defaults. Flags without a value ("save_main_session") are switched on.

  Returns:
    An `apache_beam.options.pipeline_options.PipelineOptions`.

  Raises:
    ConfigError: an option that no Beam options class knows (Beam itself would drop it with a
      warning), or Apache Beam not installed.
  """
  beam = _import_beam()
  given = {}
  for item in filter(None, (i.strip() for i in spec.split(","))):
    key, sep, value = item.partition("=")
    given[key.strip().lstrip("-")] = value.strip() if sep else None
  merged = {**DEFAULT_BEAM_OPTIONS, **given}
  flags = [f"--{k}" if v is None else f"--{k}={v}" for k, v in merged.items()]
  options = beam.options.pipeline_options.PipelineOptions(flags)
  with quiet_loggers("apache_beam"):  # it would warn of the unknown ones before the error below names them
    known = options.get_all_options(retain_unknown_options=False)
    everything = options.get_all_options(retain_unknown_options=True)
  unknown = sorted(k for k in everything if k not in known)
  if unknown:
    raise ConfigError(f"--beam_options: unknown Beam pipeline option(s) {', '.join(unknown)}")
  return options


def _compute_into_cache(job: tuple[str, str], params: Mapping[str, Any]) -> str:
  """A Beam worker's step: one recording (its folder) into its cache entry; returns the entry."""
  path, entry = job
  if not os.path.exists(entry):  # a bundle that a runner retries finds the work done
    example, stats = compute_example(recording_lib.load_recording(pathlib.Path(path)), params)
    _save_example(pathlib.Path(entry), example, stats)
  return entry


def _load_cached(entry: str) -> dict[str, Any]:
  return _load_example(pathlib.Path(entry))[0]


def _compute_with_beam(todo: list[pathlib.Path], entries: Mapping[str, pathlib.Path],
                       params: Mapping[str, Any], options: Any) -> None:
  """Computes each recording of `todo` into its cache entry, one Beam element per recording."""
  beam = _import_beam()
  jobs = [(str(p), str(entries[p.name])) for p in todo]
  with quiet_loggers("apache_beam"), beam.Pipeline(options=options) as pipeline:
    _ = (pipeline
         | "Recordings" >> beam.Create(jobs)
         | "Spread" >> beam.Reshuffle()  # one recording per bundle wherever the runner allows
         | "Prepare" >> beam.Map(_compute_into_cache, params=dict(params)))
  missing = [p.name for p in todo if not entries[p.name].exists()]
  if missing:
    raise RecordingError(todo[0].parent, f"the Beam pipeline left no example for {', '.join(missing)}")


# --------------------------------------------------------------------------------------------------
# The whole dataset.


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
  options = None if beam is None else beam_options(beam)
  params = make_params(image_size=image_size, flow_stack=flow_stack, flow_bound=flow_bound,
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
  prints = {p.name: fingerprint(p) for p in rec_dirs}
  identity = {"params": params, "recordings": prints}
  identity_digest = _digest(identity)
  if not force and dataset.is_complete(out_dir):
    if dataset.dataset_info(out_dir).get("identity") == identity_digest:
      return out_dir

  cache = out_dir / CACHE_DIR
  cache.mkdir(parents=True, exist_ok=True)
  dataset.remove_incomplete(out_dir)
  # flow_stack only tells readers how to stack, so it does not key the per-recording work.
  work = {k: v for k, v in params.items() if k != "flow_stack"}
  entries = {p.name: cache / f"{p.name}-{_digest(work, prints[p.name])}.npz" for p in rec_dirs}
  todo = [p for p in rec_dirs if not entries[p.name].exists()]
  # Validate every recording still to do before the long work starts, so a bad one fails fast.
  for p in todo:
    recording_lib.load_recording(p)

  if beam_options is None:
    _compute_locally(todo, entries, params, progress=progress, done=len(rec_dirs) - len(todo))
  elif todo:
    _compute_with_beam(todo, entries, params, beam_options)
  for p in todo:
    for stale in cache.glob(f"{p.name}-*.npz"):
      if stale.name.rsplit("-", 1)[0] == p.name and stale != entries[p.name]:  # other parameters
        stale.unlink()

  lengths, angle_missing = {}, {}
  for p in rec_dirs:
    with np.load(entries[p.name], allow_pickle=False) as z:  # reads only the members asked for
      lengths[p.name] = int(z["length"])
      angle_missing[p.name] = int(z[_STAT_PREFIX + "angle_missing"])
  metadata = {
      **{k: params[k] for k in ("image_size", "flow_stack", "flow_bound", "flow_scale")},
      "params": params,
      "recordings": prints,
      "raw_dir": str(raw_dir),
      "num_sequences": len(rec_dirs),
      "num_frames": int(sum(lengths.values())),
      "lengths": lengths,
      "angle_missing": angle_missing,
      "cforce_version": cforce.__version__,
      "identity": identity_digest,
  }

  def cached_examples() -> Iterator[dict[str, Any]]:
    for p in rec_dirs:
      yield _load_example(entries[p.name])[0]

  examples = cached_examples
  if beam_options is not None:
    beam = _import_beam()
    examples = ("CachedExamples" >> beam.Create([str(entries[p.name]) for p in rec_dirs])
                | "Spread" >> beam.Reshuffle() | "Load" >> beam.Map(_load_cached))
  dataset.write(out_dir, image_size=params["image_size"], metadata=metadata, examples=examples,
                progress=progress, beam_options=beam_options,
                stage_features=stages_lib.feature_specs(stages_lib.names_of(params)))
  if not keep_cache:
    shutil.rmtree(cache, ignore_errors=True)
  return out_dir


# --------------------------------------------------------------------------------------------------
# CLI.


def _key_values(items: list[str] | None, flag: str) -> dict[str, Any]:
  out = {}
  for item in items or []:
    name, sep, value = item.partition("=")
    if not sep or not name:
      raise ConfigError(f"{flag} {item!r}: expected KEY=VALUE")
    try:
      out[name] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      out[name] = value
  return out


def _flags() -> flags.FlagValues:
  fv = flags.FlagValues()
  flags.DEFINE_string("raw", None, "folder of recording folders", flag_values=fv)
  flags.DEFINE_string("out", None, "dataset folder (TFDS data_dir)", flag_values=fv)
  flags.DEFINE_integer("image_size", 224, "S of the S x S images", flag_values=fv)
  flags.DEFINE_integer("flow_stack", 1, "L flow steps per input, stacked at read time", flag_values=fv)
  flags.DEFINE_float("flow_bound", flow_encoding.DEFAULT_BOUND, "flow clip bound, px of the crop", flag_values=fv)
  flags.DEFINE_float("flow_scale", 1.0, "run TV-L1 on frames resized by this factor, e.g. 0.5 (1.0 = full res)",
                     flag_values=fv)
  flags.DEFINE_integer("seed", 0, "ViBe seed", flag_values=fv)
  for group in ("vibe", "tvl1", "tip_angle", "shape"):
    flags.DEFINE_multi_string(group, [], f"override a {group} parameter, KEY=VALUE (repeatable)", flag_values=fv)
  flags.DEFINE_boolean("force", False, "rebuild even if up to date", flag_values=fv)
  flags.DEFINE_boolean("skip_bad", False, "leave out (and list) folders that are not valid recordings instead "
                       "of stopping", flag_values=fv)
  flags.DEFINE_boolean("drop_cache", False, "delete the per-recording cache after a successful build",
                       flag_values=fv)
  flags.DEFINE_boolean("progress", True, "show progress bars", flag_values=fv)
  flags.DEFINE_boolean("beam", False, "run the work as an Apache Beam pipeline (default: DirectRunner, one "
                       "worker process per core)", flag_values=fv)
  flags.DEFINE_string("beam_options", None, "Beam pipeline options, comma-separated, e.g. direct_num_workers=2 "
                      "or runner=FlinkRunner,flink_master=HOST:8081 (implies --beam)", flag_values=fv)
  return fv


def main(argv: list[str] | None = None) -> int:
  """argv: the flags (without the program name); None reads sys.argv."""
  argv = sys.argv[1:] if argv is None else list(argv)
  fv = cli.parse(["python -m cforce.prepare", *argv], _flags(),
                 "python -m cforce.prepare --raw DIR --out DIR [--image_size N] [--flow_stack L] "
                 "[--flow_scale F] [--flow_bound PX] [--tvl1 K=V ...] [--vibe K=V ...] [--beam]")
  cli.require(fv, "raw", "out")
  beam = fv.beam_options if fv.beam_options is not None else ("" if fv.beam else None)
  start = time.perf_counter()
  out = prepare(fv.raw, fv.out, image_size=fv.image_size, flow_stack=fv.flow_stack,
                flow_bound=fv.flow_bound, flow_scale=fv.flow_scale, seed=fv.seed,
                vibe_params=_key_values(fv.vibe, "--vibe"),
                tvl1_params=_key_values(fv.tvl1, "--tvl1"),
                tip_angle_params=_key_values(fv.tip_angle, "--tip_angle"),
                shape_params=_key_values(fv.shape, "--shape"), keep_cache=not fv.drop_cache,
                force=fv.force, progress=fv.progress, skip_bad=fv.skip_bad, beam=beam)
  info = dataset.dataset_info(out)
  print(f"dataset {dataset.version_dir(out)}: {info['num_sequences']} sequences, "
        f"{info['num_frames']} frames, S={info['image_size']} "
        f"({time.perf_counter() - start:.1f} s)")
  return 0


if __name__ == "__main__":
  sys.exit(cli_main(main)())
