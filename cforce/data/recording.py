"""The recording format: one folder per sequence, what a rig (real or simulated) writes.

Layout of a recording folder ``<seq>/``:

  frames/000000.png ...  numbered PNG frames (RGB content; any bit-exact lossless image), or instead
                         ``video.<ext>``: one video file OpenCV reads (use a lossless codec, e.g. FFV1).
  frame_times.csv        header ``t``; one row per frame, seconds, strictly increasing.
  force.csv              header ``t,fx,fz``; the force log (100 Hz on the paper's rig), seconds and
                         newtons. X is tangential to the tissue surface, Z normal to it.
  meta.json              at least ``tissue_angle_deg``, ``amplitude_mm``, ``frequency_hz``,
                         ``mm_per_px``; anything else known about the sequence may follow.
  background.png         optional: the empty scene (RGB, same size as the frames).
  truth.npz              optional: per-frame ground-truth arrays (the simulator writes them).

Force is put onto the frame clock by linear interpolation of each axis of the log at the frame
timestamps (``numpy.interp``); the log must cover every frame time to within half a log period.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pathlib
import re
import sys
import shutil
import tempfile
import zipfile

import cv2
import numpy as np

from cforce.errors import RecordingError

REQUIRED_META = ("tissue_angle_deg", "amplitude_mm", "frequency_hz", "mm_per_px")
FRAMES_DIR = "frames"
FRAME_TIMES = "frame_times.csv"
FORCE_LOG = "force.csv"
META = "meta.json"
BACKGROUND = "background.png"
TRUTH = "truth.npz"
_VIDEO_EXTS = (".mkv", ".avi", ".mp4", ".mov", ".webm", ".nut")
_PNG_NAME = re.compile(r"^(\d+)\.png$")


# Above this the force log is refused: contact forces at an ablation catheter's tip stay well under
# 1 N (the paper's rig spans about ±0.6 N; clinical targets are 0.1–0.4 N), so tens of "newtons" mean a
# log in another unit (mN, grams-force), which would otherwise train to a flat loss without a word.
MAX_PLAUSIBLE_FORCE_N = 10.0


@dataclasses.dataclass(frozen=True)
class Recording:
  """One validated sequence.

  Attributes:
    path: the recording folder.
    frames: (T, H, W, 3) uint8 RGB.
    frame_times: (T,) float64 seconds, strictly increasing.
    force: (T, 2) float32 newtons (Fx, Fz) at the frame times, linearly interpolated from the log.
    force_log_times: (N,) float64 seconds.
    force_log: (N, 2) float32 newtons (Fx, Fz).
    meta: metadata dict (at least REQUIRED_META).
    background: (H, W, 3) uint8 RGB empty scene, or None.
    truth: ground-truth arrays keyed by name (empty for real recordings).
  """

  path: pathlib.Path
  frames: np.ndarray
  frame_times: np.ndarray
  force: np.ndarray
  force_log_times: np.ndarray
  force_log: np.ndarray
  meta: dict
  background: np.ndarray | None
  truth: dict[str, np.ndarray]

  @property
  def name(self) -> str:
    return self.path.name

  @property
  def num_frames(self) -> int:
    return int(self.frames.shape[0])


def _write_png(path: pathlib.Path, rgb: np.ndarray) -> None:
  ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
  if not ok:
    raise RecordingError(path, "could not encode PNG")
  path.write_bytes(buf.tobytes())


def _write_npz_deterministic(path: pathlib.Path, arrays: dict[str, np.ndarray]) -> None:
  """Like np.savez_compressed, with fixed zip timestamps so equal inputs give equal bytes."""
  with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
    for key in sorted(arrays):
      buf = io.BytesIO()
      np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
      info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
      info.compress_type = zipfile.ZIP_DEFLATED
      zf.writestr(info, buf.getvalue())


def write_recording(path, *, frames: np.ndarray, frame_times: np.ndarray,
                    force_log_times: np.ndarray, force_log: np.ndarray, meta: dict,
                    background: np.ndarray | None = None,
                    truth: dict[str, np.ndarray] | None = None) -> pathlib.Path:
  """Writes a recording folder atomically (built beside it, then renamed into place).

  Args:
    path: destination folder; replaced if it exists.
    frames: (T, H, W, 3) uint8 RGB.
    frame_times: (T,) seconds.
    force_log_times: (N,) seconds.
    force_log: (N, 2) newtons (Fx, Fz).
    meta: JSON-serialisable dict with at least REQUIRED_META.
    background: optional (H, W, 3) uint8 RGB empty scene.
    truth: optional ground-truth arrays.

  Returns:
    The folder path. Equal inputs give byte-identical files.
  """
  path = pathlib.Path(path)
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"frames must be (T,H,W,3) uint8, got {frames.shape} {frames.dtype}")
  missing = [k for k in REQUIRED_META if k not in meta]
  if missing:
    raise ValueError(f"meta lacks {missing}")
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
  try:
    (tmp / FRAMES_DIR).mkdir()
    for i, frame in enumerate(frames):
      _write_png(tmp / FRAMES_DIR / f"{i:06d}.png", frame)
    np.savetxt(tmp / FRAME_TIMES, np.asarray(frame_times, np.float64), fmt="%.6f",
               header="t", comments="")
    log = np.column_stack([np.asarray(force_log_times, np.float64),
                           np.asarray(force_log, np.float64).reshape(-1, 2)])
    np.savetxt(tmp / FORCE_LOG, log, fmt=["%.6f", "%.7f", "%.7f"], delimiter=",",
               header="t,fx,fz", comments="")
    (tmp / META).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    if background is not None:
      _write_png(tmp / BACKGROUND, np.asarray(background, np.uint8))
    if truth:
      _write_npz_deterministic(tmp / TRUTH, truth)
    if path.exists():
      shutil.rmtree(path)
    os.replace(tmp, path)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return path


def is_recording(path) -> bool:
  path = pathlib.Path(path)
  return path.is_dir() and (path / META).exists() and not path.name.startswith(".")


def list_recordings(root, skip_bad: bool = False) -> list[pathlib.Path]:
  """Sorted sub-folders of `root` that hold a recording (a meta.json); hidden folders are skipped.

  Every other visible sub-folder is refused (a recording that lost its meta.json would otherwise
  shrink the dataset without a word), unless `skip_bad`, which leaves them out and says which.
  """
  root = pathlib.Path(root)
  if not root.is_dir():
    raise RecordingError(root, "no such folder of recordings")
  folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
  found = [p for p in folders if is_recording(p)]
  bad = [p for p in folders if not is_recording(p)]
  if bad and not skip_bad:
    more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
    raise RecordingError(bad[0], f"a folder without {META}, so not a recording{more}; remove it, or pass "
                         "--skip_bad to leave such folders out")
  if bad:
    print(f"cforce: skipping {len(bad)} folder(s) of {root} without {META}: "
          f"{', '.join(p.name for p in bad)}", file=sys.stderr)
  if not found:
    raise RecordingError(root, f"holds no recording folders (none with a {META})")
  return found


def _read_image(path: pathlib.Path) -> np.ndarray:
  bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if bgr is None:
    raise RecordingError(path, "unreadable image")
  return bgr[..., ::-1]


def _read_frames(path: pathlib.Path) -> tuple[np.ndarray, pathlib.Path]:
  """Returns frames (T,H,W,3) uint8 RGB and the file or folder they came from."""
  frames_dir = path / FRAMES_DIR
  videos = sorted(p for p in path.iterdir() if p.stem == "video" and p.suffix.lower() in _VIDEO_EXTS)
  if frames_dir.is_dir():
    numbered = sorted((int(m.group(1)), p) for p in frames_dir.iterdir()
                      if (m := _PNG_NAME.match(p.name)))
    if not numbered:
      raise RecordingError(frames_dir, "holds no numbered PNG frames (000000.png, ...)")
    indices = [i for i, _ in numbered]
    if indices != list(range(indices[0], indices[0] + len(indices))):
      raise RecordingError(frames_dir, "frame numbers are not consecutive")
    images = [_read_image(p) for _, p in numbered]
    source = frames_dir
  elif videos:
    source = videos[0]
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
      raise RecordingError(source, "unreadable video")
    images = []
    while True:
      ok, bgr = cap.read()
      if not ok:
        break
      images.append(bgr[..., ::-1])
    cap.release()
    if not images:
      raise RecordingError(source, "video holds no readable frames")
  else:
    raise RecordingError(path, f"no video: expected {FRAMES_DIR}/000000.png ... or video.mkv/.avi/...")
  sizes = {im.shape for im in images}
  if len(sizes) > 1:
    first = images[0].shape
    bad = next(i for i, im in enumerate(images) if im.shape != first)
    raise RecordingError(source, f"frames of differing size: frame 0 is {first[1]}x{first[0]}, "
                         f"frame {bad} is {images[bad].shape[1]}x{images[bad].shape[0]}")
  return np.stack(images).astype(np.uint8, copy=False), source


def frame_size(path) -> tuple[int, int]:
  """(height, width) of a recording's frames, read from its first frame alone."""
  path = pathlib.Path(path)
  frames_dir = path / FRAMES_DIR
  if frames_dir.is_dir():
    first = min((p for p in frames_dir.iterdir() if _PNG_NAME.match(p.name)), default=None)
    if first is None:
      raise RecordingError(frames_dir, "holds no numbered PNG frames (000000.png, ...)")
    return tuple(_read_image(first).shape[:2])
  videos = sorted(p for p in path.iterdir() if p.stem == "video" and p.suffix.lower() in _VIDEO_EXTS)
  if not videos:
    raise RecordingError(path, f"no video: expected {FRAMES_DIR}/000000.png ... or video.mkv/.avi/...")
  cap = cv2.VideoCapture(str(videos[0]))
  ok, bgr = cap.read()
  cap.release()
  if not ok:
    raise RecordingError(videos[0], "video holds no readable frames")
  return tuple(bgr.shape[:2])


