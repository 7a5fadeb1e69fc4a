"""One recording -> its prepared example: the frame pipeline over its frames, with its force and
metadata."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import tqdm

from cforce.data import recording as recording_lib
from cforce.preprocess import stages as stages_lib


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
