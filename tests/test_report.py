"""cforce.report and tools/reproduce_table4.py: the Table-IV page over cross-validation folds."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from cforce import report

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _metrics(mae, x, z, median, ridge):
  axis = lambda v: {'mae': v, 'mse': v * v, 'rmse': v}
  return {'mae': mae, 'x': axis(x), 'z': axis(z),
          'baselines': {'median': {'mae': median, 'x': axis(median), 'z': axis(median)},
                        'ridge': {'mae': ridge, 'x': axis(ridge), 'z': axis(ridge)}}}


def test_table_iv_is_mean_and_sample_std_over_folds_beside_both_baselines():
  folds = [_metrics(0.010, 0.01, 0.01, 0.040, 0.020), _metrics(0.014, 0.012, 0.016, 0.040, 0.020)]
  table = report.table_iv([('net', ('LSTMs', '-', 'Shape'), folds)])
  lines = table.strip().splitlines()
  assert len(lines) == 5 and all(l.count('|') == lines[0].count('|') for l in lines)
  row = [c.strip() for c in lines[2].split('|')[1:-1]]
  assert row[:5] == ['net', 'LSTMs', '-', 'Shape', f'0.0120 ± {np.std([0.010, 0.014], ddof=1):.4f}']
  assert row[-2:] == ['0.30', '0.60']  # 0.012 / 0.040 and 0.012 / 0.020
  assert lines[3].startswith('| median baseline') and '0.0400 ± 0.0000' in lines[3]
  assert lines[4].startswith('| ridge baseline')


def test_paired_comparison_finds_a_lower_error_and_refuses_a_tie_or_a_reversal():
  rng = np.random.default_rng(0)
  names = [f's{i}' for i in range(24)]
  b = {n: float(v) for n, v in zip(names, rng.uniform(0.02, 0.04, 24))}
  a = {n: v - 0.005 for n, v in b.items()}
  r = report.paired_comparison([0.020, 0.021, 0.019], [0.025, 0.027, 0.024], a, b)
  assert r['verdict'] == 'holds' and r['seqs_won'] == 24 and r['folds_won'] == 3
  assert r['diff_mean'] == pytest.approx(-0.0053333, abs=1e-6) and r['p_sequences'] < 1e-4
  assert report.paired_comparison([0.025, 0.027, 0.024], [0.020, 0.021, 0.019], b, a)['verdict'] == 'reversed'
  noisy = {n: v + float(rng.normal(0, 0.003)) for n, v in b.items()}
  assert report.paired_comparison([0.02, 0.03], [0.03, 0.02], noisy, b)['verdict'] == 'not shown'
  with pytest.raises(ValueError, match='different sequences'):
    report.paired_comparison([0.02], [0.02], a, {'other': 0.01})


def test_paper_orderings_name_mfn_over_concat_over_single_modalities():
  assert report.paper_orderings(['lstm_shape', 'lstm_flow', 'lstm_concat', 'lstm_mfn', 'gru_concat',
                                 'gru_flow']) == [('lstm_mfn', 'lstm_concat'), ('lstm_concat', 'lstm_shape'),
                                                  ('lstm_concat', 'lstm_flow'), ('gru_concat', 'gru_flow')]


def test_reproduce_table4_writes_the_page_and_a_rerun_trains_nothing(tmp_path, simulated_small):
  # The shared simulated recordings stand in for the ones the tool would simulate and prepare itself
  # under these names (seed 4, 5 sequences, 16 px, flow stack 2, TV-L1 at 1/8).
  for kind, name in (('raw', 'table4-small-seed4-n5'), ('prepared', 'table4-small-seed4-n5-s16-L2-f0.125')):
    (tmp_path / 'data' / kind).mkdir(parents=True)
    (tmp_path / 'data' / kind / name).symlink_to(simulated_small / kind)
  cmd = [sys.executable, str(ROOT / 'tools' / 'reproduce_table4.py'), '--out', str(tmp_path / 'docs'),
         '--workdir', str(tmp_path / 'runs'), '--data_root', str(tmp_path / 'data'),
         '--config', str(ROOT / 'experiments' / 'tiny.py'), '--networks', 'lstm_concat,lstm_mfn',
         '--seed', '4', '--num_sequences', '5', '--folds', '2', '--curve', '2', '--curve_sequences', '5',
         '--curve_folds', '1', '--config.data.sim_preset=small', '--config.data.flow_scale=0.125',
         '--config.train.epochs=1',
         '--config.data.pad_multiple=48']  # one padded length: one compile per network, shared by the folds
  p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=400)
  assert p.returncode == 0, p.stderr[-2000:]
  page = (tmp_path / 'docs' / 'results.md').read_text()
  for name in ('lstm_concat', 'lstm_mfn', 'median baseline', 'ridge baseline'):
    assert f'| {name} |' in page
  assert '| lstm_mfn | lstm_concat |' in page  # the paper's ordering, tested
  # Every fold calibrated an interval on its validation sequence: coverage and width per network, axis.
  section = page.split('## Calibrated intervals')[1].split('\n## ')[0]
  assert all(f'| {n} | {a} |' in section for n in ('lstm_concat', 'lstm_mfn') for a in 'XZ')
  assert "chose each fold's checkpoint" in section  # calibrated on validation: the page says what that costs
  for fig in ('boxplot', 'force_longest', 'force_shortest', 'learning_curve'):
    assert (tmp_path / 'docs' / 'figures' / f'{fig}.png').stat().st_size > 1000
    assert f'figures/{fig}.png' in page
  summary = json.loads((tmp_path / 'docs' / 'results.json').read_text())
  cv = json.loads((tmp_path / 'runs' / summary['best'] / 'cv.json').read_text())
  assert summary['mean_mae'][summary['best']] == pytest.approx(cv['mae']['mean'])
  assert f'{cv["mae"]["mean"]:.4f} ± {cv["mae"]["std"]:.4f}' in page
  # Every sequence is tested once: the pooled test frames of a network cover the whole dataset.
  pooled = report.pooled_predictions(tmp_path / 'runs' / 'lstm_mfn', range(2))
  assert len(np.unique(pooled['sequence'])) == 5
  assert [r['n'] for r in summary['curve']['rows']][0] == 2
  again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=400)
  assert again.returncode == 0, again.stderr[-2000:]
  assert ' fold ' not in again.stderr  # nothing retrained: every fold was read from its cv.json
  assert (tmp_path / 'docs' / 'results.md').read_text().split('## Wall times')[0].split('## Setup')[1] == \
      page.split('## Wall times')[0].split('## Setup')[1]


def test_a_marked_section_is_replaced_in_place_and_kept_apart(tmp_path):
  page = tmp_path / 'results.md'
  page.write_text('# Results\n\ntable\n')
  b, e = report.ROBUSTNESS_BEGIN, report.ROBUSTNESS_END
  report.write_section(page, b, e, '## Robustness\n\nfirst\n')
  assert page.read_text() == f'# Results\n\ntable\n\n{b}\n## Robustness\n\nfirst\n{e}\n'
  page.write_text(page.read_text() + 'after\n')
  report.write_section(page, b, e, '## Robustness\n\nsecond')
  assert page.read_text() == f'# Results\n\ntable\n\n{b}\n## Robustness\n\nsecond\n{e}\nafter\n'
  assert report.read_section(page, b, e) == '## Robustness\n\nsecond\n'
  assert report.read_section(tmp_path / 'none.md', b, e) == ''
