"""cforce.preprocess.stages: the frame pipeline declared once. A stage defined and registered here,
and nowhere else, is written by cforce.prepare and yields the same values frame by frame in
cforce.streaming (the library of cforce.stream)."""


import cv2
import ml_collections
import numpy as np
import pytest

from cforce import preparation as prep
from cforce import streaming
from cforce.data import dataset
from cforce.data.recording import load_recording, write_recording
from cforce.errors import ConfigError
from cforce.preprocess import stages

S = 16
TVL1 = {"nscales": 1, "warps": 1, "outerIterations": 1, "innerIterations": 5, "medianFiltering": 1}
TOY = "toy_masked_gray"


def _toy_init(ctx):
  return {"t": 0, "scale": float(ctx.params[TOY]["scale"])}


def _toy_step(state, inputs):
  """The mean gray of the ViBe foreground (a need on an earlier stage's transient output), scaled by
  the stage's own parameter, and the frame count (the stage's own state)."""
  gray = inputs["frame"].astype(np.float64).mean(-1)
  mask = np.asarray(inputs["mask"])
  value = gray[mask].mean() if mask.any() else 0.0
  return {**state, "t": state["t"] + 1}, {TOY: np.array([state["scale"] * value, state["t"]], np.float32)}


stages.register(stages.Stage(TOY, _toy_init, _toy_step, needs=("mask",), features={
    TOY: dataset.FeatureSpec(lambda s: (2,), np.float32, "scaled mean gray of the foreground, frame index")}),
                replace=True)
PIPELINE = stages.DEFAULT + (TOY,)


def _recording(path, num_frames, seed):
  rng = np.random.default_rng(seed)
  plate = rng.integers(60, 90, (48, 64, 3)).astype(np.uint8)
  frames = []
  for t in range(num_frames):
    img = plate.copy()
    cv2.line(img, (64, 20), (30 - 2 * t, 24 + t), (20, 20, 25), 4)
    cv2.line(img, (30 - 2 * t, 24 + t), (22 - 2 * t, 26 + t), (235, 235, 235), 4)
    frames.append(img)
  times = np.arange(num_frames) / 10.0
  log_t = np.arange(0, times[-1] + 0.011, 0.01)
  write_recording(path, frames=np.stack(frames), frame_times=times, force_log_times=log_t,
                  force_log=np.stack([0.01 * np.sin(log_t), -0.05 + 0 * log_t], -1),
                  meta=dict(tissue_angle_deg=-20.0, amplitude_mm=1.0, frequency_hz=0.1, mm_per_px=0.4),
                  background=plate)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
  root = tmp_path_factory.mktemp("stages")
  for k in range(2):
    _recording(root / "raw" / f"seq_{k}", 5 + k, k)
  prep.prepare(root / "raw", root / "ds", image_size=S, flow_stack=1, tvl1_params=TVL1, progress=False,
               stage_names=PIPELINE, stage_params={TOY: {"scale": 0.5}})
  return root


def test_prepare_writes_a_registered_stage(prepared):
  info = dataset.dataset_info(prepared / "ds")
  assert info["params"]["stages"] == list(PIPELINE) and info["params"][TOY] == {"scale": 0.5}
  for ex in dataset.read_all(prepared / "ds"):
    rec = load_recording(prepared / "raw" / ex["name"])
    toy = ex[TOY]
    assert toy.shape == (rec.num_frames, 2) and toy.dtype == np.float32
    np.testing.assert_array_equal(toy[:, 1], np.arange(rec.num_frames))
    # The foreground is the dark tube and the bright electrode: its mean gray lies between theirs.
    assert np.all((0.5 * 20 < toy[1:, 0]) & (toy[1:, 0] < 0.5 * 235))
    assert set(ex) >= {"shape", "flow", "angle", TOY}


def test_stream_yields_the_prepared_values_frame_by_frame(prepared):
  """The stream runs the same declaration: its per-frame outputs equal the dataset's, bit for bit."""
  params = dataset.dataset_info(prepared / "ds")["params"]
  config = ml_collections.ConfigDict({"model": {"modalities": ("shape",), "use_links": False, "use_moments": True}})
  run = streaming.Run(workdir=prepared, config=config, params=params, model=None, variables={}, carry0=None,
                   checkpoint_step=0, backbones={},
                   network_step=lambda v, c, b: (np.zeros((1, 1, 2), np.float32), c))
  for ex in dataset.read_all(prepared / "ds"):
    rec = load_recording(prepared / "raw" / ex["name"])
    state = streaming.init(run, rec.frames[0], rec.meta, background=rec.background, name=rec.name, extra=(TOY,))
    assert TOY in state["stages"] and "flow" not in state["stages"]  # only what is asked for
    for t, frame in enumerate(rec.frames):
      state, _ = streaming.step(run, state, frame)
      np.testing.assert_array_equal(np.asarray(state["outputs"][TOY]), ex[TOY][t])
      np.testing.assert_array_equal(np.asarray(state["outputs"]["shape"]), ex["shape"][t])


def test_pipeline_errors_are_one_line():
  with pytest.raises(ConfigError, match="unknown preprocessing stage 'nope'"):
    stages.resolve(stages.DEFAULT + ("nope",))
  with pytest.raises(ConfigError, match="needs 'mask', which no earlier stage produces"):
    stages.resolve((TOY, "vibe"))
  with pytest.raises(ConfigError, match="not a further stage"):
    prep.make_params(image_size=S, stage_params={"other": {}})
  with pytest.raises(ValueError, match="registered already"):
    stages.register(stages.REGISTRY["vibe"])


def test_tip_stage_reports_a_lost_electrode_as_nan():
  """A frame without the electrode reads NaN with angle_valid False, not the last value nor 0; the
  width is measured once from the first frame against the plate."""
  from cforce.data import sim  # pylint: disable=g-import-not-at-top
  seq = sim.simulate_sequence(np.random.default_rng(21), 3)
  ctx = stages.Context(params={'tip_angle': {}}, first_frame=seq.frames[0], meta=seq.meta,
                       background=seq.background, name='toy')
  stage = stages.REGISTRY['tip_angle']
  state = stage.init(ctx)
  assert abs(state['opts']['electrode_width_mm'] - 2.0) < 0.15
  outs = []
  for frame in (seq.frames[0], seq.background, seq.frames[1]):
    state, out = stage.step(state, {'frame': frame})
    outs.append(out)
  assert [bool(o['angle_valid']) for o in outs] == [True, False, True]
  assert np.isnan(outs[1]['angle']) and np.isfinite(outs[0]['angle']) and np.isfinite(outs[2]['angle'])
  assert abs(outs[0]['angle'] - seq.truth['tip_angle_deg'][0]) < 1.0
