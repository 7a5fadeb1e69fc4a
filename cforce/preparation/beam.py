"""The per-recording work as an Apache Beam pipeline (`cforce.prepare --beam`): one element per
recording, on the runner the pipeline options name (by default the DirectRunner, one worker process
per core)."""

from __future__ import annotations

import os
import pathlib
from typing import Any, Mapping

from cforce.data import recording as recording_lib
from cforce.errors import ConfigError, RecordingError, quiet_loggers
from cforce.preparation import cache
from cforce.preparation import compute


# The DirectRunner's multi-process mode: every core works on its own recordings. Its workers log
# every bundle and their own start-up flags; errors still show. The options a user passes override
# these, so any other runner takes them as given.
DEFAULT_BEAM_OPTIONS = {"runner": "DirectRunner", "direct_running_mode": "multi_processing",
                        "direct_num_workers": "0", "default_sdk_harness_log_level": "ERROR"}


def import_beam():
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
  beam = import_beam()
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
    example, stats = compute.compute_example(recording_lib.load_recording(pathlib.Path(path)), params)
    cache.save_example(pathlib.Path(entry), example, stats)
  return entry


def load_cached(entry: str) -> dict[str, Any]:
  return cache.load_example(pathlib.Path(entry))[0]


def compute_all(todo: list[pathlib.Path], entries: Mapping[str, pathlib.Path],
                       params: Mapping[str, Any], options: Any) -> None:
  """Computes each recording of `todo` into its cache entry, one Beam element per recording."""
  beam = import_beam()
  jobs = [(str(p), str(entries[p.name])) for p in todo]
  with quiet_loggers("apache_beam"), beam.Pipeline(options=options) as pipeline:
    _ = (pipeline
         | "Recordings" >> beam.Create(jobs)
         | "Spread" >> beam.Reshuffle()  # one recording per bundle wherever the runner allows
         | "Prepare" >> beam.Map(_compute_into_cache, params=dict(params)))
  missing = [p.name for p in todo if not entries[p.name].exists()]
  if missing:
    raise RecordingError(todo[0].parent, f"the Beam pipeline left no example for {', '.join(missing)}")
