"""The two predictors every network is measured against, fitted on the training split only.

A network that does not beat both has not learned to estimate force:

  median  the training split's median force per axis, at every frame: what a network that ignores
          its inputs converges to under an MAE loss.
  ridge   a linear model on causal geometric features of the same inputs the networks get (the
          tip angle and the moments of the extracted shape), with their causal history
          (`cforce.preprocess.history`: each value, its differences to the previous 1–3 frames, to
          its running maximum and minimum, and to the sequence's first frame). Fitted by scikit-learn's
          `Ridge` after standardisation, the regularisation strength chosen by sequence-grouped
          cross-validation on the training sequences (frames of one sequence never sit on both
          sides of a fold).

Per-frame geometric features (`geometric_features`): the shape image's area, centroid and second
central moments (`cforce.preprocess.moments`) and the tip angle in radians.

Where the prepared sequences hold the 'links' stage's reading (`cforce.preprocess.links`: the joints'
bending read off the tube's edges, and the tissue angle), a third predictor shows what that reading
alone is worth to a linear model, so the networks that read it are measured against it too:

  ridge_links  the ridge model on the geometric features followed by the links reading.

On simulated recordings, whose truth.npz holds the catheter's true configuration, two references
bound what any estimator can reach from the video:

  oracle       the same ridge model (history, standardisation, grouped CV) on the *true*
               configuration instead of the image geometry. It is what a perfect reading of the
               catheter's shape gets with a linear model. Two kinds, by what the world records:
               'configuration' where every sequence has the pseudo-rigid-body model's coordinates
               (truth `q`: the three joint angles and the slide; cforce.data.sim) and the tissue
               angle; 'centerline' for any world with a true centerline (truth `centerline_mm`, the
               Cosserat rod of cforce.data.rod, or the joint chain `joints_px` of cforce.data.sim):
               the tangent angles at fixed arc-length stations from the tip
               (`CENTERLINE_STATIONS_MM`) relative to the base's direction, the base's and the tip's
               attitudes to the tissue, the tip's position relative to the centerline's first point
               in the tissue's frame, and the tissue angle (`centerline_features`). A run trained on one world and tested on another gets the
               centerline kind, the one both have.
  noise floor  the noise-free force at the frame times (truth `force_true`) taken as the
               prediction: its MAE against the logged label is the sensor's noise and offset, which
               no estimator can go below.
A recording without that ground truth (a real rig) has neither, and evaluations then omit them.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from cforce.preprocess import history, moments

GEOMETRIC_FEATURES = ('area', 'cx', 'cy', 'mu20', 'mu11', 'mu02', 'angle')
ALPHAS = tuple(float(a) for a in np.logspace(-3, 3, 13))


def geometric_features(shape: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
  """(T, 7) float64 per-frame geometry of one sequence: the shape moments of
  `cforce.preprocess.moments.shape_moments` ((T, S, S, 3) uint8 images) and the tip angle
  (`angle_deg` (T,) degrees) in rad."""
  angle = np.deg2rad(np.asarray(angle_deg, np.float64))
  return np.concatenate([moments.shape_moments(shape).astype(np.float64), angle[:, None]], axis=1)


def sequence_design(example: Mapping[str, np.ndarray], links: bool = False, angle_fill_deg: float = 0.0) -> np.ndarray:
  """The ridge model's (T, 49) design matrix of one prepared sequence (keys 'shape', 'angle'); with
  `links` the links reading (key 'links', (T, L)) follows the geometric features, (T, 7 (7 + L)).
  A tip angle that was not read (NaN) enters as `angle_fill_deg` (the training frames' mean), as it
  enters the networks."""
  angle = np.asarray(example['angle'], np.float64)
  x = geometric_features(example['shape'], np.where(np.isfinite(angle), angle, angle_fill_deg))
  if links:
    x = np.concatenate([x, np.asarray(example['links'], np.float64)], axis=1)
  return history.causal_history(x)


TRUTH_KEYS = ('q', 'force_true')
# Arc lengths from the distal end (mm) where the centerline oracle reads the tangent: 0 is the tip's
# attitude; 28 mm spans the deflectable section of both simulated worlds' catheters (30 mm in
# cforce.data.sim, 25-40 mm in cforce.data.rod), beyond which the shaft is straight.
CENTERLINE_STATIONS_MM = tuple(float(s) for s in range(0, 29, 4))
ORACLE_KINDS = ('configuration', 'centerline')


def fit_ridge(designs: Sequence[np.ndarray], targets: Sequence[np.ndarray], alphas: Sequence[float] = ALPHAS):
  """Standardised ridge regression, its strength chosen among `alphas` by sequence-grouped CV (module
  doc)."""
  # Imported here: scikit-learn loads in ~1 s, and only evaluation needs it.
  from sklearn.linear_model import Ridge  # pylint: disable=g-import-not-at-top
  from sklearn.model_selection import GridSearchCV, GroupKFold  # pylint: disable=g-import-not-at-top
  from sklearn.pipeline import make_pipeline  # pylint: disable=g-import-not-at-top
  from sklearn.preprocessing import StandardScaler  # pylint: disable=g-import-not-at-top

  x, y = np.concatenate(designs), np.concatenate([np.asarray(t, np.float64) for t in targets])
  groups = np.concatenate([np.full(len(t), i) for i, t in enumerate(targets)])
  pipe = make_pipeline(StandardScaler(), Ridge())
  folds = min(5, len(targets))
  if folds < 2:
    return pipe.set_params(ridge__alpha=1.0).fit(x, y)
  search = GridSearchCV(pipe, {'ridge__alpha': list(alphas)}, cv=GroupKFold(folds), scoring='neg_mean_absolute_error')
  search.fit(x, y, groups=groups)
  return search.best_estimator_


def cross_validated_mae(designs: Sequence[np.ndarray], targets: Sequence[np.ndarray], folds: int) -> float:
  """Mean test MAE (N) of `fit_ridge` over sequence-grouped folds (sequence i in fold i mod `folds`):
  how much of the force a linear model finds in a per-sequence design, for the probing tools."""
  fold_of = np.arange(len(designs)) % folds
  maes = []
  for f in range(folds):
    train = [i for i in range(len(designs)) if fold_of[i] != f]
    test = [i for i in range(len(designs)) if fold_of[i] == f]
    ridge = fit_ridge([designs[i] for i in train], [targets[i] for i in train])
    err = np.concatenate([ridge.predict(designs[i]) - np.asarray(targets[i], np.float64) for i in test])
    maes.append(float(np.abs(err).mean()))
  return float(np.mean(maes))


def configuration_design(truth: Mapping[str, np.ndarray], tissue_angle_deg: float) -> np.ndarray:
  """The configuration oracle's (T, 35) design matrix: the causal history of the true configuration q
  (T, 4) (θ1..θ3 rad, slide mm) and the tissue angle (rad)."""
  q = np.asarray(truth['q'], np.float64)
  tissue = np.full((len(q), 1), np.deg2rad(float(tissue_angle_deg)))
  return history.causal_history(np.concatenate([q, tissue], axis=1))


def _at_arc(points: np.ndarray, arc: np.ndarray, s: np.ndarray) -> np.ndarray:
  """(T, J, 2) positions at arc lengths s (J,) along (T, K, 2) polylines whose cumulative arc
  lengths are `arc` (T, K); clamped to the polyline's ends."""
  out = np.empty((points.shape[0], len(s), 2))
  for t in range(points.shape[0]):  # np.interp is 1-D; T is a few hundred at most
    for a in range(2):
      out[t, :, a] = np.interp(s, arc[t], points[t, :, a])
  return out


def _wrap(a: np.ndarray) -> np.ndarray:
  return (a + np.pi) % (2 * np.pi) - np.pi


def centerline_features(centerline_mm: np.ndarray, tissue_angle_deg: float,
                        stations_mm: Sequence[float] = CENTERLINE_STATIONS_MM, half_mm: float = 1.0) -> np.ndarray:
  """(T, S + 7) float64 per-frame description of a true centerline (module doc, 'centerline' oracle).

  Angles are taken where they are continuous: each station's tangent relative to the base's
  direction (a bend, under half a turn), the base's and the tip's attitudes to the tissue line as
  cosine and sine (a catheter that comes in along the tissue points near ±180° from it).

  Args:
    centerline_mm: (T, K, 2) points from the base (or the sheath exit) to the distal tip, mm, x right,
      y up (the image's axes with y flipped).
    tissue_angle_deg: the tissue line's orientation in the same frame.
    stations_mm: arc lengths from the tip where the tangent is read.
    half_mm: the tangent at s is the chord from s + half_mm to s − half_mm (one-sided at the tip).

  Returns:
    Per frame: the S bends (rad, CCW, station tangent minus base direction, unwrapped over time), cos
    and sin of the base's and of the tip's attitude to the tissue line, the tip's position relative to
    the first point (along and normal to the tissue line, mm) and the tissue angle (rad).
  """
  c = np.asarray(centerline_mm, np.float64)[:, ::-1]  # tip first
  seg = np.linalg.norm(np.diff(c, axis=1), axis=-1)
  arc = np.concatenate([np.zeros((len(c), 1)), np.cumsum(seg, axis=1)], axis=1)
  s = np.asarray(stations_mm, np.float64)
  d = _at_arc(c, arc, np.maximum(s - half_mm, 0.0)) - _at_arc(c, arc, s + half_mm)
  tangent = np.arctan2(d[..., 1], d[..., 0])
  base_d = c[:, -2] - c[:, -1]
  base = np.arctan2(base_d[:, 1], base_d[:, 0])
  bends = np.unwrap(_wrap(tangent - base[:, None]), axis=0)
  phi = np.deg2rad(float(tissue_angle_deg))
  rel = c[:, 0] - c[:, -1]
  t_hat, n_hat = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
  attitudes = [f(a - phi) for a in (base, tangent[:, 0]) for f in (np.cos, np.sin)]
  return np.concatenate([bends, np.stack(attitudes + [rel @ t_hat, rel @ n_hat], axis=1),
                         np.full((len(c), 1), phi)], axis=1)


def centerline_from_joints(joints_px: np.ndarray, mm_per_px: float) -> np.ndarray:
  """(T, 6, 2) joint chain in image px (x right, y down; cforce.data.sim truth `joints_px`) -> (T, 6, 2)
  mm with y up: the pseudo-rigid-body catheter's centerline is the polyline of its joints."""
  j = np.asarray(joints_px, np.float64) * float(mm_per_px)
  return np.stack([j[..., 0], -j[..., 1]], axis=-1)


def oracle_kind(truths: Sequence[Mapping[str, np.ndarray]]) -> str | None:
  """The oracle every one of `truths` supports (ORACLE_KINDS, in that order of preference), or None."""
  for kind, key in zip(ORACLE_KINDS, ('q', 'centerline_mm')):
    if truths and all(key in t for t in truths):
      return kind
  return None


def oracle_design(kind: str, truth: Mapping[str, np.ndarray], tissue_angle_deg: float) -> np.ndarray:
  """The design matrix of the `kind` oracle for one sequence."""
  if kind == 'configuration':
    return configuration_design(truth, tissue_angle_deg)
  if kind == 'centerline':
    return history.causal_history(centerline_features(truth['centerline_mm'], tissue_angle_deg))
  raise ValueError(f'unknown oracle kind {kind!r}; choose from {ORACLE_KINDS}')


class Oracle:
  """The true-configuration ridge model of one training split (module doc): `Oracle.fit(examples,
  truths, kind)`, then `predict(example, truth)`."""

  def __init__(self, ridge, kind: str = 'configuration'):
    self.ridge = ridge
    self.kind = kind

  @classmethod
  def fit(cls, examples: Sequence[Mapping[str, np.ndarray]], truths: Sequence[Mapping[str, np.ndarray]],
          kind: str = 'configuration') -> 'Oracle':
    if not examples:
      raise ValueError('no training sequences to fit the oracle on')
    return cls(fit_ridge([oracle_design(kind, t, e['tissue_angle_deg']) for e, t in zip(examples, truths)],
                         [e['force'] for e in examples]), kind)

  def predict(self, example: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray]) -> np.ndarray:
    """(T, 2) float64 force, N."""
    return self.ridge.predict(oracle_design(self.kind, truth, example['tissue_angle_deg']))


