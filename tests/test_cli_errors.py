"""Command-line failures a user meets outside cforce's own checks: each is one line, never a traceback."""

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run(args, **kw):
  return subprocess.run([sys.executable, '-m', *args], capture_output=True, text=True, cwd=ROOT,
                        timeout=120, **kw)


def _one_line(p, rc):
  assert p.returncode == rc, p.stderr
  lines = p.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith('cforce: error: '), p.stderr
  assert 'Traceback' not in p.stderr
  return lines[0]


def test_a_config_with_a_syntax_error_or_missing_is_one_line(tmp_path):
  bad = tmp_path / 'bad.py'
  bad.write_text('def get_config(:\n')
  line = _one_line(_run(['cforce.train', '--config', str(bad), '--workdir', str(tmp_path / 'w')]), 2)
  assert f'{bad}:1' in line and 'syntax' in line
  line = _one_line(_run(['cforce.train', '--config', str(tmp_path / 'nope.py:lstm_mfn'), '--workdir',
                         str(tmp_path / 'w'), '--config.seed=1']), 2)
  assert f'{tmp_path / "nope.py"}: no such config file' in line
  assert not (tmp_path / 'w').exists()


def test_a_workdir_that_is_a_file_is_one_line(tmp_path):
  afile = tmp_path / 'run'
  afile.write_text('notes\n')
  line = _one_line(_run(['cforce.train', '--config', str(ROOT / 'experiments' / 'tiny.py'), '--workdir',
                         str(afile), f'--config.data.dir={tmp_path / "d"}']), 2)
  assert f'{afile}: is a file, not a run directory' in line
  assert afile.read_text() == 'notes\n'
  line = _one_line(_run(['cforce.prepare', '--raw', str(tmp_path), '--out', str(afile)]), 2)
  assert f'{afile}: is a file, not a dataset folder' in line
  assert afile.read_text() == 'notes\n'


def test_a_closed_pipe_ends_a_listing_quietly(tmp_path):
  from cforce.data import sim
  sim.simulate_dataset(tmp_path / 'raw', 3, 0, 'small')
  p = subprocess.Popen([sys.executable, '-m', 'cforce.data.recording', str(tmp_path / 'raw')], cwd=ROOT,
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  first = p.stdout.readline()
  p.stdout.close()  # what `| head -1` does
  err = p.stderr.read()
  assert p.wait(timeout=60) == 141 and first.startswith('seq_0000: ')
  assert 'Traceback' not in err and 'BrokenPipe' not in err, err


@pytest.mark.parametrize('field,value', [('optim.schedule', 'foo'), ('model.fusion', 'sum'),
                                         ('model.backbone.variant', 'caffe'), ('data.split', 'random'),
                                         ('loss.kind', 'huber'), ('data.sim_preset', 'big'),
                                         ('data.sim_rig', 'fisheye'), ('interval.method', 'bootstrap'),
                                         ('interval.calibration', 'test')])
def test_an_unknown_choice_is_one_line_naming_the_field_and_its_choices(field, value, tmp_path, capsys):
  from cforce import train  # pylint: disable=g-import-not-at-top
  args = ['cforce.train', '--config', str(ROOT / 'experiments' / 'tiny.py:lstm_shape'),
          '--workdir', str(tmp_path / 'run'), f'--config.{field}={value}']
  assert train.main(args) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith(f'cforce: error: {field}: must be one of ') and repr(value) in err[0]
  assert not (tmp_path / 'run').exists()
