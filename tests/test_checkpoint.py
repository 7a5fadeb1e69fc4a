"""cforce.checkpoint: a damaged latest checkpoint falls back to the newest intact one (moved aside,
named in a warning), and a damaged best one is one line naming it and the steps there are."""

import pathlib
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from cforce import checkpoint
from cforce.errors import CheckpointError


def _state(v):
  return {'params': {'w': jnp.full((3,), v, jnp.float32)}, 'step': jnp.int32(v)}


def _saved(tmp_path):
  ckpts = checkpoint.Checkpoints(tmp_path, keep=3)
  for s in (1, 2, 3):
    ckpts.save(s, _state(s), metrics={'val_mae': 1.0 / s}, is_best=s == 3)
  ckpts.close()
  return pathlib.Path(tmp_path) / 'checkpoints'


def test_a_damaged_latest_falls_back_to_the_newest_intact_one(tmp_path, capsys):
  root = _saved(tmp_path)
  shutil.rmtree(root / 'latest' / '3' / 'default')
  ckpts = checkpoint.Checkpoints(tmp_path, keep=3)
  state, step = ckpts.restore(_state(0), 'latest')
  assert step == 2 and np.all(np.asarray(state['params']['w']) == 2)
  err = capsys.readouterr().err
  assert 'latest/3 is damaged' in err and 'using step 2' in err
  assert (root / 'latest' / '3.damaged').is_dir() and ckpts.latest_step() == 2
  ckpts.save(3, _state(30), metrics={'val_mae': 0.1})  # training can write that step again
  assert ckpts.restore(_state(0), 'latest')[0]['step'] == 30
  ckpts.close()


def test_a_damaged_best_is_one_line_with_what_is_available(tmp_path):
  root = _saved(tmp_path)
  for f in (root / 'best' / '3' / 'default').rglob('*'):
    if f.is_file() and f.stat().st_size > 60:
      f.write_bytes(f.read_bytes()[:40])  # truncated files
  ckpts = checkpoint.Checkpoints(tmp_path, keep=3)
  with pytest.raises(CheckpointError) as e:
    ckpts.restore_raw('best')
  ckpts.close()
  msg = str(e.value)
  assert 'best/3: damaged checkpoint' in msg and 'available: [1, 2, 3]' in msg and '\n' not in msg
  assert (root / 'best' / '3').is_dir()  # nothing is moved without an intact one to fall back to


def test_another_model_is_not_mistaken_for_damage(tmp_path):
  _saved(tmp_path)
  ckpts = checkpoint.Checkpoints(tmp_path, keep=3)
  other = {'params': {'w': jnp.zeros((4,), jnp.float32)}, 'step': jnp.int32(0)}
  with pytest.raises(CheckpointError, match='another model'):
    ckpts.restore(other, 'latest')
  ckpts.close()
  assert not list((pathlib.Path(tmp_path) / 'checkpoints' / 'latest').glob('*.damaged'))


def test_a_file_cut_or_changed_after_writing_is_damage(tmp_path, capsys):
  """Orbax may read a shortened data file without an error; the step's digest catches it."""
  root = _saved(tmp_path)
  step3 = root / 'latest' / '3'
  assert (step3 / checkpoint.DIGEST_FILE).is_file() and (root / 'best' / '3' / checkpoint.DIGEST_FILE).is_file()
  data = max((f for f in step3.rglob('*') if f.is_file() and f.name != checkpoint.DIGEST_FILE),
             key=lambda f: f.stat().st_size)
  data.write_bytes(data.read_bytes()[:-1])
  ckpts = checkpoint.Checkpoints(tmp_path, keep=3)
  state, step = ckpts.restore(_state(0), 'latest')
  assert step == 2 and np.all(np.asarray(state['params']['w']) == 2)
  err = capsys.readouterr().err
  assert 'latest/3 is damaged' in err and data.name in err and 'bytes' in err
  # Same size, other bytes: also caught.
  step2 = root / 'latest' / '2'
  data = next(f for f in sorted(step2.rglob('*')) if f.is_file() and f.name == data.name)
  raw = bytearray(data.read_bytes())
  raw[-1] ^= 0xFF
  data.write_bytes(bytes(raw))
  state, step = ckpts.restore(_state(0), 'latest')
  assert step == 1 and 'differs from its digest' in capsys.readouterr().err
  ckpts.close()


def test_a_saved_config_lacking_later_fields_is_completed_on_load(tmp_path):
  """Runs saved before a field existed load with the value they were trained with (SAVED_BEFORE) or,
  for every other missing field, today's default; what they saved stays as it was."""
  import json  # pylint: disable=g-import-not-at-top
  from cforce import configs  # pylint: disable=g-import-not-at-top
  c = configs.small('gru_shape')
  checkpoint.save_config(tmp_path, c)
  raw = json.loads((tmp_path / checkpoint.CONFIG_FILE).read_text())
  del raw['model']['standardize'], raw['train']['window'], raw['optim']['clip_norm']
  (tmp_path / checkpoint.CONFIG_FILE).write_text(json.dumps(raw))
  loaded = checkpoint.load_config(tmp_path)
  assert loaded.model.standardize is False  # older runs were not standardised
  assert loaded.train.window == 0 and loaded.optim.clip_norm == 0.0  # today's defaults
  assert loaded.optim.learning_rate == c.optim.learning_rate and loaded.model.shape_layers == (32, 16)
