"""Live force estimation, one frame at a time: `python -m cforce.stream --workdir RUN (--recording DIR |
--video FILE | --camera INDEX) [--out forces.csv] [--video_out annotated.mp4] [--plot]`.

The command around the library `cforce.streaming` (load_run, init, step, stream_frames): frame
sources (a recording folder, a video file, a camera), the annotated video, the live plot and the CSV.
It writes `frame,t,fx,fz,fx_lo,fx_hi,fz_lo,fz_hi,ood,flag,latency_s` (t: the recording's frame time,
or seconds since the first frame for a video or camera; the interval at the run's nominal
interval.level and the out-of-distribution score, both from RUN/calibration.json; flag
'tip_not_found' or 'unlike_training' where the estimate is doubtful) and prints a summary of the
per-frame latency and of the flags.

ViBe needs the empty scene: a recording brings its background.png; for a video or camera give
`--background plate.png`, or `--background_frames N` to take the median of the first N frames (the
scene before the catheter enters) as the plate, which are then not estimated. Without either, ViBe
starts from the first frame, which already holds the catheter, and the stream says so.

A camera that does not open, a frame of another size than the first or than the training frames, a
run without a checkpoint: one line, exit 2.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
import sys
import tempfile
import time
from typing import Any, Iterator

from absl import flags
import numpy as np

from cforce import cli
from cforce import experiment
from cforce import streaming
from cforce.data import recording as recording_lib
from cforce.errors import ConfigError, RecordingError, cli_main

# The library, under the names this module had before it moved to cforce.streaming.
Run, load_run, init, step, stream_frames, STAGES = (streaming.Run, streaming.load_run, streaming.init,
                                                    streaming.step, streaming.stream_frames, streaming.STAGES)


# --------------------------------------------------------------------------------------------------
# Frame sources and the command.


def _recording_frames(path: pathlib.Path):
  rec = recording_lib.load_recording(path)
  return rec.name, rec.meta, rec.background, ((t, f) for t, f in zip(rec.frame_times, rec.frames))


def _capture_frames(source, what: str) -> Iterator[tuple[float, np.ndarray]]:
  import cv2  # pylint: disable=g-import-not-at-top
  cap = cv2.VideoCapture(source)
  if not cap.isOpened():
    raise RecordingError(what, 'cannot be opened')
  t0 = None
  try:
    while True:
      ok, bgr = cap.read()
      if not ok:
        return
      now = time.monotonic()
      t0 = now if t0 is None else t0
      yield now - t0, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
  finally:
    cap.release()


def _plate(args, frames):
  """(background or None, the frames left) of a video or camera: the plate from --background, or the
  median of the first --background_frames frames."""
  if args.background and args.background_frames:
    raise ConfigError('--background, --background_frames: give one of them')
  if args.background:
    import cv2  # pylint: disable=g-import-not-at-top
    bgr = cv2.imread(args.background, cv2.IMREAD_COLOR)
    if bgr is None:
      raise ConfigError(f'{args.background}: cannot read the background image')
    return np.ascontiguousarray(bgr[..., ::-1]), frames
  n = int(args.background_frames)
  if n < 0:
    raise ConfigError(f'--background_frames: must be >= 0, got {n}')
  if not n:
    return None, frames
  frames = iter(frames)
  first = [f for _, (_, f) in zip(range(n), frames)]
  if len(first) < n:
    raise ConfigError(f'--background_frames {n}: the source has only {len(first)} frames')
  return np.median(np.stack(first), axis=0).round().astype(np.uint8), frames


def _meta_from_args(args) -> dict[str, Any]:
  if args.meta:
    try:
      meta = json.loads(pathlib.Path(args.meta).read_text())
    except (OSError, json.JSONDecodeError) as e:
      raise ConfigError(f'{args.meta}: cannot read metadata ({e})') from None
  else:
    meta = {}
  if args.tissue_angle is not None:
    meta['tissue_angle_deg'] = args.tissue_angle
  if args.mm_per_px is not None:
    meta['mm_per_px'] = args.mm_per_px
  missing = [k for k in ('tissue_angle_deg', 'mm_per_px') if k not in meta]
  if missing:
    raise ConfigError(f'--video/--camera need the rig geometry: give --meta meta.json or '
                      f'--{missing[0].replace("_deg", "")}')
  return meta


def _annotator(path: str, fps: float):
  import cv2  # pylint: disable=g-import-not-at-top
  holder = {}

  def write(frame, force, assessment=None):
    if 'w' not in holder:
      h, w = frame.shape[:2]
      holder['w'] = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'mp4v'), fps, (w, h))
      if not holder['w'].isOpened():
        raise ConfigError(f'{path}: cannot write a video there')
    bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
    a = assessment
    for row, k in enumerate('xz'):
      text = f'F{k} {force[row]:+.3f} N'
      if a is not None and a.lo is not None:
        text += f'  [{a.lo[row]:+.3f}, {a.hi[row]:+.3f}]'
      cv2.putText(bgr, text, (10, 30 + 30 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 255), 2)
    if a is not None and a.flag:
      cv2.putText(bgr, a.flag.replace('_', ' '), (10, 90), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 255), 2)
    holder['w'].write(bgr)

  write.close = lambda: holder['w'].release() if 'w' in holder else None
  return write


def has_display() -> bool:
  """Whether a plot window can open here (an X/Wayland display, or macOS / Windows)."""
  return sys.platform in ('darwin', 'win32') or bool(os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY'))


def _live_plot(every: int = 5, history_s: float = 20.0):
  """plot(t, force): a window with Fx and Fz over the last `history_s` seconds, redrawn every
  `every` frames so drawing never holds up the estimate."""
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  plt.ion()
  fig, ax = plt.subplots(figsize=(7, 3))
  lines = [ax.plot([], [], label=k)[0] for k in ('Fx', 'Fz')]
  ax.set_xlabel('time (s)')
  ax.set_ylabel('force (N)')
  ax.legend(loc='upper left')
  ts, fs = [], []

  def plot(t, force):
    ts.append(t)
    fs.append(np.asarray(force, np.float64))
    if len(ts) % every:
      return
    keep = [i for i, x in enumerate(ts) if x >= ts[-1] - history_s]
    for k, line in enumerate(lines):
      line.set_data([ts[i] for i in keep], [fs[i][k] for i in keep])
    ax.relim()
    ax.autoscale_view()
    fig.canvas.draw_idle()
    plt.pause(0.001)

  return plot


def _flags() -> flags.FlagValues:
  fv = flags.FlagValues()
  flags.DEFINE_string('workdir', None, 'run directory of cforce.train', flag_values=fv)
  flags.DEFINE_string('checkpoint', 'best', "'best', 'latest' or a step number", flag_values=fv)
  flags.DEFINE_string('recording', None, 'a recording folder (cforce.data.recording format)', flag_values=fv)
  flags.DEFINE_string('video', None, 'a video file OpenCV reads', flag_values=fv)
  flags.DEFINE_integer('camera', None, 'a camera index OpenCV opens', flag_values=fv)
  flags.DEFINE_string('meta', None, 'meta.json with tissue_angle_deg and mm_per_px (video/camera)', flag_values=fv)
  flags.DEFINE_float('tissue_angle', None, 'tissue_angle_deg (video/camera)', flag_values=fv)
  flags.DEFINE_float('mm_per_px', None, 'mm_per_px (video/camera)', flag_values=fv)
  flags.DEFINE_string('name', 'live', "what seeds ViBe's randomness (video/camera); a recording's folder name "
                      'reproduces what prepare computed for it', flag_values=fv)
  flags.DEFINE_string('background', None, 'the empty scene as an image file (video/camera)', flag_values=fv)
  flags.DEFINE_integer('background_frames', 0, 'take the median of the first N frames, the scene before the '
                       'catheter enters, as the empty scene (video/camera); they are not estimated', flag_values=fv)
  flags.DEFINE_string('out', None, 'CSV of frame,t,fx,fz,fx_lo,fx_hi,fz_lo,fz_hi,ood,flag,latency_s '
                      '(default: stdout)', flag_values=fv)
  flags.DEFINE_string('video_out', None, 'annotated output video (.mp4)', flag_values=fv)
  flags.DEFINE_boolean('plot', False, 'a live plot window of Fx, Fz (needs a display)', flag_values=fv)
  return fv


@cli_main
def main(argv: list[str] | None = None) -> int:
  """argv: program name first, then the flags; None reads sys.argv."""
  args = cli.parse(sys.argv if argv is None else argv, _flags(),
                   'python -m cforce.stream --workdir RUN (--recording DIR | --video FILE | --camera INDEX) '
                   '[--out forces.csv] [--video_out annotated.mp4] [--plot]')
  cli.require(args, 'workdir')
  sources = [n for n in ('recording', 'video', 'camera') if args[n].value is not None]
  if len(sources) != 1:
    raise ConfigError('--recording, --video, --camera: give exactly one frame source'
                      + (f' (got {", ".join("--" + n for n in sources)})' if sources else ''))
  try:
    checkpoint: str | int = int(args.checkpoint)
  except ValueError:
    checkpoint = args.checkpoint
  experiment.enable_compilation_cache()
  run = load_run(args.workdir, checkpoint)
  for note in run.notes:
    print(f'cforce: {note}', file=sys.stderr)
  if args.recording:
    if args.background or args.background_frames:
      raise ConfigError('--background, --background_frames: for --video/--camera; a recording brings its own '
                        'background.png')
    name, meta, background, frames = _recording_frames(pathlib.Path(args.recording))
  else:
    name, meta = args.name, _meta_from_args(args)
    frames = _capture_frames(args.video if args.video else args.camera,
                             args.video if args.video else f'camera {args.camera}')
    background, frames = _plate(args, frames)
  if background is None:
    print('cforce: no empty-scene plate: ViBe starts from the first frame, which already shows the catheter, '
          'so the shape is doubtful until its model adapts (give --background or --background_frames)',
          file=sys.stderr)
  annotate = _annotator(args.video_out, 10.0) if args.video_out else None
  plot = None
  if args.plot:
    if has_display():
      plot = _live_plot()
    else:
      print('cforce: no display here: --plot ignored (the CSV and --video_out still work)', file=sys.stderr)
  out_path = pathlib.Path(args.out) if args.out else None
  tmp = None
  try:
    if out_path is None:
      f = sys.stdout
    else:
      out_path.parent.mkdir(parents=True, exist_ok=True)
      fd, tmp = tempfile.mkstemp(prefix=f'.{out_path.name}.', dir=out_path.parent)
      f = os.fdopen(fd, 'w', newline='')
    try:
      writer = csv.writer(f)
      writer.writerow(streaming.CSV_HEADER)
      summary = stream_frames(run, frames, meta, background=background, name=name, writer=writer,
                              video_out=annotate, plot=plot)
    finally:
      if f is not sys.stdout:
        f.close()
    if tmp is not None:
      os.replace(tmp, out_path)
      tmp = None
  except OSError as e:
    raise ConfigError(f'{e.filename or args.out}: {e.strerror}') from None
  finally:
    if tmp is not None and os.path.exists(tmp):
      os.unlink(tmp)
    if annotate is not None:
      annotate.close()
  print(f"cforce: streamed {summary['frames']} frames with {run.config.model.name} (step "
        f"{run.checkpoint_step}): latency median {summary['latency_median_s'] * 1e3:.1f} ms, p95 "
        f"{summary['latency_p95_s'] * 1e3:.1f} ms ({1 / summary['latency_median_s']:.1f} frames/s); first "
        f"frame {summary['first_frame_s']:.1f} s with compilation", file=sys.stderr)
  flagged = {k: v for k, v in summary['flags'].items() if v}
  if flagged:
    print('cforce: flagged ' + ', '.join(f'{v} of {summary["frames"]} frames {k.replace("_", " ")}'
                                         for k, v in flagged.items()), file=sys.stderr)
  return 0


if __name__ == '__main__':
  sys.exit(main())
