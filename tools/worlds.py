"""Does a result hold in a world cforce was not built on? The worlds section of docs/results.md.

  python tools/worlds.py --seeds 131,132 --work runs/worlds --out docs [--folds 4] [--shots 2,4,8]
      [--num_test 8] [--config experiments/demo.py] [--config.FIELD=VALUE ...]

cforce has two simulated worlds (cforce.data.worlds): 'prb', the pseudo-rigid-body catheter and
cforce's own renderer that every reading and network was developed on, and 'rod', a Cosserat rod on
PyElastica filmed by Mitsuba 3. For each world W and seed S (each step is skipped when its result is
already in WORK, so the command resumes):

  1. from scratch: the demo network in k-fold CV on W's dataset at S (tools/check_learning.py's
     run_seed: every sequence tested once), beside the median and ridge baselines, the world's
     oracle (the true configuration on 'prb', the true centerline on 'rod'; cforce.baselines) and the
     noise floor;
  2. across worlds, at the first seed: CV fold 0's network of W (trained on 3/4 of W's sequences)
     tested on the last --num_test recordings of the other world's dataset (`cforce.evaluate
     --data`: the baselines and the centerline oracle fitted on W's training sequences);
  3. adapted, at the first seed: that network fine-tuned on K = --shots recordings of the other
     world (the first K of its dataset; `train.init_from`, the linear path refitted), the demo
     trained from scratch on the same K, both tested on those --num_test recordings, beside the
     median, ridge and centerline oracle fitted on the K;
  4. the readings: on every recording of W's dataset at S, the share of frames whose tip angle is
     not found or off the truth by more than 5°, its median error, and the share of frames where the
     links reading finds its stretches of tube.

WORK/worlds.json collects everything; OUT/worlds.json and the section of OUT/results.md between its
markers (report.WORLDS_BEGIN / END; the rest of the page is left as it is).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'tools'))

from cforce import report  # noqa: E402
from cforce.errors import ConfigError, cli_main  # noqa: E402
from cforce.io import atomic_write_text, to_json  # noqa: E402

WORLDS = ('prb', 'rod')
NAMES = {'prb': 'pseudo-rigid-body (cforce.data.sim)', 'rod': 'Cosserat rod (cforce.data.rod)'}
COLUMNS = ('mae', 'median', 'ridge', 'oracle', 'noise_floor')


def _other(world: str) -> str:
  return WORLDS[1 - WORLDS.index(world)]


def _config(args, world: str, **overrides):
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  c = experiment.config_from_file(args.config, args.overrides)
  c.data.sim_world = world
  c.update_from_flattened_dict(overrides)
  return c


def _cv(args, world: str, seed: int) -> dict:
  """check_learning.run_seed's result; a CV whose every fold is in its cv.json is read as it is (the
  section records what was measured, even by an earlier cforce; rerun in an empty WORK to remeasure)."""
  import check_learning  # pylint: disable=g-import-not-at-top
  done = pathlib.Path(args.work) / f'cv-{world}' / f'seed{seed}' / 'cv.json'
  if done.is_file():
    rows = json.loads(done.read_text()).get('folds', [])
    if len(rows) == args.folds:
      keys = [k for k in rows[0] if k not in ('fold', 'wall_s', 'evaluation') and all(k in r for r in rows)]
      return {'seed': seed, 'world': world, 'folds': rows, 'mean': {k: float(np.mean([r[k] for r in rows])) for k in keys}}
  ns = argparse.Namespace(config=args.config, num_sequences=args.sequences[world], folds=args.folds,
                          workdir=str(pathlib.Path(args.work) / f'cv-{world}'), data_root=str(pathlib.Path(args.work) / 'data'))
  return check_learning.run_seed(ns, [*args.overrides, f'--config.data.sim_world={world}'], seed)


def _raw_of(args, world: str, seed: int) -> pathlib.Path:
  """The recordings folder of W's CV dataset at S (as check_learning names it)."""
  cfg = _config(args, world)
  n = args.sequences[world] or cfg.data.sim_num_sequences or 'default'
  suffix = f'-{world}' if world != 'prb' else ''
  return pathlib.Path(args.work) / 'data' / 'raw' / f'check-{cfg.data.sim_preset}-seed{seed}-n{n}{suffix}'