def _read_csv(path: pathlib.Path, columns: tuple[str, ...]) -> np.ndarray:
  if not path.exists():
    raise RecordingError(path, "missing")
  try:
    text = path.read_text()
  except (OSError, UnicodeDecodeError) as e:
    raise RecordingError(path, f"unreadable ({e.__class__.__name__})") from None
  lines = text.splitlines()
  if not lines:
    raise RecordingError(path, "empty file")
  if len(lines) > 1 and not text.endswith(("\n", "\r")):
    # A log cut inside its last number still parses; a complete file ends its last row.
    raise RecordingError(path, f"line {len(lines)} has no line end: the file looks cut short (if that row "
                         "is complete, end the file with a newline)")
  header = tuple(c.strip().lower() for c in lines[0].split(","))
  if header != columns:
    raise RecordingError(path, f"header is {','.join(header)!r}, expected {','.join(columns)!r}")
  rows = []
  for n, line in enumerate(lines[1:], start=2):
    if not line.strip():
      continue
    cells = line.split(",")
    if len(cells) != len(columns):
      raise RecordingError(path, f"line {n}: {len(cells)} values, expected {len(columns)} (truncated?)")
    try:
      rows.append([float(c) for c in cells])
    except ValueError:
      raise RecordingError(path, f"line {n}: not a number: {line.strip()!r}") from None
  if not rows:
    raise RecordingError(path, "no data rows")
  return np.asarray(rows, np.float64)


