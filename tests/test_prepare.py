"""cforce.prepare: recordings -> dataset; round trip, reruns, interruption, bad input (exit 2)."""

import math
import os
import pathlib
import subprocess
import sys

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import tensorflow_datasets as tfds

from cforce import prepare as prep
from cforce.preparation import compute as prep_compute
from cforce.data import dataset
from cforce.data.recording import load_recording, write_recording
from cforce.data import sim
from cforce.errors import RecordingError, cli_main
from cforce.preprocess import flow_encoding, tvl1

S = 32
# Small TV-L1 settings keep compilation and runtime short; every test uses the same ones, so the
# process compiles once per frame size.
TVL1 = {"nscales": 1, "warps": 1, "outerIterations": 1, "innerIterations": 10, "medianFiltering": 1}
# The thin catheter moves ~1.5 px per frame at 160 px, a fraction of a px once averaged into the
# 32 px crop: a 1 px bound keeps the codes fine enough (1/127.5 px) to see it.
BOUND = 1.0
# The synthetic catheter's shaft is lighter than its plate; the measured tip reading takes the tube
# to be darker than the scene (cforce.preprocess.tip_angle), so these tests read the tip the paper's way.
OPTS = dict(image_size=S, flow_stack=2, flow_bound=BOUND, tvl1_params=TVL1, progress=False,
            tip_angle_params={"method": "paper"})
MM_PER_PX = 0.2


def _synthetic(num_frames, seed, *, size=(120, 160), with_background=True):
  """A textured plate and a catheter (shaft + bright 4 mm x 2 mm tip electrode) moving across it."""
  rng = np.random.default_rng(seed)
  h, w = size
  noise = cv2.GaussianBlur(rng.uniform(0, 1, (h, w, 3)).astype(np.float32), (0, 0), 2.5)
  plate = (40 + 60 * (noise - noise.min()) / (noise.max() - noise.min())).astype(np.uint8)
  length, width = 4.0 / MM_PER_PX, 2.0 / MM_PER_PX
  frames = []
  for t in range(num_frames):
    img = plate.copy()
    axis = math.radians(-60 + 3 * t + 5 * seed)
    d = np.array([math.cos(axis), -math.sin(axis)])  # image (dx, dy) of the tip axis
    tip = np.array([80 + 1.5 * t, 80 - 0.5 * t])
    base = tip - d * length
    cv2.line(img, (40, 0), tuple(int(round(v)) for v in base), (150, 120, 90), 5, cv2.LINE_AA)
    centre = tip - d * length / 2
    box = cv2.boxPoints(((centre[0], centre[1]), (length, width), -math.degrees(axis)))
    cv2.fillConvexPoly(img, np.round(box * 16).astype(np.int32), (235, 235, 235), cv2.LINE_AA, 4)
    frames.append(img)
  frame_times = np.arange(num_frames) / 10.0
  log_t = np.arange(0, frame_times[-1] + 0.011, 0.01)
  log = np.stack([0.05 * np.sin(np.pi * log_t + seed), -0.1 + 0.02 * np.cos(log_t)], -1)
  meta = dict(tissue_angle_deg=-20.0, amplitude_mm=2.0 + seed, frequency_hz=0.5,
              mm_per_px=MM_PER_PX)
  return dict(frames=np.stack(frames), frame_times=frame_times, force_log_times=log_t,
              force_log=log, meta=meta, background=plate if with_background else None)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
  root = tmp_path_factory.mktemp("raw")
  write_recording(root / "seq_a", **_synthetic(5, 0))
  write_recording(root / "seq_b", **_synthetic(4, 1, with_background=False))
  return root


@pytest.fixture(scope="module")
def prepared(raw, tmp_path_factory):
  out = tmp_path_factory.mktemp("out") / "ds"
  assert prep.prepare(raw, out, **OPTS) == out
  return out


