"""Calibrated intervals around every estimate, and a score for inputs unlike the training data.

**Intervals: split conformal over whole held-out sequences.** Calibration takes whole sequences whose
estimates came from a network that never trained on them, since frames within a sequence are not
exchangeable: the run's validation split (interval.calibration 'validation'), or every training
sequence estimated by a sub-model trained without it ('crossfit', `cforce.crossfit`: 4–5 times as
many sequences, and none that chose the checkpoint). Per axis a, the interval of a frame is

    ŷ_a ± q_a(level) · s_a,     s_a = max(w_a · x, floor_a)

`s_a` is the frame's *scale*, a non-negative linear function of a few numbers x the frame's own
estimate gives:

* 'neighbours' (the default): x = (1, g_a(ŷ)), where g_a is the mean |error| on axis a of the k
  calibration frames whose estimates (ŷ_x, ŷ_z) lie nearest the frame's, each axis in units of its
  spread over the calibration frames, k a fifth of them (`neighbour_error`). How wrong the network is
  depends on where in the force plane it is, and not only on |ŷ|: on the demo's calibration frames
  (seeds 113–118, fold 0) the mean |error| is about half the average where ŷ_z > −0.02 N (little or
  no contact) and 1.5 (X) and 1.8 (Z) times it where ŷ_z < −0.15 N, and in X it is a third larger at
  a small backward drag (−0.02 < ŷ_x < 0 N) than at the same forward one, which no combination of
  |ŷ_x| and |ŷ_z| follows. A calibration frame's own g leaves out its sequence's
  frames, so that its score |error| / s sees a scale as blind to that sequence as a new sequence's is.
* 'scaled': x = (1, |ŷ_x|, |ŷ_z|, d), d the frame's out-of-distribution score (below).
* 'constant': x = (1), a fixed-width band.

The weights are a least-squares fit of the calibration frames' |error| on x, taken only
`interval.scale_fraction` (½) of the way from the constant scale (mean |error|) to that fit, for two
reasons: the band of least mean width at a given coverage grows slower than the error's scale (for
Laplace errors of scale σ, as σ·ln(c/σ)), and from a few dozen sequences the fitted slopes are
noisy, and a noisy scale widens the conformal quantile of |error| / s by more than it saves. The
multiplier `q_a(level)` is the conformal quantile of |error| / s over the calibration frames: the
⌈(n + 1)·level⌉-th smallest of the n scores. The scale reads only the frame's own estimate (and,
with 'scaled', geometry), so the interval is causal and the stream computes what evaluation does;
the point estimate is never touched.

Measured (`tools/probe_interval.py`, docs/results.md "How far the interval can adapt"): for the demo,
calibrated by crossfit, with 4-fold CV, the 'neighbours' design was chosen on simulator seeds
113–118 and then measured at fresh seeds 121 and 122: its mean width is 0.989 (X) and 0.996 (Z) on
average of the constant band fitted on the same calibration sequences with the same coverage, which
it holds at 88.2 % and 86.3 % of the test frames. Over the ten seeds 113–122 it is 0.980 and 0.971
(per seed 0.90–1.01 and 0.89–1.03); 'scaled' gives 0.984 and 0.994. At seeds 123 and 124,
measured after the design was fixed, it is 0.969 and 0.976 at 90.0 % and 91.1 % coverage. Once
the estimate is near the true-configuration oracle, most of its error is an offset per sequence
(about half the variance of |error| lies between sequences), and there is little for any per-frame
scale to find: one equal to each sequence's own RMS error, were it known, gives 0.83 / 0.85, and
boosted trees on all the simulator knows of each frame 0.90 / 0.96 (ten seeds).

Scores of frames in one sequence are correlated, so the coverage guarantee of exchangeable conformal
prediction holds across sequences only approximately; `coverage` measures what it is on the test
split.

**Out of distribution: a Mahalanobis distance of the frame's geometry.** Per frame, the shape moments
(`cforce.preprocess.moments`), the tip angle and, where the pipeline reads it, the links reading. The
training split's frames give their mean and a shrunk (Ledoit–Wolf) covariance; the score is the
distance divided by √D (about 1 for a typical training frame). A frame is flagged when its score
exceeds the 99th percentile of held-out scores (each training sequence scored by the model fitted
without it, and the calibration sequences), or when no tip electrode was found in it. A camera that
moved, a lighting change that floods the background subtraction, or a catheter leaving the view move
these numbers far from where the training data put them. What the score cannot see is a rig whose
mechanics differ: a stiffer catheter bends into shapes the training data hold, for other forces (on
the simulator's `stiff` rig it flagged none of the frames, and the unadapted 90 % interval covered Z
on 58 % of them; docs/results.md, robustness). Only recordings of that rig tell.

Everything a run needs is one JSON file, RUN/calibration.json, written by `cforce.evaluate` (and by
training's final evaluation) and read by `cforce.stream`.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Any, Mapping, Sequence

import numpy as np

from cforce.errors import ConfigError
from cforce.io import atomic_write_text, to_json
from cforce.preprocess import moments

FILE = 'calibration.json'
LEVELS = (0.5, 0.8, 0.9, 0.95)  # the nominal levels evaluation reports
METHODS = ('neighbours', 'scaled', 'constant')
SCALE_FRACTION = 0.5            # interval.scale_fraction's default (module doc)
NEIGHBOUR_FRACTION = 0.2        # of the calibration frames, the neighbours a 'neighbours' scale averages
OOD_QUANTILE = 0.99             # of the calibration frames' scores: the flag's threshold
AXES = ('x', 'z')
# What a run's interval was calibrated on (interval.calibration), as the summary line names it.
CALIBRATION_SETS = {'validation': 'validation sequences', 'crossfit': 'out-of-fold training sequences'}


def scale_design(pred: np.ndarray, ood: np.ndarray) -> np.ndarray:
  """(T, 2) estimates (N) and (T,) out-of-distribution scores -> (T, 4) float64 (1, |ŷ_x|, |ŷ_z|, d),
  what the scale is a linear function of."""
  pred = np.asarray(pred, np.float64)
  return np.concatenate([np.ones((len(pred), 1)), np.abs(pred), np.asarray(ood, np.float64).reshape(-1, 1)],
                        axis=1)


def conformal_quantile(scores: np.ndarray, level: float) -> float:
  """The ⌈(n + 1)·level⌉-th smallest of n scores (inf when that exceeds n): split conformal's
  multiplier for coverage ≥ level on an exchangeable new point."""
  s = np.sort(np.asarray(scores, np.float64).ravel())
  k = math.ceil((len(s) + 1) * level)
  return float(s[k - 1]) if k <= len(s) else float('inf')


def fit_intervals(preds: Sequence[np.ndarray], targets: Sequence[np.ndarray], oods: Sequence[np.ndarray], *,
                  method: str = 'neighbours', levels: Sequence[float] = LEVELS,
                  scale_fraction: float = SCALE_FRACTION) -> dict[str, Any]:
  """The interval model from calibration sequences (see module doc).

  Args:
    preds, targets: per sequence (T_i, 2) estimated and measured force, N.
    oods: per sequence (T_i,) out-of-distribution scores (`ood_score`).
    method: 'neighbours', 'scaled' or 'constant'.
    levels: the nominal coverages to hold multipliers for, each in (0, 1).
    scale_fraction: how much of the fitted scale's variation 'neighbours' and 'scaled' keep (`fit_scale`).

  Returns:
    JSON-ready {'method', 'scale_fraction', 'num_sequences', 'num_frames', 'weights': {axis: [w0, ..]},
    'floor': {axis: N}, 'multiplier': {axis: {str(level): q}}}, and with 'neighbours' the
    calibration frames the scale looks up, 'neighbours': {'k', 'spread': [N, N], 'estimate': (N, 2)
    list, 'error': {axis: (N,) list}}.
  """
  if method not in METHODS:
    raise ConfigError(f"interval.method: {method!r} is not one of {', '.join(METHODS)}")
  if not 0.0 <= float(scale_fraction) <= 1.0:
    raise ConfigError(f'interval.scale_fraction: {scale_fraction} is not in [0, 1] (0: a constant band, '
                      '1: the least-squares scale)')
  if not preds:
    raise ConfigError('interval calibration: no calibration sequences (the run has an empty validation split)')
  pred = np.concatenate([np.asarray(p, np.float64) for p in preds])
  err = np.abs(pred - np.concatenate([np.asarray(t, np.float64) for t in targets]))
  ood = np.concatenate([np.asarray(o, np.float64) for o in oods])
  out: dict[str, Any] = {'method': method, 'scale_fraction': float(scale_fraction),
                         'num_sequences': len(preds), 'num_frames': int(len(pred)),
                         'weights': {}, 'floor': {}, 'multiplier': {}}
  if method == 'neighbours':
    out['neighbours'] = neighbour_table(pred, err)
    sequence = np.concatenate([np.full(len(p), i) for i, p in enumerate(preds)])
    # A calibration frame's scale must not know its own error, nor its sequence's: looked up among
    # the other sequences' frames, as a new sequence's are among all of them.
    looked_up = neighbour_error(out['neighbours'], pred, exclude=sequence, groups=sequence)
  for i, axis in enumerate(AXES):
    if method == 'neighbours':
      design = np.stack([np.ones(len(pred)), looked_up[:, i]], axis=1)
    elif method == 'scaled':
      design = scale_design(pred, ood)
    else:
      design = np.ones((len(pred), 1))
    w, floor, multiplier = fit_scale(design, err[:, i], levels, scale_fraction)
    out['weights'][axis] = [float(v) for v in w]
    out['floor'][axis] = floor
    out['multiplier'][axis] = multiplier
  return out


def neighbour_table(pred: np.ndarray, err: np.ndarray) -> dict[str, Any]:
  """What a 'neighbours' scale looks up: the calibration frames' (N, 2) estimates and |errors| (N),
  the estimates' spread per axis (the distance's units) and k."""
  spread = np.maximum(pred.std(axis=0), 1e-9)
  return {'k': max(1, int(round(NEIGHBOUR_FRACTION * len(pred)))), 'spread': [float(v) for v in spread],
          'estimate': pred.tolist(), 'error': {a: err[:, i].tolist() for i, a in enumerate(AXES)}}


def neighbour_error(table: Mapping[str, Any], pred: np.ndarray, *, exclude: np.ndarray | None = None,
                    groups: np.ndarray | None = None, chunk: int = 512) -> np.ndarray:
  """(T, 2) estimates (N) -> (T, 2) float64: per axis, the mean |error| of the k calibration frames
  whose estimates lie nearest (Euclidean, each axis in units of its spread), ties broken by the
  frames' order so that one frame and a batch get the same answer. With `exclude` (T,) and `groups`
  (N,), the frames of a row's own group are left out (the calibration frames themselves)."""
  points = np.asarray(table['estimate'], np.float64) / np.asarray(table['spread'], np.float64)
  errors = np.stack([np.asarray(table['error'][a], np.float64) for a in AXES], axis=1)
  x = np.asarray(pred, np.float64).reshape(-1, 2) / np.asarray(table['spread'], np.float64)
  k = int(table['k'])
  out = np.empty((len(x), 2))
  for start in range(0, len(x), chunk):
    rows = slice(start, start + chunk)
    dist = ((x[rows, None, :] - points[None]) ** 2).sum(-1)
    if exclude is not None:
      dist[np.asarray(exclude)[rows, None] == np.asarray(groups)[None]] = np.inf
    nearest = np.argsort(dist, axis=1, kind='stable')[:, :k]
    out[rows] = errors[nearest].mean(axis=1)
  return out


