"""How far can a per-frame interval adapt? The run's interval against constant bands, and against
scales that know what no estimator can (the simulator's truth).

  python tools/probe_interval.py --runs runs/check/seed117 runs/check/seed118 [--level 0.9] [--out docs]

Reads `tools/check_learning.py`'s fold runs (RUN/fold<k>/, each calibrated by
interval.calibration=crossfit and evaluated: RUN/fold<k>/crossfit/, RUN/fold<k>/eval/predictions.csv)
and, per seed and axis, refits the interval on each fold's calibration sequences with one scale at a
time, the weights and the split-conformal multiplier as `cforce.calibration` fits them (every row
but the second at the shipped interval.scale_fraction):

  constant            a fixed-width band;
  scaled, fit alone   the linear design, (1, |ŷ_x|, |ŷ_z|, d) (`cforce.calibration.scale_design`),
                      its least-squares weights as they are (interval.scale_fraction=1);
  scaled              the same taken half-way to the constant scale (scale_fraction 0.5);
  neighbours          the shipped design: (1, the mean |error| of the calibration frames whose
                      estimates lie nearest the frame's, `cforce.calibration.neighbour_error`; a
                      calibration frame's own sequence left out), half-way to the constant scale;
  sequence rms        (1, the sequence's own RMS error): a scale that knows, for every frame, how wrong
                      the estimate is over its whole sequence; truth, not causal;
  omniscient          (1, boosted trees on what the simulator knows per frame: the true and the
                      measured force, the joint configuration, contact, the frame's index, the
                      sequence's friction, tissue angle, stroke, camera scale and stage travel, its
                      largest |force| and its length, and the estimate), fitted on the calibration
                      sequences' |error| (their own column out of fold, 4 groups of sequences).

It prints, over the seed's test frames pooled, the coverage, the mean width / that of the constant
band fitted on the same calibration sequences covering as many of them (`probe`; 1.00 for the
constant band itself, up to the grid), and the mean width / the narrowest constant band of that
coverage (`cforce.calibration.efficiency`, the yardstick `cforce.evaluate` reports). The two truth
rows bound what any scale computed from the video could give.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cforce import calibration  # noqa: E402
from cforce import checkpoint as ckpt_lib  # noqa: E402
from cforce import evaluation  # noqa: E402
from cforce import experiment  # noqa: E402
from cforce import report  # noqa: E402
from cforce.errors import ConfigError, cli_main  # noqa: E402
from cforce.io import atomic_write_text, to_json  # noqa: E402

SCALES = ('constant', 'scaled, fit alone', 'scaled', 'neighbours', 'sequence rms', 'omniscient')
META = ('friction_static', 'friction_kinetic', 'tissue_angle_deg', 'amplitude_mm', 'mm_per_px', 'stage_held_mm')
INNER_FOLDS = 4


def _test_sequences(run: pathlib.Path) -> list[dict]:
  path = run / 'eval' / 'predictions.csv'
  if not path.is_file():
    raise ConfigError(f'{path}: missing (python -m cforce.evaluate --workdir {run})')
  rows: dict[str, list] = {}
  with path.open() as f:
    for r in csv.DictReader(f):
      rows.setdefault(r['sequence'], []).append(r)
  col = lambda rr, a, b: np.array([[float(r[a]), float(r[b])] for r in rr])
  return [{'name': n, 'pred': col(rr, 'fx_pred', 'fz_pred'), 'y': col(rr, 'fx', 'fz'),
           'ood': np.array([float(r['ood']) for r in rr])} for n, rr in rows.items()]


def _truth(raw: pathlib.Path, s: dict) -> np.ndarray:
  """(T, F) what the simulator knows of each frame of sequence `s` (module doc)."""
  try:
    z = np.load(raw / s['name'] / 'truth.npz')
    meta = json.loads((raw / s['name'] / 'meta.json').read_text())
    t = len(s['y'])
    return np.concatenate([
        np.abs(s['y']), z['force_true'], z['q'], z['contact'].reshape(t, 1).astype(np.float64),
        np.arange(t, dtype=np.float64).reshape(t, 1), np.tile([float(meta[k]) for k in META], (t, 1)),
        np.tile(np.abs(s['y']).max(0), (t, 1)), np.full((t, 1), float(t)), np.abs(s['pred'])], axis=1)
  except (OSError, KeyError) as e:
    raise ConfigError(f'{raw / s["name"]}: no simulator truth to probe with ({e})') from None


def load_fold(run: pathlib.Path) -> dict:
  """One fold run's calibration and test sequences, each {'name', 'pred', 'y', 'ood', 'truth'}."""
  config = ckpt_lib.load_config(run)
  if config.interval.calibration != 'crossfit':
    raise ConfigError(f'{run}: calibrated on {config.interval.calibration}; this probe reads crossfit runs')
  data = experiment.load_data(config)
  if len(data.split.train) < 2 or config.interval.method == 'off':
    raise ConfigError(f'{run}: no crossfit calibration to probe (fewer than 2 training sequences, or '
                      'interval.method is off)')
  cal = evaluation.calibration_set(run, data, config, None, None)
  raw = pathlib.Path(data.info.get('raw_dir') or config.data.raw_dir)
  cal_seqs = [{'name': str(data.examples[i]['name']), 'pred': np.asarray(p, np.float64),
               'y': np.asarray(data.examples[i]['force'], np.float64), 'ood': np.asarray(d, np.float64)}
              for i, p, d in zip(cal.indices, cal.preds, cal.oods)]
  test = _test_sequences(run)
  for s in cal_seqs + test:
    s['truth'] = _truth(raw, s)
  return {'cal': cal_seqs, 'test': test}