def test_round_trip_equals_the_pipeline(raw, prepared):
  got = dataset.read_all(prepared)
  assert [g["name"] for g in got] == ["seq_a", "seq_b"]
  params = prep.make_params(image_size=S, flow_stack=2, flow_bound=BOUND, tvl1_params=TVL1,
                            tip_angle_params=OPTS["tip_angle_params"])
  for g in got:
    rec = load_recording(raw / g["name"])
    want, _ = prep.compute_example(rec, params)
    t = rec.num_frames
    assert g["shape"].shape == (t, S, S, 3) and g["shape"].dtype == np.uint8
    assert g["flow"].shape == (t, S, S, 2) and g["flow"].dtype == np.uint8
    for k in ("angle", "force", "frame_times"):
      assert g[k].dtype == np.float32 and g[k].shape[0] == t
    for k in ("shape", "flow", "angle"):
      np.testing.assert_array_equal(g[k], want[k], err_msg=k)
    np.testing.assert_array_equal(g["force"], rec.force)
    np.testing.assert_array_equal(g["frame_times"], rec.frame_times.astype(np.float32))
    assert g["length"] == t and g["length"].dtype == np.int32
    for k in ("amplitude_mm", "frequency_hz", "tissue_angle_deg"):
      assert g[k] == np.float32(rec.meta[k]) and g[k].dtype == np.float32
    # No motion before the first frame; motion of the catheter afterwards.
    assert np.all(g["flow"][0] == flow_encoding.ZERO_CODE)
    flow = np.asarray(flow_encoding.decode(g["flow"][1:], BOUND))
    assert np.all(flow[..., 0].sum((1, 2)) > 1.0)  # the catheter moves right in every step
    # The shape image holds the catheter (masked frame), not the whole scene.
    assert 0 < np.mean(g["shape"].any(-1)) < 0.5
  info = dataset.dataset_info(prepared)
  assert (info["image_size"], info["flow_stack"], info["flow_bound"], info["flow_scale"]) == (
      S, 2, BOUND, 1.0)
  assert info["params"]["tvl1"] == TVL1
  assert info["raw_dir"] == str(raw.resolve())
  assert (info["num_sequences"], info["num_frames"]) == (2, 9)
  assert sorted(info["recordings"]) == ["seq_a", "seq_b"]


def test_tip_angle_reaches_the_dataset(prepared):
  # The synthetic electrode axis is at -60 + 3 t + 5 seed degrees, the tissue at -20.
  for g, seed in zip(dataset.read_all(prepared), (0, 1)):
    truth = -60 + 3 * np.arange(g["length"]) + 5 * seed + 20.0
    np.testing.assert_allclose(g["angle"], truth, atol=3.0)


def test_readable_with_tfds_data_source(prepared):
  source = tfds.data_source("cforce", data_dir=os.fspath(prepared), split="train")
  assert len(source) == 2
  names = sorted(source[i]["name"] for i in range(2))
  assert names == [b"seq_a", b"seq_b"]
  built = tfds.builder_from_directory(os.fspath(dataset.version_dir(prepared)))
  assert built.info.features["shape"].shape == (None, S, S, 3)


def _count_compute(monkeypatch, fail_on=None):
  calls = []
  real = prep.compute_example

  def spy(rec, *args, **kwargs):
    calls.append(rec.name)
    if rec.name == fail_on:
      raise RuntimeError(f"interrupted at {rec.name}")
    return real(rec, *args, **kwargs)

  monkeypatch.setattr(prep_compute, "compute_example", spy)  # where the build looks it up
  return calls


def test_rerun_skips_finished_work(raw, prepared, monkeypatch, tmp_path):
  record = dataset.version_dir(prepared) / "cforce-train.array_record-00000-of-00001"
  before = record.stat().st_mtime_ns
  calls = _count_compute(monkeypatch)
  prep.prepare(raw, prepared, **OPTS)
  assert calls == [] and record.stat().st_mtime_ns == before  # finished dataset left alone

  # Dataset gone, per-recording cache kept: rebuilt from the cache without recomputing.
  out = tmp_path / "copy"
  (out / prep.CACHE_DIR).mkdir(parents=True)
  for f in (prepared / prep.CACHE_DIR).iterdir():
    (out / prep.CACHE_DIR / f.name).write_bytes(f.read_bytes())
  prep.prepare(raw, out, **OPTS)
  assert calls == []
  for a, b in zip(dataset.read_all(out), dataset.read_all(prepared)):
    np.testing.assert_array_equal(a["flow"], b["flow"])

  # Another stacking depth is a new dataset of the same examples; another bound is other work.
  prep.prepare(raw, out, **{**OPTS, "flow_stack": 5})
  assert calls == [] and dataset.dataset_info(out)["flow_stack"] == 5
  prep.prepare(raw, out, **{**OPTS, "flow_bound": 2.0})
  assert calls == ["seq_a", "seq_b"]
  assert dataset.dataset_info(out)["flow_bound"] == 2.0


