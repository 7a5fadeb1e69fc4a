"""The prepared dataset: a TFDS array_record dataset, one example per sequence, read without TensorFlow.

On disk (``data_dir`` is what ``python -m cforce.prepare --out`` names and ``config.data.dir`` holds)::

  <data_dir>/cforce/1.0.0/dataset_info.json               TFDS split/shard info (file_format array_record)
  <data_dir>/cforce/1.0.0/features.json                   the feature spec below
  <data_dir>/cforce/1.0.0/metadata.json                   dataset-level metadata (`dataset_info`)
  <data_dir>/cforce/1.0.0/cforce-train.array_record-00000-of-0000N   the examples

The single split ``train`` holds every sequence; train/test splits and cross-validation folds are made
from the sequence metadata by cforce.data.pipeline. Read it with `read_all`, or with TFDS directly:
``tfds.builder_from_directory(f"{data_dir}/cforce/1.0.0").as_data_source()["train"]`` or
``tfds.data_source("cforce", data_dir=data_dir, split="train")`` (TFDS falls back to the files because
the builder class below is not registered by name).

Example keys (T frames, S = image_size):
  shape        (T, S, S, 3) uint8  frame masked by the ViBe foreground, cropped/resized to S x S
  flow         (T, S, S, 2) uint8  TV-L1 flow from frame t-1 to t in px of the S x S crop, encoded by
                                   cforce.preprocess.flow_encoding (zeros, i.e. code 128, at t = 0)
  angle        (T,) float32        tip angle relative to the tissue, degrees
  force        (T, 2) float32      (Fx, Fz) at the frame times, newtons
  frame_times  (T,) float32        seconds
  length int32, amplitude_mm, frequency_hz, tissue_angle_deg float32, name str

Writing goes through `tfds.core.GeneratorBasedBuilder.download_and_prepare`, which in TFDS 4.9.10 needs
no TensorFlow for these features: `Tensor` features serialise through TFDS's own numpy example
serializer and array_record writer (checked with TensorFlow absent; see tests/test_dataset.py).
The examples come either from a Python generator, written by this process, or from an Apache Beam
`PTransform`, which TFDS's Beam writer shuffles and shards on whatever runner the pipeline options
name; both give the same examples under the same keys (the sequence names).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import pathlib
import shutil
import tempfile
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np
import tensorflow_datasets as tfds

from cforce.errors import ConfigError, quiet_loggers

NAME = "cforce"
VERSION = "1.0.0"
SPLIT = "train"
_INCOMPLETE_PREFIX = ".incomplete-"


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
  """A per-frame output of a preprocessing stage, as the dataset stores it: its shape without the
  time axis given S = image_size, dtype, description and TFDS tensor encoding."""
  shape: Callable[[int], tuple[int, ...]]
  dtype: Any
  doc: str
  encoding: str = "none"


# What the paper's stages write (cforce.preprocess.stages.DEFAULT).
DEFAULT_FEATURES = {
    "shape": FeatureSpec(lambda s: (s, s, 3), np.uint8, "frame masked by the ViBe foreground, cropped/resized, RGB",
                         "zlib"),
    "flow": FeatureSpec(lambda s: (s, s, 2), np.uint8, "TV-L1 flow t-1 -> t, px of the crop, flow_encoding codes",
                        "zlib"),
    "angle": FeatureSpec(lambda s: (), np.float32, "tip angle relative to the tissue, degrees"),
}


def features(image_size: int, stage_features: Mapping[str, FeatureSpec] | None = None) -> tfds.features.FeaturesDict:
  """The feature spec of one example (one sequence) at S = image_size: the per-frame outputs of the
  frame pipeline's stages (`cforce.preprocess.stages.feature_specs`; None: `DEFAULT_FEATURES`), then
  the force, the frame times and the sequence's metadata."""
  s = int(image_size)
  stage_features = DEFAULT_FEATURES if stage_features is None else stage_features
  per_frame = {name: tfds.features.Tensor(shape=(None, *spec.shape(s)), dtype=spec.dtype, encoding=spec.encoding,
                                          doc=spec.doc) for name, spec in stage_features.items()}
  return tfds.features.FeaturesDict({
      **per_frame,
      "force": tfds.features.Tensor(shape=(None, 2), dtype=np.float32, doc="(Fx, Fz), newtons"),
      "frame_times": tfds.features.Tensor(shape=(None,), dtype=np.float32, doc="seconds"),
      "length": tfds.features.Scalar(dtype=np.int32, doc="number of frames T"),
      "amplitude_mm": tfds.features.Scalar(dtype=np.float32, doc="actuation amplitude, mm"),
      "frequency_hz": tfds.features.Scalar(dtype=np.float32, doc="actuation frequency, Hz"),
      "tissue_angle_deg": tfds.features.Scalar(dtype=np.float32, doc="tissue angle, degrees"),
      "name": tfds.features.Text(doc="recording folder name"),
  })