def _subset(raw: pathlib.Path, name: str, paths) -> pathlib.Path:
  """A folder of symbolic links to `paths` beside `raw`."""
  out = raw.parent / f'{raw.name}-{name}'
  out.mkdir(parents=True, exist_ok=True)
  for p in paths:
    link = out / p.name
    if not link.exists():
      link.symlink_to(p.absolute(), target_is_directory=True)
  return out


def _row(metrics: dict) -> dict:
  row = {'mae': metrics['mae']}
  row.update({b: v['mae'] for b, v in metrics['baselines'].items()})
  if 'oracle_kind' in metrics:
    row['oracle_kind'] = metrics['oracle_kind']
  return row


def _evaluate(run: pathlib.Path, data: pathlib.Path) -> dict:
  from cforce import evaluation  # pylint: disable=g-import-not-at-top
  out = run / f'eval-{data.name}'
  if not (out / 'metrics.json').exists():
    evaluation.evaluate(run, on=data, out=out)
  return _row(json.loads((out / 'metrics.json').read_text()))


def _tip_errors(rec, truth, method: str) -> tuple[np.ndarray, object]:
  """|error| (deg, NaN where not found) of one recording's tip angle read as the 'tip_angle' stage
  reads it (`method` 'measured', the default, with the recording's plate and width; or 'paper')."""
  from cforce.preprocess import tip_angle  # pylint: disable=g-import-not-at-top
  kwargs = {'method': method}
  if method == 'measured':
    measured = tip_angle.measure_width_px(rec.frames[0], rec.background)
    kwargs['electrode_width_mm'] = tip_angle.electrode_width(rec.meta, rec.meta['mm_per_px'], measured)[0]
  res = tip_angle.tip_angles(rec.frames, rec.meta['tissue_angle_deg'], rec.meta['mm_per_px'],
                             rec.background if method == 'measured' else None, **kwargs)
  angle = np.asarray(res.angle_deg, np.float64)
  valid = np.asarray(res.valid, bool) & np.isfinite(angle)
  err = np.abs(np.asarray(tip_angle.fold_deg(np.where(valid, angle, 0.0) - truth['tip_angle_deg'])))
  return np.where(valid, err, np.nan), res


def readings(raw: pathlib.Path) -> dict:
  """How often each reading fails on the recordings under `raw`, against their ground truth. For the
  tip angle as cforce reads it ('measured') and as the paper does ('paper'): {'<m>_failed': share of
  frames not found or more than 5° off, '<m>_median_deg' and '<m>_p95_deg' of the error where found,
  '<m>_sequences_failing': recordings failing on more than 5 % of their frames}; and for the links
  reading (cforce.preprocess.links, on the measured tip): 'links_found', the share of frames where it
  finds every stretch, 'links_zero', where it reads exactly zero."""
  from cforce.data import recording  # pylint: disable=g-import-not-at-top
  from cforce.preprocess import links  # pylint: disable=g-import-not-at-top
  errs = {'measured': [], 'paper': []}
  links_ok, links_zero = [], []
  for path in recording.list_recordings(raw):
    rec = recording.load_recording(path)
    truth = recording.read_truth(path, ('tip_angle_deg',))
    for method in errs:
      err, res = _tip_errors(rec, truth, method)
      errs[method].append(err)
      if method != 'measured':
        continue
      for t in range(rec.num_frames):
        ok_tip = bool(np.isfinite(err[t]))
        values, ok = links.read(rec.frames[t], np.asarray(res.centroid_xy[t], np.float64),
                                float(np.nan_to_num(res.axis_deg[t])), ok_tip, rec.meta['tissue_angle_deg'],
                                rec.meta['mm_per_px'])
        links_ok.append(bool(np.all(ok)))
        links_zero.append(bool(np.all(np.asarray(values) == 0)))
  out = {'sequences': len(errs['measured']), 'links_found': float(np.mean(links_ok)),
         'links_zero': float(np.mean(links_zero))}
  for method, per_seq in errs.items():
    e = np.concatenate(per_seq)
    bad = [np.mean(~(x <= 5.0)) for x in per_seq]
    found = e[np.isfinite(e)]
    out.update({f'{method}_failed': float(np.mean(~(e <= 5.0))),
                f'{method}_median_deg': float(np.median(found)) if found.size else float('nan'),
                f'{method}_p95_deg': float(np.percentile(found, 95)) if found.size else float('nan'),
                f'{method}_sequences_failing': int(sum(b > 0.05 for b in bad))})
  return out