def test_interrupted_run_leaves_no_dataset_and_resumes(raw, monkeypatch, tmp_path):
  out = tmp_path / "ds"
  calls = _count_compute(monkeypatch, fail_on="seq_b")
  with pytest.raises(RuntimeError, match="interrupted at seq_b"):
    prep.prepare(raw, out, **OPTS)
  assert not dataset.is_complete(out)
  assert not (out / dataset.NAME).exists()
  assert [p.name.split("-")[0] for p in (out / prep.CACHE_DIR).iterdir()] == ["seq_a"]
  with pytest.raises(Exception, match="no prepared cforce dataset"):
    dataset.read_all(out)

  monkeypatch.undo()
  calls = _count_compute(monkeypatch)
  prep.prepare(raw, out, **OPTS)
  assert calls == ["seq_b"]  # seq_a came from the cache
  assert [g["name"] for g in dataset.read_all(out)] == ["seq_a", "seq_b"]


def test_bad_recording_stops_before_any_work(raw, tmp_path, monkeypatch):
  bad_raw = tmp_path / "raw"
  for name in ("seq_a", "seq_b"):
    src = raw / name
    for f in src.rglob("*"):
      if f.is_file():
        dst = bad_raw / name / f.relative_to(src)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(f.read_bytes())
  force = bad_raw / "seq_b" / "force.csv"
  force.write_text(force.read_text()[:-40].rsplit("\n", 1)[0] + "\n0.1,0.2\n")  # truncated row
  calls = _count_compute(monkeypatch)
  with pytest.raises(RecordingError, match="force.csv"):
    prep.prepare(bad_raw, tmp_path / "ds", **OPTS)
  assert calls == []

  res = subprocess.run(
      [sys.executable, "-m", "cforce.prepare", "--raw", str(bad_raw), "--out", str(tmp_path / "ds"),
       "--image_size", str(S), "--noprogress"],
      capture_output=True, text=True, timeout=120, cwd=pathlib.Path(__file__).parents[1])
  assert res.returncode == 2, res.stderr
  lines = res.stderr.strip().splitlines()
  assert len(lines) == 1 and str(force) in lines[0], res.stderr
  assert not dataset.is_complete(tmp_path / "ds")


def test_every_folder_is_used_or_reported(raw, tmp_path, capsys):
  """A folder without meta.json beside good recordings stops the build (it used to shrink the dataset
  silently); --skip_bad leaves it and an invalid recording out, and lists both."""
  mixed = tmp_path / "raw"
  for name in ("seq_a", "seq_b", "seq_c"):
    src = raw / ("seq_a" if name == "seq_c" else name)
    for f in src.rglob("*"):
      if f.is_file():
        dst = mixed / name / f.relative_to(src)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(f.read_bytes())
  (mixed / "seq_b" / "meta.json").unlink()
  force = mixed / "seq_c" / "force.csv"
  force.write_text(force.read_text().rstrip("\n")[:-2])  # cut inside its last number
  with pytest.raises(RecordingError, match="seq_b: a folder without meta.json"):
    prep.prepare(mixed, tmp_path / "ds", **OPTS)
  assert not (tmp_path / "ds").exists()
  capsys.readouterr()
  out = prep.prepare(mixed, tmp_path / "ds", skip_bad=True, **OPTS)
  err = capsys.readouterr().err
  assert "seq_b" in err and "skipping seq_c" in err and "cut short" in err
  assert [e["name"] for e in dataset.read_all(out)] == ["seq_a"]


def test_a_recording_without_the_tip_electrode_is_refused_or_skipped(raw, prepared, tmp_path, capsys):
  """A recording whose frames never show the tip electrode (the empty scene throughout) would train on
  an angle of 0°: one line naming it; --skip_bad leaves it out. A good dataset records its frame size."""
  assert dataset.dataset_info(prepared)["frame_sizes"] == [[120, 160]]
  mixed = tmp_path / "raw"
  rec = _synthetic(5, 2)
  rec["frames"] = np.broadcast_to(rec["background"], rec["frames"].shape).copy()
  write_recording(mixed / "seq_empty", **rec)
  with pytest.raises(RecordingError, match="seq_empty: the tip electrode is found in none of its 5 frames"):
    prep.prepare(mixed, tmp_path / "ds", **OPTS)
  assert not dataset.is_complete(tmp_path / "ds")
  write_recording(mixed / "seq_a", **_synthetic(5, 0))
  capsys.readouterr()
  out = prep.prepare(mixed, tmp_path / "ds", skip_bad=True, **OPTS)
  assert "skipping seq_empty: the tip electrode is found in none" in capsys.readouterr().err
  assert [e["name"] for e in dataset.read_all(out)] == ["seq_a"]


def test_unknown_parameter_is_a_config_error(raw, tmp_path, capsys):
  rc = cli_main(prep.main)(["--raw", str(raw), "--out", str(tmp_path / "ds"), "--tvl1", "warpz=3",
                            "--noprogress"])
  err = capsys.readouterr().err.strip().splitlines()
  assert rc == 2 and len(err) == 1 and "warpz" in err[0]
  assert not (tmp_path / "ds").exists()