def fit_scale(design: np.ndarray, err: np.ndarray, levels: Sequence[float] = LEVELS,
              scale_fraction: float = SCALE_FRACTION) -> tuple[np.ndarray, float, dict[str, float]]:
  """One axis' scale and multipliers from calibration frames (see module doc).

  Args:
    design: (N, P) what the scale is a non-negative linear function of, its first column ones; P = 1
      gives the constant band.
    err: (N,) the frames' |error|, N.
    levels: nominal coverages.
    scale_fraction: the weights are this fraction of the least-squares fit plus the rest of the
      constant scale (mean |error|, on the first column): 1 keeps the fit, 0 is the constant band.

  Returns:
    (P,) weights, the floor (N; 1 for the constant band, whose scale is 1) and {str(level): q}.
  """
  from scipy import optimize  # pylint: disable=g-import-not-at-top
  design, err = np.asarray(design, np.float64), np.asarray(err, np.float64)
  if design.shape[1] == 1:
    w, floor = np.array([1.0]), 1.0
  else:
    # The floor keeps a frame with a zero estimate from getting a zero-width interval.
    floor = max(0.1 * float(err.mean()), 1e-6)
    w, _ = optimize.nnls(design, err)
    constant = np.r_[float(err.mean()), np.zeros(design.shape[1] - 1)]
    w = constant if not np.any(w > 0) else scale_fraction * w + (1.0 - scale_fraction) * constant
  scores = err / _scale(design, w, floor)
  return w, floor, {str(float(lv)): conformal_quantile(scores, lv) for lv in levels}