def run_world(args, world: str) -> dict:
  work = pathlib.Path(args.work)
  out = {'world': world, 'cv': [], 'readings': {}}
  for seed in args.seeds:
    out['cv'].append(_cv(args, world, seed))
    record = work / f'readings-{world}-{seed}.json'
    if not record.exists():
      atomic_write_text(record, to_json(readings(_raw_of(args, world, seed))) + '\n')
    out['readings'][str(seed)] = json.loads(record.read_text())
  if args.no_transfer:
    return out
  seed = args.seeds[0]
  source = work / f'cv-{world}' / f'seed{seed}' / 'fold0'
  other = _other(world)
  from cforce.data import dataset, recording  # pylint: disable=g-import-not-at-top
  # The recordings the other world's CV could prepare: one whose tip reading finds nothing in any
  # frame is refused by prepare (and named there), and no run can be tested on it.
  raw = _raw_of(args, other, seed)
  cfg = _config(args, other)
  prepared = raw.parent.parent / 'prepared' / f'{raw.name}-s{cfg.data.image_size}'
  usable = set(dataset.dataset_info(prepared)['recordings'])
  pool = [p for p in recording.list_recordings(raw) if p.name in usable]
  out['transfer_pool'] = {'recordings': len(pool), 'of': len(recording.list_recordings(raw))}
  test = _subset(_raw_of(args, other, seed), f'test{args.num_test}', pool[-args.num_test:])
  rows = {'none': _evaluate(source, test)}
  for k in args.shots:
    shots = _subset(_raw_of(args, other, seed), f'shots{k}', pool[:k])
    common = {'data.raw_dir': str(shots), 'data.dir': str(work / 'data' / 'prepared' / f'{other}-{seed}-shots{k}'),
              'data.paper_test_each': 0, 'data.val_fraction': 0.01, 'train.evaluate': False,
              'interval.method': 'off'}
    ft = work / f'finetune-{world}-to-{other}-k{k}'
    _train_only(_config(args, other, **common, **{
        'train.init_from': str(source), 'train.steps': args.finetune_steps, 'optim.learning_rate': args.finetune_lr,
        'optim.warmup_steps': 10, 'train.init_linear': 'refit'}), ft)
    sc = work / f'scratch-{other}-{seed}-k{k}'
    _train_only(_config(args, other, **common), sc)
    rows[f'finetune_k{k}'] = _evaluate(ft, test)
    rows[f'scratch_k{k}'] = _evaluate(sc, test)
    print(f'{world} -> {other} k={k}: fine-tuned {rows[f"finetune_k{k}"]["mae"]:.4f}, scratch '
          f'{rows[f"scratch_k{k}"]["mae"]:.4f}, unadapted {rows["none"]["mae"]:.4f}', flush=True)
  out['transfer'] = {'to': other, 'seed': seed, 'rows': rows}
  return out