def _crop_sim(seed, num_frames, size=(120, 160)):
  """A short simulated sequence, cut to a window around the tip electrode (same mm per px)."""
  kw = sim.simulate_sequence(np.random.default_rng(seed), num_frames).as_kwargs()
  ys, xs = np.nonzero(kw["truth"]["electrode_mask"].any(0))
  h, w = size
  top = int(np.clip((ys.min() + ys.max()) // 2 - h // 2, 0, kw["frames"].shape[1] - h))
  left = int(np.clip((xs.min() + xs.max()) // 2 - w // 2, 0, kw["frames"].shape[2] - w))
  win = (slice(top, top + h), slice(left, left + w))
  kw["frames"] = kw["frames"][:, win[0], win[1]]
  kw["background"] = kw["background"][win]
  kw["truth"] = {"tip_angle_deg": kw["truth"]["tip_angle_deg"]}
  return kw


def test_simulated_sequences(tmp_path):
  root = tmp_path / "raw"
  for k in range(2):
    write_recording(root / f"sim_{k}", **_crop_sim(k, 5))
  out = prep.prepare(root, tmp_path / "ds", **OPTS)
  got = dataset.read_all(out)
  assert [g["name"] for g in got] == ["sim_0", "sim_1"]
  for g in got:
    rec = load_recording(root / g["name"])
    np.testing.assert_array_equal(g["force"], rec.force)
    assert g["tissue_angle_deg"] == np.float32(rec.meta["tissue_angle_deg"])
    # mm_per_px and the tissue angle reach the tip-angle stage: the simulator's truth.
    err = np.abs(g["angle"] - rec.truth["tip_angle_deg"])
    assert np.median(err) < 1.0 and err.max() < 3.0, err
    # ViBe from the background plate finds the catheter: some, but not most, of the window.
    assert 0.01 < np.mean(g["shape"].any(-1)) < 0.6
  assert dataset.dataset_info(out)["angle_missing"] == {"sim_0": 0, "sim_1": 0}


@pytest.mark.parametrize("flow_scale", [1.0, 0.5])
def test_flow_is_in_px_of_the_crop_at_any_flow_scale(raw, monkeypatch, flow_scale):
  # A known flow of (1, -0.5) px of whatever grid TV-L1 runs on: at flow_scale 0.5 that is (2, -1)
  # px of the 160 x 120 frame, and the 160 px wide letterboxed window maps to S px.
  seen = []

  def constant_flow(frame0, frame1, **params):
    seen.append(frame0.shape)
    return jnp.broadcast_to(jnp.asarray([1.0, -0.5], jnp.float32), frame0.shape + (2,))

  params = prep.make_params(image_size=S, flow_bound=BOUND, flow_scale=flow_scale, tvl1_params=TVL1)
  monkeypatch.setattr(tvl1, "tvl1_flow", constant_flow)
  rec = load_recording(raw / "seq_a")
  example, _ = prep.compute_example(rec, params)
  assert seen == [(round(120 * flow_scale), round(160 * flow_scale))] * (rec.num_frames - 1)
  want = np.array([1.0, -0.5]) / flow_scale * S / 160
  inside = example["flow"][1:, 6:-6, 2:-2]  # rows 4..28 of the 32 px window hold the frame
  np.testing.assert_array_equal(inside, np.broadcast_to(np.asarray(flow_encoding.encode(want, BOUND)),
                                                        inside.shape))


def test_beam_pipeline_writes_the_same_dataset(raw, prepared, monkeypatch, tmp_path):
  """On Beam's DirectRunner with two worker processes: the work runs outside this process, and the
  dataset holds the same examples and metadata (identity digest included) as the local build."""
  pytest.importorskip("apache_beam")
  calls = _count_compute(monkeypatch)  # sees only work done in this process
  out = prep.prepare(raw, tmp_path / "ds", beam="direct_num_workers=2", **OPTS)
  assert calls == []
  want, got = dataset.read_all(prepared), dataset.read_all(out)
  assert [g["name"] for g in got] == [w["name"] for w in want]
  for w, g in zip(want, got):
    assert w.keys() == g.keys()
    for k in w:
      np.testing.assert_array_equal(g[k], w[k], err_msg=k)
      assert np.asarray(g[k]).dtype == np.asarray(w[k]).dtype, k
  assert dataset.dataset_info(out) == dataset.dataset_info(prepared)
  splits = [tfds.builder_from_directory(os.fspath(dataset.version_dir(d))).info.splits["train"]
            for d in (prepared, out)]
  assert splits[0].num_examples == splits[1].num_examples == 2
  # Up to date: a rerun, with or without Beam, leaves it alone.
  record = next(dataset.version_dir(out).glob("*.array_record-*"))
  before = record.stat().st_mtime_ns
  prep.prepare(raw, out, beam="", **OPTS)
  prep.prepare(raw, out, **OPTS)
  assert calls == [] and record.stat().st_mtime_ns == before


def test_unknown_beam_option_is_one_line(raw, tmp_path, capsys):
  pytest.importorskip("apache_beam")
  rc = cli_main(prep.main)(["--raw", str(raw), "--out", str(tmp_path / "ds"),
                            "--beam_options", "direct_num_wrkers=2", "--noprogress"])
  err = capsys.readouterr().err.strip().splitlines()
  assert rc == 2 and len(err) == 1 and "direct_num_wrkers" in err[0], err
  assert not (tmp_path / "ds").exists()


def _copy_recordings(src: pathlib.Path, dst: pathlib.Path, num: int) -> pathlib.Path:
  import shutil  # pylint: disable=g-import-not-at-top
  for p in sorted(src.iterdir())[:num]:
    if p.is_dir():
      shutil.copytree(p, dst / p.name)
  return dst


def test_recordings_of_an_earlier_simulator_are_named(simulated_small, tmp_path, capsys):
  import json  # pylint: disable=g-import-not-at-top
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  raw = _copy_recordings(simulated_small / 'raw', tmp_path / 'raw', 2)
  assert json.loads((raw / 'seq_0000' / 'meta.json').read_text())['simulator_version'] == sim.VERSION
  assert not experiment.warn_stale_simulation(raw)
  assert capsys.readouterr().err == ''
  meta_path = raw / 'seq_0001' / 'meta.json'
  meta = json.loads(meta_path.read_text())
  del meta['simulator_version']  # what a recording of the earlier simulator holds
  meta_path.write_text(json.dumps(meta))
  assert experiment.warn_stale_simulation(raw)
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and str(raw) in err[0] and '1 recording(s)' in err[0] and 'version 1' in err[0]
  # A lab's own recordings carry no simulator stamp and get no warning.
  meta['source'] = 'our rig'
  meta_path.write_text(json.dumps(meta))
  assert not experiment.warn_stale_simulation(raw)


def test_a_dataset_of_an_earlier_format_is_prepared_again(simulated_small, tmp_path, monkeypatch, capsys):
  import ml_collections  # pylint: disable=g-import-not-at-top
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  from cforce.preparation import params as params_lib  # pylint: disable=g-import-not-at-top
  raw = _copy_recordings(simulated_small / 'raw', tmp_path / 'raw', 1)
  cfg = ml_collections.ConfigDict({'dir': str(tmp_path / 'prepared'), 'raw_dir': str(raw), 'image_size': 16,
                                   'flow_stack': 2, 'flow_scale': 0.125, 'tvl1': {}, 'links': {}})
  experiment.ensure_dataset(cfg)
  assert dataset.dataset_info(tmp_path / 'prepared')['params']['format'] == params_lib.FORMAT
  capsys.readouterr()
  monkeypatch.setattr(params_lib, 'FORMAT', params_lib.FORMAT + 1)   # a later cforce
  monkeypatch.setattr(experiment.prepare_lib, 'FORMAT', params_lib.FORMAT)
  experiment.ensure_dataset(cfg)
  assert 'preparing it again' in capsys.readouterr().err
  assert dataset.dataset_info(tmp_path / 'prepared')['params']['format'] == params_lib.FORMAT
  # Without the recordings it was made from, it is used as it is, with a warning.
  monkeypatch.setattr(params_lib, 'FORMAT', params_lib.FORMAT + 1)
  monkeypatch.setattr(experiment.prepare_lib, 'FORMAT', params_lib.FORMAT)
  cfg.raw_dir = str(tmp_path / 'gone')
  assert experiment.ensure_dataset(cfg) == tmp_path / 'prepared'
  err = capsys.readouterr().err
  assert 'WARNING' in err and 'earlier cforce' in err and str(tmp_path / 'gone') in err


def test_a_dataset_written_directly_is_used_without_a_word(tmp_path, capsys):
  import ml_collections  # pylint: disable=g-import-not-at-top
  import tinydata  # pylint: disable=g-import-not-at-top
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  out = tinydata.write_tiny_dataset(tmp_path / 'prepared', num=2)
  cfg = ml_collections.ConfigDict({'dir': str(out), 'raw_dir': str(tmp_path / 'none')})
  assert experiment.ensure_dataset(cfg) == out
  assert capsys.readouterr().err == ''
