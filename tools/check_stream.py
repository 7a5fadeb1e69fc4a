"""Does streaming equal the offline model for every network? Trains each Table-III network at tiny size,
with frozen-feature and end-to-end backbones, and streams its test recordings through `cforce.stream`.

  python tools/check_stream.py [--workdir runs/check-stream] [--sequences 4] [--seed 5]
      [--networks lstm_mfn,gru_flow,...] [--backbones frozen,end_to_end] [--tolerance 1e-4]

Simulates `--sequences` 'small' recordings at `--seed`, prepares them at 16 px (flow stack 2, TV-L1 at
1/8 resolution), trains `experiments/tiny.py:<network>` for one epoch in each backbone mode, evaluates
the test split with `cforce.evaluate`, streams each test recording with `python -m cforce.stream
--recording` (its CSV) and prints, per network and mode, the largest |streamed - evaluated| force in N
over all test frames. Exits 1 when one exceeds `--tolerance`. The test suite runs the same comparison
for two networks; this runs all twenty combinations (about eleven minutes on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import sys
import time

import numpy as np

from cforce import cli
from cforce import evaluation
from cforce import experiment
from cforce import preparation as prepare
from cforce import stream
from cforce import training
from cforce.data import dataset
from cforce.data import sim
from cforce.errors import ConfigError, cli_main
from cforce.models import estimator

ROOT = pathlib.Path(__file__).resolve().parents[1]
BACKBONES = {'frozen': True, 'end_to_end': False}


def _data(workdir: pathlib.Path, sequences: int, seed: int) -> tuple[pathlib.Path, pathlib.Path]:
  raw, prepared = workdir / 'raw', workdir / 'prepared'
  if not dataset.is_complete(prepared):
    sim.simulate_dataset(raw, sequences, seed=seed, preset='small', progress=False)
    prepare.prepare(raw, prepared, image_size=16, flow_stack=2, flow_scale=0.125, progress=False)
  return raw, prepared


def _forces(path: pathlib.Path, fx: str, fz: str, sequence: str | None = None) -> np.ndarray:
  with open(path, newline='') as f:
    rows = [r for r in csv.DictReader(f) if sequence is None or r['sequence'] == sequence]
  return np.array([[float(r[fx]), float(r[fz])] for r in rows], np.float64).reshape(-1, 2)


def check(workdir: pathlib.Path, raw: pathlib.Path, prepared: pathlib.Path, network: str,
          frozen: bool) -> dict:
  """Trains, evaluates and streams one network; returns {'sequences', 'frames', 'max_abs_diff'}."""
  c = experiment.config_from_file(f'{ROOT / "experiments" / "tiny.py"}:{network}')
  c.data.raw_dir, c.data.dir = str(raw), str(prepared)
  c.data.pad_multiple, c.data.val_fraction = 48, 0.0
  c.train.epochs, c.train.batch_size = 1, 4
  c.model.backbone.frozen = frozen
  run = workdir / 'runs' / f'{network}-{"frozen" if frozen else "end_to_end"}'
  training.train(c, run, allow_changes=True)
  metrics = evaluation.evaluate(run, checkpoint='latest', split='test')
  worst, frames = 0.0, 0
  for name in metrics['sequences']:
    out = run / 'stream' / f'{name}.csv'
    out.parent.mkdir(exist_ok=True)
    code = stream.main(['cforce.stream', '--workdir', str(run), '--checkpoint', 'latest', '--recording',
                        str(raw / name), '--out', str(out)])
    if code:
      raise ConfigError(f'{run}: cforce.stream exited {code} on {name}')
    got = _forces(out, 'fx', 'fz')
    want = _forces(run / 'eval' / 'predictions.csv', 'fx_pred', 'fz_pred', name)
    if got.shape != want.shape:
      raise ConfigError(f'{run}: {name} streamed {len(got)} frames, evaluate predicted {len(want)}')
    worst, frames = max(worst, float(np.abs(got - want).max())), frames + len(got)
  return {'sequences': len(metrics['sequences']), 'frames': frames, 'max_abs_diff': worst}


@cli_main
def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv if argv is None else argv)
  p = argparse.ArgumentParser(prog='check_stream', allow_abbrev=False, description=__doc__.split('\n\n')[0])
  p.add_argument('--workdir', default='runs/check-stream')
  p.add_argument('--sequences', type=int, default=4)
  p.add_argument('--seed', type=int, default=5)
  p.add_argument('--networks', default=','.join(estimator.NETWORKS))
  p.add_argument('--backbones', default=','.join(BACKBONES))
  p.add_argument('--tolerance', type=float, default=1e-4)
  args = cli.parse_args(p, argv[1:])
  networks = [n for n in args.networks.split(',') if n]
  backbones = [b for b in args.backbones.split(',') if b]
  for n in networks:
    if n not in estimator.NETWORKS:
      raise ConfigError(f'--networks: unknown network {n!r} (one of {", ".join(estimator.NETWORKS)})')
  for b in backbones:
    if b not in BACKBONES:
      raise ConfigError(f'--backbones: unknown mode {b!r} (frozen or end_to_end)')
  workdir = pathlib.Path(args.workdir)
  experiment.enable_compilation_cache()
  raw, prepared = _data(workdir, args.sequences, args.seed)
  print('| network | backbone | test sequences | frames | max abs(stream - evaluate), N | seconds |')
  print('|---|---|---|---|---|---|')
  failed = []
  for n in networks:
    for b in backbones:
      t0 = time.perf_counter()
      r = check(workdir, raw, prepared, n, BACKBONES[b])
      print(f'| {n} | {b} | {r["sequences"]} | {r["frames"]} | {r["max_abs_diff"]:.1e} | '
            f'{time.perf_counter() - t0:.0f} |', flush=True)
      if not r['max_abs_diff'] <= args.tolerance:
        failed.append(f'{n}/{b}')
  if failed:
    print(f'over {args.tolerance:g} N: {", ".join(failed)}', file=sys.stderr)
    return 1
  return 0


if __name__ == '__main__':
  sys.exit(main())