def _scale(design: np.ndarray, w: Sequence[float], floor: float) -> np.ndarray:
  return np.maximum(design @ np.asarray(w, np.float64), floor)


def half_width(model: Mapping[str, Any], pred: np.ndarray, ood: np.ndarray, level: float) -> np.ndarray:
  """(T, 2) estimates and (T,) scores -> (T, 2) float64 half-widths (N) of the nominal `level` interval."""
  key = str(float(level))
  if key not in model['multiplier']['x']:
    raise ConfigError(f"interval level {level}: not calibrated (calibrated: "
                      f"{', '.join(model['multiplier']['x'])})")
  pred = np.asarray(pred, np.float64).reshape(-1, 2)
  ood = np.asarray(ood, np.float64).reshape(-1)
  if model['method'] == 'neighbours':
    looked_up = neighbour_error(model['neighbours'], pred)
    designs = [np.stack([np.ones(len(pred)), looked_up[:, i]], axis=1) for i in range(len(AXES))]
  else:  # 'scaled', and 'constant' whose one weight reads the first column
    design = scale_design(pred, ood)
    designs = [design[:, :len(model['weights'][a])] for a in AXES]
  return np.stack([model['multiplier'][a][key] * _scale(d, model['weights'][a], model['floor'][a])
                   for a, d in zip(AXES, designs)], axis=1)