def _omniscient(cal: list[dict], test: list[dict], axis: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
  from sklearn.ensemble import HistGradientBoostingRegressor  # pylint: disable=g-import-not-at-top
  make = lambda: HistGradientBoostingRegressor(max_iter=150, learning_rate=0.05, max_leaf_nodes=15,
                                               min_samples_leaf=20, random_state=0)
  err = [np.abs(s['pred'] - s['y'])[:, axis] for s in cal]
  cal_col = [None] * len(cal)
  for k in range(INNER_FOLDS):
    fit = [i for i in range(len(cal)) if i % INNER_FOLDS != k]
    g = make().fit(np.concatenate([cal[i]['truth'] for i in fit]), np.concatenate([err[i] for i in fit]))
    for i in range(k, len(cal), INNER_FOLDS):
      cal_col[i] = np.maximum(g.predict(cal[i]['truth']), 0.0)
  g = make().fit(np.concatenate([s['truth'] for s in cal]), np.concatenate(err))
  return cal_col, [np.maximum(g.predict(s['truth']), 0.0) for s in test]


def designs(fold: dict, scale: str, axis: int) -> tuple[np.ndarray, np.ndarray]:
  """(calibration design, test design) of `scale` on one axis, frames stacked."""
  def stack(seqs, cols):
    return np.concatenate([np.concatenate([np.ones((len(s['y']), 1)), c.reshape(len(s['y']), -1)], 1)
                           for s, c in zip(seqs, cols)])
  if scale == 'constant':
    cols = lambda seqs: [np.zeros((len(s['y']), 0)) for s in seqs]
    return stack(fold['cal'], cols(fold['cal'])), stack(fold['test'], cols(fold['test']))
  if scale.startswith('scaled'):
    d = lambda seqs: np.concatenate([calibration.scale_design(s['pred'], s['ood']) for s in seqs])
    return d(fold['cal']), d(fold['test'])
  if scale == 'neighbours':
    pred = np.concatenate([s['pred'] for s in fold['cal']])
    groups = np.concatenate([np.full(len(s['pred']), i) for i, s in enumerate(fold['cal'])])
    table = calibration.neighbour_table(pred, np.abs(pred - np.concatenate([s['y'] for s in fold['cal']])))
    cal_col = calibration.neighbour_error(table, pred, exclude=groups, groups=groups)[:, axis]
    test_col = [calibration.neighbour_error(table, s['pred'])[:, axis] for s in fold['test']]
    return np.stack([np.ones(len(pred)), cal_col], 1), stack(fold['test'], test_col)
  if scale == 'sequence rms':
    rms = lambda seqs: [np.full(len(s['y']), np.sqrt(np.mean((s['pred'] - s['y'])[:, axis] ** 2))) for s in seqs]
    return stack(fold['cal'], rms(fold['cal'])), stack(fold['test'], rms(fold['test']))
  cal_col, test_col = _omniscient(fold['cal'], fold['test'], axis)
  return stack(fold['cal'], cal_col), stack(fold['test'], test_col)


LEVEL_GRID = np.linspace(0.5, 0.999, 500)  # the constant bands' nominal levels the yardstick runs over


def probe(folds: list[dict], level: float) -> dict[str, dict[str, dict[str, float]]]:
  """{scale: {axis: {'coverage', 'fitted', 'narrowest'}}} over one seed's folds, their test frames
  pooled: the interval's coverage, and its mean width over (fitted) that of the constant band
  fitted on each fold's own calibration sequences, at the nominal level (one for all folds, linear
  between the grid's) at which it covers as many of the pooled frames, and over (narrowest) the
  narrowest constant band of that coverage on them (`cforce.calibration.efficiency`)."""
  out: dict = {}
  for a, axis in enumerate(calibration.AXES):
    errs = [(np.concatenate([np.abs(s['pred'] - s['y'])[:, a] for s in fold['cal']]),
             np.concatenate([np.abs(s['pred'] - s['y'])[:, a] for s in fold['test']])) for fold in folds]
    # The constant bands of every nominal level: pooled coverage and mean width, per level.
    bands = [np.array([calibration.conformal_quantile(ec, lv) for lv in LEVEL_GRID]) for ec, _ in errs]
    covered = sum(np.sum(et[None, :] <= q[:, None], axis=1) for q, (_, et) in zip(bands, errs))
    frames = sum(len(et) for _, et in errs)
    widths = sum(2 * q * len(et) for q, (_, et) in zip(bands, errs)) / frames
    for scale in SCALES:
      h = []
      for fold, (ec, et) in zip(folds, errs):
        dc, dt = designs(fold, scale, a)
        fraction = 1.0 if scale == 'scaled, fit alone' else calibration.SCALE_FRACTION
        w, floor, q = calibration.fit_scale(dc, ec, (level,), fraction)
        h.append(q[str(float(level))] * np.maximum(dt @ w, floor))
      e = calibration.efficiency(np.concatenate(h), np.concatenate([et for _, et in errs]))
      out.setdefault(scale, {})[axis] = {'coverage': e['coverage'],
                                         'fitted': e['mean_width'] / float(np.interp(e['coverage'], covered / frames, widths)),
                                         'narrowest': e['mean_width'] / e['constant_width']}
  return out


LABELS = {'constant': 'constant',  # \| keeps the table whole
          'scaled, fit alone': r'(1, \|ŷ_x\|, \|ŷ_z\|, d), least-squares weights as they are',
          'scaled': r'(1, \|ŷ_x\|, \|ŷ_z\|, d), half-way to constant',
          'neighbours': r"shipped: (1, the nearest calibration estimates' mean \|error\|), half-way to constant",
          'sequence rms': "truth: the sequence's own RMS error",
          'omniscient': 'truth: boosted trees on all the simulator knows of the frame'}


def section(results: dict, level: float, command: str) -> str:
  """The markdown section of docs/results.md: one row per scale, per seed and their mean."""
  seeds = list(results)
  head = ('| scale | ' + ' | '.join(f'{s} X | {s} Z' for s in seeds) + ' | mean X | mean Z | '
          'mean / narrowest X | Z | coverage X | Z |')
  rows = [head, '|---|' + '---|' * (2 * len(seeds) + 6)]
  for scale in SCALES:
    per = [results[s][scale] for s in seeds]
    mean = lambda a, k: float(np.mean([m[a][k] for m in per]))
    rows.append(f'| {LABELS[scale]} | ' + ' | '.join(f"{m[a]['fitted']:.3f}" for m in per for a in calibration.AXES)
                + ' | ' + ' | '.join(f'{mean(a, "fitted"):.3f}' for a in calibration.AXES)
                + ' | ' + ' | '.join(f'{mean(a, "narrowest"):.3f}' for a in calibration.AXES)
                + ' | ' + ' | '.join(f'{100 * mean(a, "coverage"):.1f} %' for a in calibration.AXES) + ' |')
  return '\n'.join([
      f'## How far the interval can adapt ({100 * level:.0f} %)', '',
      "Each fold's interval refitted on its calibration sequences (out-of-fold estimates of the training "
      'sequences) with one scale at a time, then measured over the seed\'s test frames pooled: its mean width '
      'divided by that of the constant band fitted on the same sequences that covers as many of them '
      '(under 1: it adapts), the same over the narrowest constant band of that coverage, and its '
      'coverage. The two truth rows are not estimators: they bound what a scale read off the video '
      'could give.', '', *rows, '', f'Command: `{command}`', ''])


@cli_main
def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--runs', nargs='+', required=True, help="check_learning's per-seed folders (…/seed<S>)")
  p.add_argument('--level', type=float, default=0.9)
  p.add_argument('--out', default='', help="write DIR/interval_probe.json and DIR/results.md's section")
  args = p.parse_args(sys.argv[1:] if argv is None else argv)
  results = {}
  for r in args.runs:
    runs = sorted(d for d in pathlib.Path(r).glob('fold*') if d.is_dir())
    if not runs:
      raise ConfigError(f'{r}: no fold<k>/ runs (tools/check_learning.py writes them)')
    results[pathlib.Path(r).name] = probe([load_fold(d) for d in runs], args.level)
    print(f'{r}: {len(runs)} folds', file=sys.stderr, flush=True)
  print(f'{100 * args.level:.0f} % interval; per seed ({", ".join(results)}) and their mean: coverage X Z, '
        'width / fitted constant X Z, width / narrowest constant X Z')
  for scale in SCALES:
    per_seed = [res[scale] for res in results.values()]
    mean = {a: {k: float(np.mean([m[a][k] for m in per_seed])) for k in per_seed[0][a]} for a in calibration.AXES}
    cells = [' '.join([f"{100 * m[a]['coverage']:.1f}" for a in calibration.AXES] +
                      [f"{m[a][k]:.3f}" for k in ('fitted', 'narrowest') for a in calibration.AXES])
             for m in per_seed + [mean]]
    print(f'{scale:18s} | ' + ' | '.join(cells[:-1]) + ' | mean ' + cells[-1])
  if args.out:
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / 'interval_probe.json', to_json(results, indent=2) + '\n')
    command = 'python tools/probe_interval.py --runs ' + ' '.join(f'RUNS/{s}' for s in results) + \
        (f' --level {args.level}' if args.level != 0.9 else '')
    report.write_section(out / 'results.md', report.INTERVAL_PROBE_BEGIN, report.INTERVAL_PROBE_END,
                         section(results, args.level, command))
  return 0


if __name__ == '__main__':
  sys.exit(main())