def _check_times(path: pathlib.Path, t: np.ndarray) -> None:
  if not np.all(np.isfinite(t)):
    raise RecordingError(path, "timestamps contain NaN or inf")
  if t.size > 1 and np.any(np.diff(t) <= 0):
    i = int(np.argmax(np.diff(t) <= 0))
    raise RecordingError(path, f"timestamps not strictly increasing at row {i + 2} "
                         f"({t[i]:.6f} then {t[i + 1]:.6f})")


def load_recording(path) -> Recording:
  """Reads and validates one recording folder.

  Raises:
    RecordingError: naming the offending file, for a missing or unreadable video, frame count not
      equal to the number of timestamps, non-monotonic timestamps, a force log that does not cover
      the frames, a truncated or malformed force log, NaN/inf force, missing metadata keys, or
      frames of differing size.
  """
  path = pathlib.Path(path)
  if not path.is_dir():
    raise RecordingError(path, "no such recording folder")
  meta_path = path / META
  if not meta_path.exists():
    raise RecordingError(meta_path, "missing")
  try:
    meta = json.loads(meta_path.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise RecordingError(meta_path, f"not valid JSON ({e})") from None
  if not isinstance(meta, dict):
    raise RecordingError(meta_path, "must hold a JSON object")
  missing = [k for k in REQUIRED_META if k not in meta]
  if missing:
    raise RecordingError(meta_path, f"missing metadata keys: {', '.join(missing)}")
  for k in REQUIRED_META:
    if not isinstance(meta[k], (int, float)) or not np.isfinite(meta[k]):
      raise RecordingError(meta_path, f"{k} must be a finite number, got {meta[k]!r}")
  if meta["mm_per_px"] <= 0:
    raise RecordingError(meta_path, f"mm_per_px must be positive, got {meta['mm_per_px']}")

  frames, frames_source = _read_frames(path)

  times_path = path / FRAME_TIMES
  frame_times = _read_csv(times_path, ("t",))[:, 0]
  _check_times(times_path, frame_times)
  if frame_times.size != frames.shape[0]:
    raise RecordingError(times_path, f"{frame_times.size} timestamps for {frames.shape[0]} frames "
                         f"in {frames_source.name}")

  force_path = path / FORCE_LOG
  log = _read_csv(force_path, ("t", "fx", "fz"))
  log_t, log_f = log[:, 0], log[:, 1:]
  _check_times(force_path, log_t)
  if not np.all(np.isfinite(log_f)):
    row = int(np.argmax(~np.all(np.isfinite(log_f), axis=1)))
    raise RecordingError(force_path, f"NaN or inf force at line {row + 2}")
  peak = np.abs(log_f).max(axis=1)
  if peak.max() > MAX_PLAUSIBLE_FORCE_N:
    row = int(np.argmax(peak > MAX_PLAUSIBLE_FORCE_N))
    raise RecordingError(force_path, f"|force| of {peak[row]:.4g} N at line {row + 2}: a catheter's contact "
                         f"force stays below a few N (limit {MAX_PLAUSIBLE_FORCE_N:g} N) — is the log in mN "
                         "or grams? it must be in newtons")
  half_period = 0.5 * float(np.median(np.diff(log_t))) if log_t.size > 1 else 0.0
  if log_t[0] > frame_times[0] + half_period or log_t[-1] < frame_times[-1] - half_period:
    raise RecordingError(force_path, f"force log covers {log_t[0]:.3f}-{log_t[-1]:.3f} s but frames "
                         f"span {frame_times[0]:.3f}-{frame_times[-1]:.3f} s")
  force = np.stack([np.interp(frame_times, log_t, log_f[:, k]) for k in range(2)], axis=-1)

  background = None
  bg_path = path / BACKGROUND
  if bg_path.exists():
    background = _read_image(bg_path)
    if background.shape != frames.shape[1:]:
      raise RecordingError(bg_path, f"background is {background.shape[1]}x{background.shape[0]}, "
                           f"frames are {frames.shape[2]}x{frames.shape[1]}")

  truth: dict[str, np.ndarray] = {}
  truth_path = path / TRUTH
  if truth_path.exists():
    try:
      with np.load(truth_path, allow_pickle=False) as z:
        truth = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
      raise RecordingError(truth_path, f"unreadable ground truth ({e})") from None

  return Recording(path=path, frames=frames, frame_times=frame_times,
                   force=force.astype(np.float32), force_log_times=log_t,
                   force_log=log_f.astype(np.float32), meta=meta, background=background,
                   truth=truth)


def read_truth(path: str | os.PathLike, keys: tuple[str, ...]) -> dict[str, np.ndarray] | None:
  """The arrays `keys` of a recording folder's truth.npz, or None where the recording has no ground
  truth or lacks one of them (a real rig's recordings; a simulator that did not record them)."""
  truth_path = pathlib.Path(path) / TRUTH
  if not truth_path.is_file():
    return None
  try:
    with np.load(truth_path, allow_pickle=False) as z:
      if not all(k in z.files for k in keys):
        return None
      return {k: z[k] for k in keys}
  except (OSError, ValueError, zipfile.BadZipFile) as e:
    raise RecordingError(truth_path, f"unreadable ground truth ({e})") from None


def summarize(rec: Recording) -> str:
  """One line describing a loaded recording."""
  t = rec.frame_times
  fps = (rec.num_frames - 1) / (t[-1] - t[0]) if rec.num_frames > 1 else float("nan")
  h, w = rec.frames.shape[1:3]
  return (f"{rec.name}: {rec.num_frames} frames {w}x{h} at {fps:.2f} Hz, "
          f"{rec.force_log_times.size} force samples, Fx {rec.force[:, 0].min():+.3f}..{rec.force[:, 0].max():+.3f} N, "
          f"Fz {rec.force[:, 1].min():+.3f}..{rec.force[:, 1].max():+.3f} N, "
          f"background {'yes' if rec.background is not None else 'no'}, "
          f"truth {','.join(sorted(rec.truth)) or 'none'}")


def main(argv: list[str] | None = None) -> int:
  """`python -m cforce.data.recording DIR [DIR ...]`: validates recordings and prints a summary each.

  A DIR is one recording folder or a folder of them. Exit status 2 on the first invalid one.
  """
  import argparse
  parser = argparse.ArgumentParser(prog="python -m cforce.data.recording",
                                   description="Validate cforce recording folders.")
  parser.add_argument("paths", nargs="+", help="recording folder(s) or folder(s) of recordings")
  args = parser.parse_args(argv)
  for p in map(pathlib.Path, args.paths):
    for rec_path in ([p] if is_recording(p) else list_recordings(p)):
      print(summarize(load_recording(rec_path)))
  return 0


if __name__ == "__main__":
  from cforce.errors import cli_main
  sys.exit(cli_main(main)())