def interval(model: Mapping[str, Any], pred: np.ndarray, ood: np.ndarray,
             level: float) -> tuple[np.ndarray, np.ndarray]:
  """(lo, hi), each (T, 2) float64 N, of the nominal `level` interval around (T, 2) estimates with
  (T,) out-of-distribution scores."""
  h = half_width(model, pred, ood, level)
  pred = np.asarray(pred, np.float64)
  return pred - h, pred + h


def coverage(model: Mapping[str, Any], pred: np.ndarray, target: np.ndarray, ood: np.ndarray,
             levels: Sequence[float] = LEVELS) -> dict[str, Any]:
  """Per axis and nominal level, `efficiency` of the interval on (N, 2) frames."""
  pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
  err = np.abs(pred - target)
  return {axis: {str(float(lv)): efficiency(half_width(model, pred, ood, lv)[:, i], err[:, i]) for lv in levels}
          for i, axis in enumerate(AXES)}


def efficiency(h: np.ndarray, err: np.ndarray) -> dict[str, float]:
  """Of an interval with (N,) half-widths `h` on frames with (N,) |errors| `err` (N): its empirical
  coverage, mean width (N), that width as a multiple of the MAE, and, as the yardstick of
  adaptivity, the narrowest constant width that covers the same fraction of these frames
  (`constant_width`, N: twice the largest |error| such a band must hold, a bound that no fixed
  width can beat)."""
  h, err = np.asarray(h, np.float64), np.asarray(err, np.float64)
  mae = float(err.mean())
  inside = int(np.sum(err <= h))
  width = float(np.mean(2 * h))
  return {'coverage': inside / len(err), 'mean_width': width,
          'width_over_mae': width / mae if mae > 0 else float('nan'),
          'constant_width': 2 * float(np.sort(err)[inside - 1]) if inside else 0.0}


# --------------------------------------------------------------------------------------------------
# Out of distribution.


def ood_features(example: Mapping[str, np.ndarray]) -> np.ndarray:
  """(T, D) float64 per-frame geometry of a prepared example (or of one streamed frame's outputs
  stacked as T = 1): shape moments (6), tip angle (deg), and the links reading when present."""
  parts = [moments.shape_moments(np.asarray(example['shape'])).astype(np.float64),
           np.asarray(example['angle'], np.float64).reshape(-1, 1)]
  if 'links' in example:
    parts.append(np.asarray(example['links'], np.float64).reshape(len(parts[1]), -1))
  return np.concatenate(parts, axis=1)


def _ood_model(x: np.ndarray) -> dict[str, np.ndarray]:
  from sklearn import covariance  # pylint: disable=g-import-not-at-top
  x = x[np.isfinite(x).all(1)]  # frames whose tip angle was not read (NaN) stay out of the fit
  scale = x.std(0)
  scale[scale == 0] = 1.0
  lw = covariance.LedoitWolf().fit(x / scale)
  return {'mean': lw.location_ * scale, 'scale': scale, 'precision': lw.precision_}


def fit_ood(train: Sequence[np.ndarray], calibration: Sequence[np.ndarray]) -> dict[str, Any]:
  """The OOD model: mean and shrunk inverse covariance of the training frames' (T_i, D) features,
  and the flag threshold (see module doc).

  The threshold must hold for a new sequence of the same rig, whose frames are not exchangeable with
  the training frames: it is the OOD_QUANTILE quantile of held-out scores, those of every training
  sequence under the model fitted without it and those of the calibration sequences."""
  x = np.concatenate([np.asarray(f, np.float64) for f in train])
  model = _ood_model(x)
  held = [ood_score(model, np.asarray(f, np.float64)) for f in calibration]
  if len(train) >= 3:
    held += held_out_scores(train, [[i] for i in range(len(train))])
  model['threshold'] = float(np.quantile(np.concatenate(held) if held else ood_score(model, x), OOD_QUANTILE))
  return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in model.items()}


