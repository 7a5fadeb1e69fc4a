"""Robustness to a new rig and adaptation to it: the robustness section of docs/results.md.

  python tools/robustness.py --seeds 105,106 --dev_seeds 101,102,103,104 --work runs/robustness --out docs

For each simulator seed S (each step is skipped when its result is already in WORK, so the command
resumes, and seeds can run in separate processes with --no-page before one last call writes the page):

  1. the demo network (experiments/demo.py) trained on S's 40 sequences on the nominal rig
     (WORK/S/nominal), and again on 40 sequences each filmed on a randomized rig
     (`cforce.sim --randomize`, WORK/S/randomized);
  2. every named rig (cforce.data.sim.rig.NAMED: the nominal one, the render shifts and the
     mechanics shifts) films the same --num_test sequences of seed S + 500 (the same actuation,
     tissue and stage on every rig); both networks are evaluated on each (`cforce.evaluate --data`),
     beside the median and ridge baselines fitted on their own training sequences, with the
     true-configuration oracle and the noise floor;
  3. preprocessing on each rig's test sequences: the share of frames whose tip angle is within 1° of
     the truth and ViBe's mean IoU with the true catheter mask once the stage has settled;
  4. adaptation to each mechanics shift in --adapt: K = --shots of --pool recordings of that rig
     (seed S + 700), one of them for validation; the randomized run fine-tuned on them
     (`train.init_from`, --finetune_steps at --finetune_lr, its linear path refitted on them:
     `train.init_linear=refit`), the demo trained from scratch on them, and the randomized run not
     adapted, all tested on the rig's test sequences of step 2.

WORK/S/results.json collects a seed; OUT/robustness.json and the section of OUT/results.md between
its markers (report.ROBUSTNESS_BEGIN / END; the rest of the page is left as it is) the mean over
--seeds, and a paragraph on --dev_seeds, the seeds the fine-tuning recipe was chosen on.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cforce import report  # noqa: E402
from cforce.errors import ConfigError, cli_main  # noqa: E402
from cforce.io import atomic_write_text, to_json  # noqa: E402

TEST_SEED_OFFSET = 500
POOL_SEED_OFFSET = 700


def _demo_config(args, **overrides):
  """The experiment config of --config (default the demo) with the --config.FIELD=VALUE overrides of
  the command line, then `overrides` (dotted field -> value) applied."""
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  c = experiment.config_from_file(args.config, args.overrides)
  c.update_from_flattened_dict(overrides)
  return c


def _train(config, workdir: pathlib.Path) -> None:
  from cforce import training  # pylint: disable=g-import-not-at-top
  if (workdir / 'done.json').exists():
    return
  training.train_and_evaluate(config, workdir)
  atomic_write_text(workdir / 'done.json', '{}\n')


def _simulate(out: pathlib.Path, n: int, seed: int, rig: str = 'nominal') -> pathlib.Path:
  from cforce.data import sim  # pylint: disable=g-import-not-at-top
  if not (out / 'stats.json').exists():
    sim.simulate_dataset(out, n, seed, 'small', progress=False, rig=rig)
  return out


def _evaluate(run: pathlib.Path, data: pathlib.Path) -> dict:
  from cforce import evaluation  # pylint: disable=g-import-not-at-top
  out = run / f'eval-{data.name}'
  if not (out / 'metrics.json').exists():
    evaluation.evaluate(run, on=data, out=out)
  m = json.loads((out / 'metrics.json').read_text())
  row = {'mae': m['mae'], 'x': m['x']['mae'], 'z': m['z']['mae']}
  row.update({f'{b}': v['mae'] for b, v in m['baselines'].items()})
  return row


def preprocessing_scores(raw: pathlib.Path) -> dict:
  """{'tip_within_1deg': share of frames, 'tip_found': share, 'vibe_iou': mean IoU after warm-up}
  of the recordings under `raw` against their ground truth."""
  import jax  # pylint: disable=g-import-not-at-top
  from cforce.data import recording  # pylint: disable=g-import-not-at-top
  from cforce.preprocess import tip_angle, vibe  # pylint: disable=g-import-not-at-top
  within, found, ious = [], [], []
  for path in recording.list_recordings(raw):
    rec = recording.load_recording(path)
    truth = recording.read_truth(path, ('tip_angle_deg', 'mask'))
    res = tip_angle.tip_angles(rec.frames, rec.meta['tissue_angle_deg'], rec.meta['mm_per_px'])
    err = np.abs(np.asarray(tip_angle.fold_deg(np.asarray(res.angle_deg) - truth['tip_angle_deg'])))
    valid = np.asarray(res.valid)
    within.append(valid & (err <= 1.0))
    found.append(valid)
    masks = np.asarray(vibe.run(jax.random.key(0), rec.frames, rec.background))
    t0 = rec.meta.get('contact_detect_time_s')
    keep = rec.frame_times >= (0.0 if t0 is None else t0 + 0.6)
    m, t = masks[keep], truth['mask'][keep]
    if len(m):
      ious.append(((m & t).sum((1, 2)) / np.maximum((m | t).sum((1, 2)), 1)))
  return {'tip_within_1deg': float(np.mean(np.concatenate(within))),
          'tip_found': float(np.mean(np.concatenate(found))),
          'vibe_iou': float(np.mean(np.concatenate(ious))) if ious else float('nan')}


def _subset(pool: pathlib.Path, k: int) -> pathlib.Path:
  """A folder holding the first k recordings of `pool` (symbolic links)."""
  from cforce.data import recording  # pylint: disable=g-import-not-at-top
  out = pool.parent / f'{pool.name}-k{k}'
  out.mkdir(parents=True, exist_ok=True)
  for path in recording.list_recordings(pool)[:k]:
    link = out / path.name
    if not link.exists():
      link.symlink_to(path.absolute(), target_is_directory=True)
  return out


def run_seed(args, seed: int) -> dict:
  from cforce.data.sim import rig as rig_lib  # pylint: disable=g-import-not-at-top
  work = pathlib.Path(args.work) / str(seed)
  record = work / 'results.json'
  if record.exists():
    return json.loads(record.read_text())
  runs = {}
  for kind, randomize in (('nominal', False), ('randomized', True)):
    runs[kind] = work / kind
    _train(_demo_config(args, **{'data.sim_seed': seed, 'data.sim_randomize': randomize,
                           'data.raw_dir': str(work / f'raw-{kind}'), 'data.dir': str(work / f'prepared-{kind}')}),
           runs[kind])
  out = {'seed': seed, 'rigs': {}, 'adaptation': {}}
  test = {}
  for name in rig_lib.NAMED:
    test[name] = _simulate(work / 'test' / name, args.num_test, seed + TEST_SEED_OFFSET, name)
    out['rigs'][name] = {kind: _evaluate(run, test[name]) for kind, run in runs.items()}
    scores = work / 'test' / f'{name}-preprocessing.json'
    if not scores.exists():
      atomic_write_text(scores, to_json(preprocessing_scores(test[name])) + '\n')
    out['rigs'][name]['preprocessing'] = json.loads(scores.read_text())
    print(f'seed {seed} {name}: ' + ', '.join(f'{k} {v["mae"]:.4f}' for k, v in out['rigs'][name].items()
                                             if 'mae' in v), flush=True)
  for name in args.adapt:
    pool = _simulate(work / 'pool' / name, max(args.shots), seed + POOL_SEED_OFFSET, name)
    rows = {'none': out['rigs'][name]['randomized']}
    for k in args.shots:
      sub = _subset(pool, k)
      common = {'data.raw_dir': str(sub), 'data.dir': str(work / 'pool' / f'{name}-k{k}-prepared'),
                'data.paper_test_each': 0, 'data.val_fraction': 0.01, 'train.evaluate': False}
      ft = work / f'finetune-{name}-k{k}'
      _train(_demo_config(args, **common, **{'train.init_from': str(runs['randomized']), 'train.steps': args.finetune_steps,
                                             'optim.learning_rate': args.finetune_lr, 'optim.warmup_steps': 10,
                                             'train.init_linear': args.finetune_linear}), ft)
      sc = work / f'scratch-{name}-k{k}'
      _train(_demo_config(args, **common), sc)
      rows[f'finetune_k{k}'] = _evaluate(ft, test[name])
      rows[f'scratch_k{k}'] = _evaluate(sc, test[name])
      print(f'seed {seed} adapt {name} k={k}: fine-tuned {rows[f"finetune_k{k}"]["mae"]:.4f}, '
            f'scratch {rows[f"scratch_k{k}"]["mae"]:.4f}, none {rows["none"]["mae"]:.4f}', flush=True)
    out['adaptation'][name] = rows
  atomic_write_text(record, to_json(out, indent=2) + '\n')
  return out


def _mean(values):
  values = [v for v in values if v is not None]
  return float(np.mean(values)) if values else float('nan')


def summarize(results: list[dict], shots, adapt) -> tuple[dict, str]:
  """The mean over seeds and the markdown section."""
  from cforce.data.sim import rig as rig_lib  # pylint: disable=g-import-not-at-top
  seeds = [r['seed'] for r in results]
  rigs = list(rig_lib.NAMED)
  summary = {'seeds': seeds, 'rigs': {}, 'adaptation': {}}
  for name in rigs:
    row = {}
    for kind in ('nominal', 'randomized'):
      for key in ('mae', 'median', 'ridge', 'oracle', 'noise_floor'):
        row[f'{kind}_{key}'] = _mean([r['rigs'][name][kind].get(key) for r in results])
      row[f'{kind}_rel'] = _mean([r['rigs'][name][kind]['mae'] / r['rigs']['nominal'][kind]['mae'] for r in results])
    for key in ('tip_within_1deg', 'tip_found', 'vibe_iou'):
      row[key] = _mean([r['rigs'][name]['preprocessing'][key] for r in results])
    summary['rigs'][name] = row
  for name in adapt:
    summary['adaptation'][name] = {
        k: {'mae': _mean([r['adaptation'][name][k]['mae'] for r in results]),
            'ridge': _mean([r['adaptation'][name][k].get('ridge') for r in results])}
        for k in results[0]['adaptation'][name]}
  render = [n for n in rig_lib.RENDER_SHIFTS]
  worst = max(summary['rigs'][n]['randomized_rel'] for n in render)
  lines = [
      '## Robustness to a new rig, and adapting to one',
      '',
      f'Produced by `python tools/robustness.py --seeds {",".join(map(str, seeds))}` (simulator seeds never '
      'used for any choice; test sequences from seed + 500, the same actuation on every rig). '
      'The demo network (`experiments/demo.py`, 40 sequences) trained on the nominal rig and on 40 '
      'sequences each filmed on a rig drawn at random (`--config.data.sim_randomize=True`), then '
      'tested on each named rig (`cforce.data.sim.rig`). MAE in N, mean over the seeds; *rel* is '
      'the MAE over the same network\'s MAE on the nominal rig; the median and ridge baselines are '
      'fitted on each network\'s own training sequences. The oracle (the ridge model on the true '
      'configuration) and the ridge column are fitted on the nominal run\'s training sequences, so on a '
      'mechanics shift they are the nominal catheter\'s models applied to another catheter, not that '
      'catheter\'s limits. Preprocessing: the share of frames whose tip angle is within 1° of the truth, '
      'and ViBe\'s mean IoU with the true catheter mask once the stage has settled.',
      '',
      '| rig | what changes | nominal-trained MAE | rel | randomized-trained MAE | rel | ridge (nominal) | median | oracle | '
      'noise floor | tip within 1° | ViBe IoU |',
      '|---|---|---|---|---|---|---|---|---|---|---|---|',
  ]
  for name in rigs:
    r = summary['rigs'][name]
    kind = 'render' if name in rig_lib.RENDER_SHIFTS else ('mechanics' if name in rig_lib.MECHANICS_SHIFTS else '')
    what = '; '.join(f'{k} {v}' for k, v in rig_lib.named(name).changes().items()) or '–'
    lines.append((f'| {name} | {kind}: {what} |' if kind else f'| {name} | – |') +
                 f' {r["nominal_mae"]:.4f} | {r["nominal_rel"]:.2f}× | {r["randomized_mae"]:.4f} | '
                 f'{r["randomized_rel"]:.2f}× | {r["nominal_ridge"]:.4f} | {r["nominal_median"]:.4f} | '
                 f'{r["nominal_oracle"]:.4f} | {r["nominal_noise_floor"]:.4f} | {100 * r["tip_within_1deg"]:.1f} % | '
                 f'{r["vibe_iou"]:.3f} |')
  worst_nominal = max(summary['rigs'][n]['nominal_rel'] for n in render)
  mech = ', '.join(f'{summary["rigs"][n]["randomized_rel"]:.2f}× on `{n}`' for n in rig_lib.MECHANICS_SHIFTS)
  lines += ['', f'Trained on randomized rigs, the worst render shift costs {worst:.2f}× the nominal MAE '
            f'(per seed: ' + ', '.join(
                f'{max(r["rigs"][n]["randomized"]["mae"] / r["rigs"]["nominal"]["randomized"]["mae"] for n in render):.2f}×'
                for r in results) + f'); trained on the nominal rig alone, {worst_nominal:.2f}×: what the networks '
            'read (the tip angle and the links reading off the tube\'s edges) is geometry that the preprocessing '
            'recovers on every render shift, so randomizing ' +
            ('buys little here' if worst < worst_nominal else 'buys nothing here') + '. The mechanics '
            f'shifts cost the randomized network {mech}: a catheter that bends otherwise for the same force '
            'needs recordings of it.', '']
  for name in adapt:
    a = summary['adaptation'][name]
    changed = ', '.join(f'{k} = {v}' for k, v in rig_lib.named(name).changes().items())
    lines += [f'**Adapting to the `{name}` rig** ({changed}; nominal {", ".join(f"{k} = {rig_lib.NOMINAL.to_dict()[k]}" for k in rig_lib.named(name).changes())}), tested on its test '
              'sequences; K recordings of the rig, one of them for validation; the ridge column is the '
              'baseline fitted on the same training recordings; mean over the seeds (each seed in brackets):', '',
              '| recordings K | fine-tuned from the randomized run | from scratch on the K | ridge on the K | not adapted |',
              '|---|---|---|---|---|']
    def cell(key, field='mae'):
      per = ', '.join(f'{r["adaptation"][name][key][field]:.4f}' for r in results)
      return f'{a[key][field]:.4f} ({per})'

    for k in shots:
      if f'finetune_k{k}' not in a:
        continue
      lines.append(f'| {k} | {cell(f"finetune_k{k}")} | {cell(f"scratch_k{k}")} | {cell(f"finetune_k{k}", "ridge")} | '
                   f'{cell("none")} |')
    lines.append('')
    for k in shots:
      if f'finetune_k{k}' not in a:
        continue
      ft, sc, none = a[f'finetune_k{k}']['mae'], a[f'scratch_k{k}']['mae'], a['none']['mae']
      wins = sum(r['adaptation'][name][f'finetune_k{k}']['mae'] < min(r['adaptation'][name][f'scratch_k{k}']['mae'],
                                                                     r['adaptation'][name]['none']['mae'])
                 for r in results)
      lines.append(f'With {k} recordings, fine-tuning is {ft / none:.2f}× the unadapted network and {ft / sc:.2f}× '
                   f'training from scratch on them (beating both on {wins} of {len(results)} seeds).')
    lines.append('')
  return summary, '\n'.join(lines).strip() + '\n'


def development_note(dev: list[dict], summary: dict, shots, adapt) -> str:
  """A paragraph on the seeds the choices were made on (--dev_seeds)."""
  from cforce.data.sim import rig as rig_lib  # pylint: disable=g-import-not-at-top
  seeds = ', '.join(str(r['seed']) for r in dev)
  worst = max(summary['rigs'][n]['randomized_rel'] for n in rig_lib.RENDER_SHIFTS)
  parts = [f'The fine-tuning recipe (refitting the linear path, its shrinkage, 300 steps at 1e-3) was chosen '
           f'on seeds {seeds}, which the tables above do not use. There, the worst render shift cost the '
           f'randomized network {worst:.2f}× its nominal MAE']
  for name in adapt:
    a = summary['adaptation'][name]
    parts.append('; on `' + name + '`, fine-tuned / scratch / not adapted: ' + ', '.join(
        f'K = {k}: {a[f"finetune_k{k}"]["mae"]:.4f} / {a[f"scratch_k{k}"]["mae"]:.4f} / {a["none"]["mae"]:.4f}'
        for k in shots if f'finetune_k{k}' in a))
  return ''.join(parts) + '.\n'


@cli_main
def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog='robustness', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--seeds', default='105,106')
  p.add_argument('--work', default='runs/robustness')
  p.add_argument('--out', default='docs')
  p.add_argument('--num_test', type=int, default=8)
  p.add_argument('--pool', type=int, default=8)
  p.add_argument('--shots', default='2,4,8')
  p.add_argument('--adapt', default='stiff')
  p.add_argument('--finetune_steps', type=int, default=300)
  p.add_argument('--finetune_lr', type=float, default=1e-3)
  p.add_argument('--finetune_linear', default='refit', choices=('refit', 'source'),
                 help="train.init_linear of the fine-tuned runs")
  p.add_argument('--no-page', dest='page', action='store_false')
  p.add_argument('--dev_seeds', default='', help='seeds the choices were made on: summarised apart')
  p.add_argument('--config', default=str(ROOT / 'experiments' / 'demo.py'), help='the experiment trained (path[:argument])')
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  # --config.FIELD=VALUE beside these flags: an override for every run, e.g. --config.data.sim_num_sequences=12
  args, args.overrides = experiment.parse_tool_args(p, sys.argv[1:] if argv is None else list(argv))
  args.shots = [int(k) for k in args.shots.split(',')]
  args.adapt = [a for a in args.adapt.split(',') if a]
  if max(args.shots) > args.pool or min(args.shots) < 2:
    raise ConfigError('--shots: each K in 2..--pool (one recording validates)')
  experiment.enable_compilation_cache()
  results = [run_seed(args, int(s)) for s in args.seeds.split(',')]
  if not args.page:
    return 0
  summary, section = summarize(results, args.shots, args.adapt)
  if args.dev_seeds:
    dev = [run_seed(args, int(s)) for s in args.dev_seeds.split(',')]
    dev_summary, _ = summarize(dev, args.shots, args.adapt)
    summary['development'] = dev_summary
    section += '\n' + development_note(dev, dev_summary, args.shots, args.adapt)
    section = section.replace(f'--seeds {args.seeds}`', f'--seeds {args.seeds} --dev_seeds {args.dev_seeds}`', 1)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  atomic_write_text(out / 'robustness.json', to_json(summary, indent=2) + '\n')
  report.write_section(out / 'results.md', report.ROBUSTNESS_BEGIN, report.ROBUSTNESS_END, section)
  print(section)
  print(f'wrote {out / "robustness.json"} and the robustness section of {out / "results.md"}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