class Baselines:
  """The median and ridge baselines of one training split (see module doc).

  Build with `Baselines.fit(train_examples)`; `predict(example)` gives both predictions of a sequence.
  """

  def __init__(self, median: np.ndarray, ridge, ridge_links=None, angle_fill_deg: float = 0.0):
    self.median = median
    self.ridge = ridge
    self.ridge_links = ridge_links
    self.angle_fill_deg = angle_fill_deg

  @classmethod
  def fit(cls, examples: Sequence[Mapping[str, np.ndarray]]) -> 'Baselines':
    """Fits both baselines on `examples` (the training sequences: 'shape', 'angle', 'force')."""
    if not examples:
      raise ValueError('no training sequences to fit the baselines on')
    median = np.median(np.concatenate([np.asarray(e['force'], np.float64) for e in examples]), axis=0)
    targets = [e['force'] for e in examples]
    angles = np.concatenate([np.asarray(e['angle'], np.float64) for e in examples])
    fill = float(np.mean(angles[np.isfinite(angles)])) if np.isfinite(angles).any() else 0.0
    ridge_links = None
    if all('links' in e for e in examples):
      ridge_links = fit_ridge([sequence_design(e, links=True, angle_fill_deg=fill) for e in examples], targets)
    return cls(median, fit_ridge([sequence_design(e, angle_fill_deg=fill) for e in examples], targets), ridge_links,
               fill)

  def predict(self, example: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """{'median': (T, 2), 'ridge': (T, 2)[, 'ridge_links': (T, 2)]} float64 force, N, of one sequence."""
    t = len(example['force']) if 'force' in example else len(example['angle'])
    out = {'median': np.broadcast_to(self.median, (t, 2)).copy(),
           'ridge': self.ridge.predict(sequence_design(example, angle_fill_deg=self.angle_fill_deg))}
    if self.ridge_links is not None and 'links' in example:
      out['ridge_links'] = self.ridge_links.predict(sequence_design(example, links=True,
                                                                   angle_fill_deg=self.angle_fill_deg))
    return out

  @property
  def ridge_alpha(self) -> float:
    return float(self.ridge.named_steps['ridge'].alpha)


def summary(m: dict) -> str:
  """Two lines of an evaluation's metrics (`cforce.evaluate`): the baselines' MAE on the same frames and
  the network's MAE as a multiple of each."""
  b, r = m['baselines'], m['ratio']
  refs = ''
  links = ''
  if 'ridge_links' in b:
    links = (f'\n  with the links reading (cforce.preprocess.links): ridge MAE {b["ridge_links"]["mae"]:.4f} N; '
             f'network / that ridge {r["ridge_links"]:.2f}×')
  if 'oracle' in b:
    refs = (f'\n  references (simulator ground truth): true-{m.get("oracle_kind", "configuration")} oracle MAE '
            f'{b["oracle"]["mae"]:.4f} N, '
            f'sensor noise floor {b["noise_floor"]["mae"]:.4f} N; network / oracle {r["oracle"]:.2f}×, '
            f'network / floor {r["noise_floor"]:.2f}×')
  if r['median'] >= 1:
    verdict = 'does NOT beat the median baseline: it has not learned to estimate force'
  elif r['ridge'] < 0.95:
    verdict = 'beats both baselines'
  elif r['ridge'] <= 1.05:
    verdict = 'beats the median, on a par with the ridge baseline'
  else:
    verdict = 'beats the median but not the ridge baseline'
  return (f'  baselines on the same frames (fitted on the training split): median MAE {b["median"]["mae"]:.4f} N, '
          f'ridge MAE {b["ridge"]["mae"]:.4f} N\n'
          f'  network / median {r["median"]:.2f}×, network / ridge {r["ridge"]:.2f}× — {verdict}{links}{refs}')
