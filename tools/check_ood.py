"""How well the stream's out-of-distribution score separates unusual frames from normal ones.

  python tools/check_ood.py --workdir RUN [--recordings DIR] [--max_sequences 4] [--out ood.json]

Streams the run's test recordings as they are (normal frames) and three times altered from a third
of the way in (unusual frames), the way a rig goes wrong during a session:

  lighting        the exposure jumps: every pixel × 1.6 (clipped); lighting_mild: × 1.2
  camera          the camera is knocked: the image shifts by 6 % of its width and 4 % of its
                  height; camera_mild: by 2 % and 1.5 %
  leaving         the catheter leaves the view: the image slides sideways by 8 % of its width a frame

and prints, per alteration and over all, the AUROC of the score (frames without a tip electrode
rank highest, as the stream flags them) and the fraction of each kind of frame the stream flags.
RUN needs its calibration.json (written by `cforce.evaluate`); the recordings default to the run's
raw_dir, the sequences to its test split.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cforce import experiment  # noqa: E402
from cforce import streaming  # noqa: E402
from cforce.data import recording as recording_lib  # noqa: E402
from cforce.errors import ConfigError, cli_main  # noqa: E402

KINDS = ('lighting', 'lighting_mild', 'camera', 'camera_mild', 'leaving')
_GAIN = {'lighting': 1.6, 'lighting_mild': 1.2}
_SHIFT = {'camera': (0.06, 0.04), 'camera_mild': (0.02, 0.015)}


def alter(frames: np.ndarray, kind: str, start: int) -> np.ndarray:
  """(T, H, W, 3) uint8 frames with `kind` applied from frame `start` on."""
  import cv2  # pylint: disable=g-import-not-at-top
  out = frames.copy()
  h, w = frames.shape[1:3]
  for t in range(start, len(frames)):
    if kind in _GAIN:
      out[t] = np.clip(frames[t].astype(np.float32) * _GAIN[kind], 0, 255).astype(np.uint8)
      continue
    fx, fy = _SHIFT.get(kind, (0.08 * (t - start + 1), 0.0))
    dx, dy = fx * w, fy * h
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    out[t] = cv2.warpAffine(frames[t], m, (w, h), borderMode=cv2.BORDER_REPLICATE)
  return out


def stream_scores(run, rec, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(T,) scores (inf where the tip electrode is not found) and (T,) flags of `frames` streamed."""
  scores, flags = streaming.ood_scores(run, frames, rec.meta, background=rec.background, name=rec.name)
  return scores, np.asarray([bool(f) for f in flags])


def auroc(normal: np.ndarray, unusual: np.ndarray) -> float:
  from sklearn import metrics  # pylint: disable=g-import-not-at-top
  scores = np.concatenate([normal, unusual])
  finite = np.where(np.isfinite(scores), scores, np.nanmax(scores[np.isfinite(scores)]) + 1.0)
  return float(metrics.roc_auc_score(np.r_[np.zeros(len(normal)), np.ones(len(unusual))], finite))


@cli_main
def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--workdir', required=True)
  p.add_argument('--recordings', default='', help="recordings folder (default: the run's raw_dir)")
  p.add_argument('--max_sequences', type=int, default=4)
  p.add_argument('--out', default='', help='write the figures as JSON here')
  args, _ = experiment.parse_tool_args(p, sys.argv[1:] if argv is None else argv)
  experiment.enable_compilation_cache()
  run = streaming.load_run(args.workdir)
  if run.calibration is None:
    raise ConfigError(f'{args.workdir}: no usable calibration.json (python -m cforce.evaluate --workdir '
                      f'{args.workdir})')
  data = experiment.load_data(run.config)
  raw = pathlib.Path(args.recordings or data.info.get('raw_dir', ''))
  names = [data.examples[i]['name'] for i in data.split.test][:args.max_sequences]
  normal, flagged_normal = [], []
  unusual = {k: [] for k in KINDS}
  flagged = {k: [] for k in KINDS}
  for name in names:
    rec = recording_lib.load_recording(raw / name)
    s, f = stream_scores(run, rec, rec.frames)
    normal.append(s)
    flagged_normal.append(f)
    start = len(rec.frames) // 3
    for k in KINDS:
      s, f = stream_scores(run, rec, alter(rec.frames, k, start))
      unusual[k].append(s[start:])
      flagged[k].append(f[start:])
    print(f'{name}: streamed as recorded and {len(KINDS)} times altered', file=sys.stderr, flush=True)
  normal_all = np.concatenate(normal)
  result = {'sequences': names, 'normal_frames': int(len(normal_all)),
            'normal_flagged': float(np.mean(np.concatenate(flagged_normal))), 'kinds': {}}
  for k in KINDS:
    u = np.concatenate(unusual[k])
    result['kinds'][k] = {'frames': int(len(u)), 'auroc': auroc(normal_all, u),
                          'flagged': float(np.mean(np.concatenate(flagged[k])))}
  result['auroc_all'] = auroc(normal_all, np.concatenate([np.concatenate(unusual[k]) for k in KINDS]))
  print(f"normal frames: {result['normal_frames']}, flagged {100 * result['normal_flagged']:.1f} %")
  for k, r in result['kinds'].items():
    print(f"{k:13s} {r['frames']:4d} frames  AUROC {r['auroc']:.3f}  flagged {100 * r['flagged']:.1f} %")
  print(f"all           AUROC {result['auroc_all']:.3f}")
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(result, indent=2) + '\n')
  return 0


if __name__ == '__main__':
  sys.exit(main())