class CforceDataset(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """Writes prepared sequences; reading needs no code (TFDS reads the files it leaves)."""

  name = NAME
  VERSION = tfds.core.Version(VERSION)
  RELEASE_NOTES = {"1.0.0": "Shape, flow, tip angle and force per frame, one example per sequence."}
  # TFDS looks beside the builder's code for a download-checksums file; resolving that path for a
  # builder inside a package imports the `importlib_resources` backport, which TFDS 4.9.10 only
  # declares for Python < 3.9. Nothing is downloaded here, so there is no such file to find.
  code_path = None

  def __init__(self, *, data_dir: str | os.PathLike, image_size: int, metadata: dict[str, Any],
               examples: Callable[[], Iterable[dict[str, Any]]] | Any,
               stage_features: Mapping[str, Any] | None = None):
    """
    Args:
      data_dir: the TFDS data_dir the dataset is written under (``<data_dir>/cforce/1.0.0``).
      image_size: S of the shape and flow images.
      metadata: JSON-serialisable dataset-level metadata, stored in metadata.json.
      examples: either a zero-argument callable, called once at write time, yielding example dicts
        with the keys of `features`; or an Apache Beam PTransform applied to the pipeline's start
        that produces those dicts (then `download_and_prepare` needs Beam options or a runner).
      stage_features: the frame pipeline's features (`features`); None = the default pipeline's.
    """
    self._stage_features = stage_features
    self._image_size = int(image_size)
    self._metadata = dict(metadata)
    self._examples = examples
    super().__init__(data_dir=os.fspath(data_dir), file_format="array_record")

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(
        builder=self,
        description="cforce catheter contact-force sequences: ViBe shape image, TV-L1 flow, tip "
                    "angle and (Fx, Fz) force per frame; one example per recorded sequence.",
        features=features(self._image_size, self._stage_features),
        metadata=tfds.core.MetadataDict(self._metadata),
    )

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download: examples come from cforce.prepare
    if callable(self._examples):
      return {SPLIT: self._generate_examples()}
    import apache_beam as beam  # only the Beam path needs it (the `beam` extra)
    return {SPLIT: self._examples | "Key" >> beam.Map(_keyed)}

  def _generate_examples(self) -> Iterator[tuple[str, dict[str, Any]]]:
    for example in self._examples():
      yield str(example["name"]), example


def _keyed(example: dict[str, Any]) -> tuple[str, dict[str, Any]]:
  """TFDS keys each example; the sequence name is unique and fixes the shuffled order."""
  return str(example["name"]), example


def version_dir(data_dir: str | os.PathLike) -> pathlib.Path:
  """The folder holding dataset_info.json: ``data_dir`` itself if it does, else data_dir/cforce/1.0.0."""
  data_dir = pathlib.Path(data_dir)
  if (data_dir / "dataset_info.json").exists():
    return data_dir
  return data_dir / NAME / VERSION


def is_complete(data_dir: str | os.PathLike) -> bool:
  """True when a finished dataset is there (TFDS writes dataset_info.json last, we rename after)."""
  d = version_dir(data_dir)
  return (d / "dataset_info.json").exists() and (d / "features.json").exists()


def write(data_dir: str | os.PathLike, *, image_size: int, metadata: dict[str, Any],
          examples: Callable[[], Iterable[dict[str, Any]]] | Any, progress: bool = True,
          beam_options: Any = None, stage_features: Mapping[str, Any] | None = None) -> pathlib.Path:
  """Writes the dataset under data_dir atomically, replacing any dataset already there.

  The dataset is built in a hidden sibling folder ``<data_dir>/.incomplete-*`` and renamed to
  ``<data_dir>/cforce/1.0.0`` only once TFDS has finished, so an interrupted write never leaves a
  folder that looks like a dataset.

  Args:
    data_dir: TFDS data_dir.
    image_size: S.
    metadata: dataset-level metadata (JSON-serialisable).
    examples: zero-argument callable yielding example dicts (see module docstring), or, with
      `beam_options`, a Beam PTransform producing them.
    progress: show TFDS's write/shuffle progress bars.
    beam_options: `apache_beam.options.pipeline_options.PipelineOptions` of the pipeline that TFDS
      writes the examples with (runner, workers, ...); None writes them in this process.

  Returns:
    data_dir as a Path.
  """
  data_dir = pathlib.Path(data_dir)
  data_dir.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=_INCOMPLETE_PREFIX, dir=data_dir))
  try:
    builder = CforceDataset(data_dir=tmp, image_size=image_size, metadata=metadata,
                            examples=examples, stage_features=stage_features)
    # TFDS prints "Downloading and preparing dataset ..." to stdout; nothing is downloaded here.
    tfds.display_progress_bar(progress)
    # Beam's runner logs its internals at WARNING; its failures still raise.
    quiet = quiet_loggers("apache_beam") if beam_options is not None else contextlib.nullcontext()
    try:
      with contextlib.redirect_stdout(io.StringIO()), quiet:
        builder.download_and_prepare(
            download_dir=tmp / "downloads",
            download_config=tfds.download.DownloadConfig(beam_options=beam_options))
    finally:
      tfds.display_progress_bar(True)
    built = tmp / NAME / VERSION
    final = data_dir / NAME / VERSION
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
      old = tmp / "replaced"
      os.replace(final, old)
    os.replace(built, final)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return data_dir