def _train_only(config, workdir: pathlib.Path) -> None:
  from cforce import training  # pylint: disable=g-import-not-at-top
  if not (workdir / 'done.json').exists():
    training.train_and_evaluate(config, workdir)
    atomic_write_text(workdir / 'done.json', '{}\n')


def _cells(row: dict) -> list[str]:
  cells = [f'{row[c]:.4f}' if c in row else '–' for c in COLUMNS]
  cells += [f'{row["mae"] / row[b]:.2f}×' if b in row else '–' for b in ('median', 'ridge', 'oracle')]
  return cells


def section(args, results: list[dict]) -> str:
  head = '| {} | network | median | ridge | oracle | noise floor | / median | / ridge | / oracle |'
  rule = '|---|' + '---|' * 8
  lines = [
      '## Worlds: the demo on a world it was not built on',
      '',
      'Two simulated worlds (`cforce.data.worlds`): **prb**, the pseudo-rigid-body catheter (three rigid '
      'links) and cforce\'s own renderer, on which every reading and network was developed; and **rod**, '
      'a Cosserat rod on PyElastica (tendon couple through a lag, the shaft sliding in its sheath, penalty '
      'contact with stick/slip friction) filmed by Mitsuba 3. Test MAE in N; the ratios divide the '
      'network\'s MAE by each reference\'s on the same frames. The oracle is the ridge model on the true '
      'configuration (prb: the joint angles and the slide) or on the true centerline (rod, and wherever a '
      'run meets both worlds: tangents at arc-length stations from the tip, the tip\'s attitude and '
      'position, the tissue angle), fitted on the same training sequences; the noise floor is the '
      'noise-free force against the label.',
      '',
      f'### From scratch ({args.folds}-fold CV, every sequence tested once; '
      + ', '.join(f'{w}: {args.sequences[w] or 40} sequences a seed' for w in WORLDS) + ')',
      '',
      head.format('world, seed'), rule,
  ]
  for r in results:
    for cv in r['cv']:
      m = cv['mean']
      row = {'mae': m['mae'], **{c: m[f'{c}_mae'] for c in COLUMNS[1:] if f'{c}_mae' in m}}
      lines.append(f'| {r["world"]}, {cv["seed"]} | ' + ' | '.join(_cells(row)) + ' |')
  lines += ['', '### Across worlds and adapted',
            '',
            'CV fold 0\'s network of one world (trained on three quarters of its sequences) on the last '
            f'{args.num_test} recordings of the other world\'s dataset at the first seed: unadapted (its '
            'baselines and oracle fitted on its own training sequences), fine-tuned on the first K recordings '
            'of the other world (`train.init_from`, linear path refitted, '
            f'{args.finetune_steps} steps at {args.finetune_lr:g}), and the demo trained from scratch on the '
            'same K (baselines and oracle fitted on the K). Read the oracle column with care here: fitted '
            'on one world\'s centerlines, a linear map extrapolates wildly on the other\'s (the rod\'s '
            'centerline begins inside the sheath and bends continuously; the other world\'s is a chain of '
            'links from the sheath exit), and on 2 or 4 recordings its 105 inputs overfit; it bounds '
            'nothing in those rows.', '',
            head.format('trained on → tested on'), rule]
  for r in results:
    t = r.get('transfer')
    if t is None:
      lines.append(f'| {r["world"]} → {_other(r["world"])} | not run (`--no_transfer`) | | | | | | | |')
      continue
    for key, row in t['rows'].items():
      label = {'none': 'unadapted'}.get(key, key.replace('finetune_k', 'fine-tuned on ').replace('scratch_k', 'from scratch on '))
      lines.append(f'| {r["world"]} → {t["to"]}, {label} | ' + ' | '.join(_cells(row)) + ' |')
  lines += ['', '### The readings in each world', '',
            'The tip angle as the `tip_angle` stage reads it (`measured`: levels and width measured on the '
            'recording) and as the paper does (`paper`: the fixed 0.6·255 threshold), against the truth: '
            'the share of frames not found or more than 5° off, the error where found, and the recordings '
            'failing on more than 5 % of their frames; the links reading on the measured tip.', '',
            '| world, seed | reading | failed | median error | 95th percentile | recordings failing |',
            '|---|---|---|---|---|---|']
  for r in results:
    for seed, g in r['readings'].items():
      for m in ('measured', 'paper'):
        lines.append(f'| {r["world"]}, {seed} | tip angle, {m} | {100 * g[f"{m}_failed"]:.1f} % | '
                     f'{g[f"{m}_median_deg"]:.2f}° | {g[f"{m}_p95_deg"]:.2f}° | '
                     f'{g[f"{m}_sequences_failing"]} of {g["sequences"]} |')
      lines.append(f'| {r["world"]}, {seed} | links | {100 * (1 - g["links_found"]):.1f} % not found, '
                   f'{100 * g["links_zero"]:.1f} % exactly 0 | | | |')
  seeds = ','.join(str(s) for s in args.seeds)
  lines += ['', f'Command: `python tools/worlds.py --seeds {seeds} --folds {args.folds} --sequences '
            f'{",".join(f"{w}={n}" for w, n in args.sequences.items())} --shots '
            f'{",".join(map(str, args.shots))} --num_test {args.num_test}'
            + ''.join(f' {o}' for o in args.overrides) + '`.', '']
  return '\n'.join(lines)


