"""Every entry point answers --help with its usage and exit status 0."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize('module, usage', [
    ('cforce.train', '--config experiments/X.py'),
    ('cforce.evaluate', '--compare DIR1 DIR2'),
    ('cforce.sweep', '--alpha'),
    ('cforce.sim', '--num-sequences'),
    ('cforce.prepare', '--flow-stack'),
    ('cforce.data.recording', 'recording folder'),
])
def test_help(module, usage):
  out = subprocess.run([sys.executable, '-m', module, '--help'], capture_output=True, text=True)
  assert out.returncode == 0, out.stderr
  assert usage in out.stdout