def held_out_scores(features: Sequence[np.ndarray], groups: Sequence[Sequence[int]]) -> list[np.ndarray]:
  """Per sequence of `features` ((T_i, D) each) that `groups` holds, in the groups' order: its (T_i,)
  scores under the OOD model of the sequences outside its group, as a new sequence would score."""
  out = []
  for group in groups:
    inside = set(group)
    rest = np.concatenate([np.asarray(f, np.float64) for j, f in enumerate(features) if j not in inside])
    model = _ood_model(rest)
    out += [ood_score(model, np.asarray(features[i], np.float64)) for i in group]
  return out


def ood_score(model: Mapping[str, Any], features: np.ndarray) -> np.ndarray:
  """(T, D) features (NaN where not read) -> (T,) float64 Mahalanobis distance / √D to the training
  frames (~1: typical)."""
  z = (np.asarray(features, np.float64) - np.asarray(model['mean'])) / np.asarray(model['scale'])
  # A feature not read (the tip angle, NaN) sits at the training mean: the score is that of the rest
  # (the stream flags such a frame 'tip_not_found' on its own).
  z = np.where(np.isfinite(z), z, 0.0)
  d2 = np.einsum('td,de,te->t', z, np.asarray(model['precision']), z)
  return np.sqrt(np.maximum(d2, 0.0) / z.shape[1])


# --------------------------------------------------------------------------------------------------
# The run's file.


def save(workdir: str | os.PathLike, calibration: Mapping[str, Any]) -> pathlib.Path:
  path = pathlib.Path(workdir) / FILE
  atomic_write_text(path, to_json(dict(calibration), indent=1) + '\n')
  return path


def load(workdir: str | os.PathLike) -> dict[str, Any] | None:
  """RUN/calibration.json, or None when the run has none yet."""
  path = pathlib.Path(workdir) / FILE
  if not path.is_file():
    return None
  try:
    cal = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise ConfigError(f'{path}: not valid JSON ({e.msg}); run python -m cforce.evaluate --workdir '
                      f'{workdir} to write it again') from None
  if not isinstance(cal, dict) or 'intervals' not in cal:
    raise ConfigError(f'{path}: not a cforce calibration file')
  iv = cal['intervals']
  if iv is not None and (not isinstance(iv, dict) or iv.get('method') not in METHODS
                         or (iv['method'] == 'neighbours' and not isinstance(iv.get('neighbours'), dict))):
    raise ConfigError(f'{path}: its interval model is incomplete or of an unknown kind; run python -m '
                      f'cforce.evaluate --workdir {workdir} to write it again')
  return cal


def summary(m: Mapping[str, Any]) -> str:
  """One or two lines on an evaluation's interval and flags (`cforce.evaluate`'s metrics)."""
  lines = []
  iv = m.get('interval')
  if iv:
    key = str(float(iv['level']))
    c = iv['coverage']
    lines.append(
        f"  {100 * iv['level']:.0f} % interval ({iv['method']}, calibrated on {len(iv['calibration_sequences'])} "
        f"{CALIBRATION_SETS[iv.get('calibration', 'validation')]}): covers " + ', '.join(f"{a.upper()} {100 * c[a][key]['coverage']:.1f} %" for a in AXES) +
        ' of the frames; mean width ' + ', '.join(
            f"{a.upper()} {c[a][key]['mean_width']:.4f} N ({c[a][key]['width_over_mae']:.1f}× MAE; constant band "
            f"with that coverage {c[a][key]['constant_width']:.4f} N)" for a in AXES) +
        (' — in sample: the validation split is what it was calibrated on' if iv.get('in_sample') else ''))
    if iv.get('calibration', 'validation') == 'validation' and not iv.get('in_sample'):
      # The validation sequences also chose the checkpoint, so their errors run small (README).
      lines.append('  WARNING: calibrated on the validation sequences that chose the checkpoint, the interval '
                   'tends to cover less than its level; interval.calibration=crossfit calibrates on every '
                   'training sequence')
  if 'ood' in m:
    lines.append(f"  out of distribution: {100 * m['ood']['flagged_fraction']:.1f} % of the frames above the "
                 f"threshold {m['ood']['threshold']:.2f}")
  return '\n'.join(lines)