@cli_main
def main(argv: list[str] | None = None) -> int:
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  argv = list(sys.argv if argv is None else argv)
  p = argparse.ArgumentParser(prog='worlds', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--config', default=str(ROOT / 'experiments' / 'demo.py'))
  p.add_argument('--seeds', default='131,132', help='simulator seeds, comma-separated, the same in both worlds')
  p.add_argument('--worlds', default=','.join(WORLDS))
  p.add_argument('--folds', type=int, default=4)
  p.add_argument('--sequences', default='prb=0,rod=0',
                 help="sequences per dataset in each world, WORLD=N,...; 0 = the config's (the demo's 40)")
  p.add_argument('--shots', default='2,4,8')
  p.add_argument('--num_test', type=int, default=8)
  p.add_argument('--finetune_steps', type=int, default=300)
  p.add_argument('--finetune_lr', type=float, default=1e-3)
  p.add_argument('--no_transfer', action='store_true', help='steps 1 and 4 only: CV and the readings')
  p.add_argument('--work', default='runs/worlds')
  p.add_argument('--out', default='', help='write OUT/worlds.json and the section of OUT/results.md')
  args, args.overrides = experiment.parse_tool_args(p, argv[1:])
  try:
    args.seeds = [int(s) for s in args.seeds.split(',')]
    args.shots = [int(s) for s in args.shots.split(',')]
    args.sequences = {w: 0 for w in WORLDS} | {k: int(v) for k, v in (kv.split('=') for kv in args.sequences.split(','))}
  except ValueError:
    raise ConfigError('--seeds, --shots: comma-separated integers; --sequences: WORLD=N,...') from None
  chosen = args.worlds.split(',')
  if any(w not in WORLDS for w in chosen):
    raise ConfigError(f'--worlds: a comma-separated subset of {",".join(WORLDS)}, got {args.worlds!r}')
  experiment.enable_compilation_cache()
  # Both worlds' CV first: each world's transfer reads the other's dataset.
  for world in chosen:
    for seed in args.seeds:
      _cv(args, world, seed)
  results = [run_world(args, w) for w in chosen]
  atomic_write_text(pathlib.Path(args.work) / 'worlds.json', to_json(results, indent=2) + '\n')
  text = section(args, results)
  print('\n' + text)
  if args.out:
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / 'worlds.json', to_json(results, indent=2) + '\n')
    report.write_section(out / 'results.md', report.WORLDS_BEGIN, report.WORLDS_END, text)
    print(f'wrote {out / "worlds.json"} and the worlds section of {out / "results.md"}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
