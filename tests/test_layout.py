"""The entry points share cforce.experiment (and the training/evaluation libraries) and never import
one another, so none of them is a hub the others borrow from."""

import subprocess
import sys

import pytest

ENTRY_POINTS = ('cforce.train', 'cforce.evaluate', 'cforce.sweep', 'cforce.stream')


@pytest.mark.parametrize('module', ENTRY_POINTS)
def test_an_entry_point_imports_no_other(module):
  code = (f'import sys, {module}\n'
          f'print(",".join(m for m in {ENTRY_POINTS!r} if m != {module!r} and m in sys.modules))')
  out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True).stdout
  assert out.strip() == '', f'{module} imports {out.strip()}'
