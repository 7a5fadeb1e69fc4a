"""Recording format: round-trip, force resampling, and every validation error."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from cforce.data import recording as rec_lib
from cforce.errors import RecordingError

H, W, T = 24, 32, 6


def _sample(seed=0):
  rng = np.random.default_rng(seed)
  frames = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
  frame_times = 0.1 * np.arange(T) + 0.003 * rng.standard_normal(T) + 0.05
  log_t = np.arange(0.0, 0.8, 0.01)
  log_f = np.stack([0.05 * np.sin(3 * log_t), -0.1 - 0.02 * log_t], -1)
  meta = {"tissue_angle_deg": -20.0, "amplitude_mm": 5.0, "frequency_hz": 0.1, "mm_per_px": 0.08}
  background = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
  truth = {"mask": rng.random((T, H, W)) > 0.5, "tip_angle_deg": rng.standard_normal(T).astype(np.float32)}
  return dict(frames=frames, frame_times=frame_times, force_log_times=log_t, force_log=log_f,
              meta=meta, background=background, truth=truth)


@pytest.fixture
def written(tmp_path):
  sample = _sample()
  path = rec_lib.write_recording(tmp_path / "seq000", **sample)
  return path, sample


def test_round_trip(written):
  path, s = written
  rec = rec_lib.load_recording(path)
  np.testing.assert_array_equal(rec.frames, s["frames"])
  np.testing.assert_array_equal(rec.background, s["background"])
  np.testing.assert_allclose(rec.frame_times, s["frame_times"], atol=1e-6)
  np.testing.assert_allclose(rec.force_log, s["force_log"], atol=1e-6)
  np.testing.assert_array_equal(rec.truth["mask"], s["truth"]["mask"])
  assert rec.meta == s["meta"] and rec.name == "seq000" and rec.num_frames == T
  assert rec.frames.dtype == np.uint8 and rec.force.dtype == np.float32 and rec.force.shape == (T, 2)


def test_force_is_linear_interpolation_of_the_log(written):
  path, s = written
  rec = rec_lib.load_recording(path)
  t = rec.frame_times
  # The log is a known smooth function; linear interpolation at 100 Hz is within ~1e-5 of it.
  np.testing.assert_allclose(rec.force[:, 0], 0.05 * np.sin(3 * t), atol=1e-4)
  np.testing.assert_allclose(rec.force[:, 1], -0.1 - 0.02 * t, atol=1e-6)


def test_frames_are_stored_losslessly_in_rgb_order(written):
  path, s = written
  bgr = cv2.imread(str(path / "frames" / "000002.png"))
  np.testing.assert_array_equal(bgr[..., ::-1], s["frames"][2])


def test_writes_are_deterministic(tmp_path):
  a = rec_lib.write_recording(tmp_path / "a", **_sample())
  b = rec_lib.write_recording(tmp_path / "b", **_sample())
  files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
  assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
  for f in files:
    assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_video_file_instead_of_pngs(tmp_path):
  s = _sample()
  path = rec_lib.write_recording(tmp_path / "v", **s)
  import shutil
  shutil.rmtree(path / "frames")
  writer = cv2.VideoWriter(str(path / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10, (W, H))
  assert writer.isOpened()
  for f in s["frames"]:
    writer.write(np.ascontiguousarray(f[..., ::-1]))
  writer.release()
  rec = rec_lib.load_recording(path)
  np.testing.assert_array_equal(rec.frames, s["frames"])  # FFV1 is lossless


def _expect(path, fragment, file_name):
  with pytest.raises(RecordingError) as e:
    rec_lib.load_recording(path)
  msg = str(e.value)
  assert fragment in msg, msg
  assert file_name in msg, msg
  assert "\n" not in msg


def test_missing_video(written):
  path, _ = written
  import shutil
  shutil.rmtree(path / "frames")
  _expect(path, "no video", "seq000")


def test_unreadable_frame(written):
  path, _ = written
  (path / "frames" / "000003.png").write_bytes(b"not a png")
  _expect(path, "unreadable image", "000003.png")


def test_unreadable_video(written):
  path, _ = written
  import shutil
  shutil.rmtree(path / "frames")
  (path / "video.avi").write_bytes(b"\x00" * 100)
  _expect(path, "video", "video.avi")


def test_frame_count_differs_from_timestamps(written):
  path, _ = written
  (path / "frames" / f"{T - 1:06d}.png").unlink()
  _expect(path, f"{T} timestamps for {T - 1} frames", "frame_times.csv")


def test_non_monotonic_frame_times(written):
  path, s = written
  t = s["frame_times"].copy()
  t[3] = t[2]
  np.savetxt(path / "frame_times.csv", t, fmt="%.6f", header="t", comments="")
  _expect(path, "not strictly increasing", "frame_times.csv")


def test_non_monotonic_force_log(written):
  path, _ = written
  lines = (path / "force.csv").read_text().splitlines()
  lines[5], lines[6] = lines[6], lines[5]
  (path / "force.csv").write_text("\n".join(lines) + "\n")
  _expect(path, "not strictly increasing", "force.csv")


def test_force_log_not_covering_frames(written):
  path, _ = written
  lines = (path / "force.csv").read_text().splitlines()
  (path / "force.csv").write_text("\n".join(lines[:40]) + "\n")  # ends at 0.39 s, frames go to ~0.55 s
  _expect(path, "force log covers", "force.csv")


def test_truncated_force_log(written):
  path, _ = written
  text = (path / "force.csv").read_text()
  (path / "force.csv").write_text(text[: text.rfind(",")] + "\n")  # last row loses its fz column
  _expect(path, "truncated", "force.csv")


def test_force_log_cut_inside_its_last_number(written):
  path, _ = written
  text = (path / "force.csv").read_text()
  (path / "force.csv").write_text(text.rstrip("\n")[:-3])  # still three numbers, the last one cut
  _expect(path, "looks cut short", "force.csv")


def test_implausible_force_magnitude_names_the_unit(written):
  path, _ = written
  lines = (path / "force.csv").read_text().splitlines()
  t, fx, fz = lines[20].split(",")
  lines[20] = f"{t},{float(fx) * 1e6},{fz}"  # one row in micro-newtons' numbers
  (path / "force.csv").write_text("\n".join(lines) + "\n")
  _expect(path, "must be in newtons", "force.csv")


def test_malformed_force_log(written):
  path, _ = written
  lines = (path / "force.csv").read_text().splitlines()
  lines[10] = "0.09,abc,0.1"
  (path / "force.csv").write_text("\n".join(lines) + "\n")
  _expect(path, "not a number", "force.csv")
  (path / "force.csv").write_text("time,fx\n0,1\n")
  _expect(path, "header", "force.csv")


@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_nan_or_inf_force(written, bad):
  path, _ = written
  lines = (path / "force.csv").read_text().splitlines()
  lines[20] = f"0.190000,{bad},0.1"
  (path / "force.csv").write_text("\n".join(lines) + "\n")
  _expect(path, "NaN or inf force at line 21", "force.csv")


def test_missing_meta_keys(written):
  path, s = written
  meta = dict(s["meta"])
  del meta["mm_per_px"], meta["frequency_hz"]
  (path / "meta.json").write_text(json.dumps(meta))
  _expect(path, "missing metadata keys: frequency_hz, mm_per_px", "meta.json")


def test_missing_or_corrupt_meta(written):
  path, _ = written
  (path / "meta.json").write_text("{not json")
  _expect(path, "not valid JSON", "meta.json")
  (path / "meta.json").unlink()
  _expect(path, "missing", "meta.json")


def test_frames_of_differing_size(written):
  path, _ = written
  cv2.imwrite(str(path / "frames" / "000004.png"), np.zeros((H, W + 2, 3), np.uint8))
  _expect(path, "differing size", "frames")


def test_background_of_other_size(written):
  path, _ = written
  cv2.imwrite(str(path / "background.png"), np.zeros((H + 1, W, 3), np.uint8))
  _expect(path, "background is", "background.png")


def test_missing_folder(tmp_path):
  _expect(tmp_path / "nope", "no such recording folder", "nope")


def test_list_recordings(tmp_path):
  for name in ("b", "a"):
    rec_lib.write_recording(tmp_path / name, **_sample())
  (tmp_path / ".hidden").mkdir()
  (tmp_path / "stats.json").write_text("{}")  # files beside the recordings are not folders
  assert [p.name for p in rec_lib.list_recordings(tmp_path)] == ["a", "b"]
  (tmp_path / "not_a_recording").mkdir()
  with pytest.raises(RecordingError, match="not_a_recording: a folder without meta.json"):
    rec_lib.list_recordings(tmp_path)
  assert [p.name for p in rec_lib.list_recordings(tmp_path, skip_bad=True)] == ["a", "b"]
  with pytest.raises(RecordingError, match="holds no recording"):
    rec_lib.list_recordings(tmp_path / "not_a_recording")


def test_cli_checks_and_exits_2_with_one_line(written):
  path, _ = written
  ok = subprocess.run([sys.executable, "-m", "cforce.data.recording", str(path.parent)],
                      capture_output=True, text=True)
  assert ok.returncode == 0, ok.stderr
  assert ok.stdout.startswith("seq000: 6 frames 32x24")
  (path / "frame_times.csv").write_text("t\n0.1\n0.0\n")
  bad = subprocess.run([sys.executable, "-m", "cforce.data.recording", str(path)],
                       capture_output=True, text=True)
  assert bad.returncode == 2
  lines = bad.stderr.strip().splitlines()
  assert len(lines) == 1 and "frame_times.csv" in lines[0], bad.stderr
