"""Every entry point answers --help with its usage and exit status 0."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize('module, usage', [
    ('cforce.train', '--config experiments/X.py'),
    ('cforce.evaluate', '--compare DIR1 DIR2'),
    ('cforce.sweep', '--alpha'),
    ('cforce.sim', '--num_sequences'),
    ('cforce.prepare', '--flow_stack'),
    ('cforce.data.recording', 'recording folder'),
])
def test_help(module, usage):
  out = subprocess.run([sys.executable, '-m', module, '--help'], capture_output=True, text=True)
  assert out.returncode == 0, out.stderr
  assert usage in out.stdout


def test_every_command_takes_underscore_flags_and_the_old_dashes_with_a_note(tmp_path, capsys):
  """The commands' flags are absl's (`--num_sequences`); the dashed spelling of earlier releases
  still works and says so; tools (argparse) take the same underscore spelling."""
  import argparse  # pylint: disable=g-import-not-at-top
  from cforce import cli, sim  # pylint: disable=g-import-not-at-top
  from cforce.errors import cli_main  # pylint: disable=g-import-not-at-top
  assert cli_main(sim.main)(['--out', str(tmp_path / 'raw'), '--num_sequences', '0']) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err == ['cforce: error: --num_sequences: must be at least 1']
  assert cli_main(sim.main)(['--out', str(tmp_path / 'raw'), '--num-sequences', '0', '--no-progress']) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err[:2] == ['cforce: note: --num-sequences is spelled --num_sequences now; the old spelling goes in '
                     'the next release',
                     'cforce: note: --no-progress is spelled --noprogress now; the old spelling goes in the '
                     'next release']
  assert err[2] == 'cforce: error: --num_sequences: must be at least 1'
  assert cli_main(sim.main)(['--out', str(tmp_path / 'raw'), '--num_sequence', '2']) == 2
  assert 'num_sequence' in capsys.readouterr().err
  parser = argparse.ArgumentParser()
  parser.add_argument('--curve-folds', type=int, default=1)
  assert cli.parse_args(parser, ['--curve_folds', '3']).curve_folds == 3
  assert capsys.readouterr().err == ''
  assert cli.parse_args(parser, ['--curve-folds=2']).curve_folds == 2
  assert '--curve-folds is spelled --curve_folds now' in capsys.readouterr().err