def remove_incomplete(data_dir: str | os.PathLike) -> None:
  """Deletes leftovers of interrupted writes under data_dir."""
  data_dir = pathlib.Path(data_dir)
  if data_dir.is_dir():
    for p in data_dir.glob(_INCOMPLETE_PREFIX + "*"):
      shutil.rmtree(p, ignore_errors=True)


def _builder(data_dir: str | os.PathLike) -> tfds.core.DatasetBuilder:
  if not is_complete(data_dir):
    raise ConfigError(f"{data_dir}: no prepared cforce dataset there (no {NAME}/{VERSION}/"
                      "dataset_info.json); build one with python -m cforce.prepare")
  return tfds.builder_from_directory(os.fspath(version_dir(data_dir)))


def dataset_info(data_dir: str | os.PathLike) -> dict[str, Any]:
  """Dataset-level metadata of a prepared dataset.

  Returns:
    The metadata written by cforce.prepare: image_size, flow_stack, flow_bound, flow_scale, the
    ViBe/TV-L1/tip-angle/shape parameters, raw_dir, fingerprint, num_sequences, num_frames, ...
  """
  return dict(_builder(data_dir).info.metadata or {})


_SCALARS = {"length": np.int32, "amplitude_mm": np.float32, "frequency_hz": np.float32,
            "tissue_angle_deg": np.float32}


def _to_numpy(example: dict[str, Any]) -> dict[str, Any]:
  """TFDS hands back Python scalars and bytes; give them the dtypes of the feature spec."""
  out = {}
  for k, v in example.items():
    if k == "name":
      out[k] = v.decode() if isinstance(v, bytes) else str(v)
    elif k in _SCALARS:
      out[k] = _SCALARS[k](v)
    else:
      out[k] = np.asarray(v)
  return out


def read_all(data_dir: str | os.PathLike) -> list[dict[str, Any]]:
  """Every sequence of a prepared dataset, decoded to numpy, in name order.

  Args:
    data_dir: the TFDS data_dir (or the ``cforce/1.0.0`` folder itself).

  Returns:
    A list of dicts with the keys and dtypes of the module docstring (``name`` as str, ``length`` as
    np.int32, the other scalars as np.float32).
  """
  source = _builder(data_dir).as_data_source()[SPLIT]
  examples = [_to_numpy(source[i]) for i in range(len(source))]
  return sorted(examples, key=lambda e: e["name"])
