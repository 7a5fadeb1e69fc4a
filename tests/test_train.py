"""cforce.train: a real step, a short run with checkpoint resume, NaN stop, CLI errors.

The runs use experiments/tiny.py (a width-4 ResNet18 at 16 px, frozen → cached features) on a tiny
written dataset (tests/tinydata.py); XLA compilations persist in a per-session cache so the several
short runs compile each step once.
"""

import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

import tinydata
from cforce import checkpoint
from cforce import evaluation
from cforce import experiment
from cforce import train
from cforce import training
from cforce.errors import ConfigError
from cforce.io import to_json
from cforce.preprocess import history, moments

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # pylint: disable=g-import-not-at-top,wrong-import-position


@pytest.fixture(scope='module')
def data_dir(tmp_path_factory):
  tinydata.use_compilation_cache()
  return tinydata.write_tiny_dataset(tmp_path_factory.mktemp('tiny') / 'prepared')


def _config(data_dir, epochs=2, network='lstm_shape'):
  c = tiny.get_config(network)
  c.data.dir = str(data_dir)
  c.data.pad_multiple = 40  # every tiny sequence fits one padded length: one compiled shape
  c.train.epochs = epochs
  c.train.evaluate = False
  return c


def _leaves(tree):
  return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_train_step_lowers_the_loss(data_dir):
  config = experiment.resolve_config(_config(data_dir))
  data = experiment.load_data(config)
  model, tx = experiment.build_model(config), training.make_optimizer(config, 100)
  _, it = experiment.batches_of(data, data.split.train[:2], config)
  batch = next(it)
  state = training.init_state(config, model, tx, batch)
  step = jax.jit(training.make_train_step(model, tx, config), donate_argnums=0)
  first = None
  for _ in range(15):
    state, loss = step(state, batch, jnp.float32(10.0), jnp.float32(2.75))
    first = float(loss) if first is None else first
  assert int(state['step']) == 15
  assert float(loss) < 0.7 * first


def test_run_resume_identical(data_dir, tmp_path):
  config = _config(data_dir, epochs=2)
  straight, _ = training.train(experiment.resolve_config(config), tmp_path / 'straight')
  log = [json.loads(l) for l in (tmp_path / 'straight' / 'metrics.jsonl').read_text().splitlines()]
  assert [r['epoch'] for r in log] == [1, 2]
  assert log[-1]['train_loss'] < log[0]['train_loss']
  # Telemetry: the rate of the constant schedule, finite gradient and parameter norms, steps/s.
  for r in log:
    assert r['learning_rate'] == pytest.approx(config.optim.learning_rate)
    assert 0 < r['grad_norm'] < 1e4 and r['param_norm'] > 0 and r['steps_per_s'] > 0
  assert (tmp_path / 'straight' / 'config.json').is_file()
  assert list((tmp_path / 'straight' / 'tensorboard').glob('events.out.tfevents.*'))

  # The same run interrupted after one epoch, then the same command again.
  first, _ = training.train(experiment.resolve_config(_config(data_dir, epochs=1)), tmp_path / 'resumed')
  saved_step = int(first['step'])
  ckpts = checkpoint.Checkpoints(tmp_path / 'resumed')
  assert ckpts.latest_step() == saved_step and ckpts.best_step() == saved_step
  restored, step = ckpts.restore(first, 'latest')
  ckpts.close()
  assert step == saved_step
  for a, b in zip(_leaves(restored['params']), _leaves(first['params'])):
    np.testing.assert_array_equal(a, b)
  resumed, _ = training.train(experiment.resolve_config(config), tmp_path / 'resumed', allow_changes=True)
  assert int(resumed['step']) == int(straight['step']) == 2 * saved_step
  for a, b in zip(_leaves(resumed['params']), _leaves(straight['params'])):
    np.testing.assert_array_equal(a, b)
  log2 = [json.loads(l) for l in (tmp_path / 'resumed' / 'metrics.jsonl').read_text().splitlines()]
  assert [r['step'] for r in log2] == [r['step'] for r in log]


def test_the_gradient_norm_logged_is_the_steps_own():
  """make_train_step's telemetry: the global norm of the very gradient the step applies."""
  import optax  # pylint: disable=g-import-not-at-top
  tx = optax.sgd(1.0)

  class Linear:
    def apply(self, variables, inputs, mask, train, rngs):
      return inputs['angle'][..., None] * variables['params']['w'] * jnp.ones(2)

  config = ml_collections.ConfigDict({'loss': {'kind': 'mse'}, 'model': {'modalities': (), 'backbone': {'frozen': True}}})
  step = training.make_train_step(Linear(), tx, config, telemetry=True)
  params = {'w': jnp.float32(0.5)}
  state = {'params': params, 'opt_state': tx.init(params), 'step': jnp.int32(0), 'rng': jax.random.key(0)}
  batch = {'angle': jnp.ones((1, 3)), 'force': jnp.zeros((1, 3, 2)), 'mask': jnp.ones((1, 3), bool)}
  new, _, telemetry = step(state, batch, jnp.float32(0.0), jnp.float32(1.0))
  # SGD at rate 1: the update is minus the gradient, so its size is the gradient's norm.
  assert float(telemetry['grad_norm']) == pytest.approx(abs(float(new['params']['w']) - 0.5), rel=1e-6)
  assert float(telemetry['param_norm']) == pytest.approx(abs(float(new['params']['w'])), rel=1e-6)


def _events(folder):
  """Every tensorboardX event of the files in `folder`, in file order (TFRecord framing)."""
  import struct
  from tensorboardX.proto import event_pb2
  out = []
  for f in sorted(pathlib.Path(folder).glob('events.out.tfevents.*')):
    data = f.read_bytes()
    i = 0
    while i < len(data):
      (n,) = struct.unpack('<Q', data[i:i + 8])
      e = event_pb2.Event()
      e.ParseFromString(data[i + 12:i + 12 + n])
      out.append(e)
      i += 12 + n + 4
  return out


def test_a_rerun_with_another_config_is_refused_and_changes_nothing(data_dir, tmp_path, capsys):
  run = tmp_path / 'run'
  training.train(experiment.resolve_config(_config(data_dir, epochs=1)), run)
  saved = (run / 'config.json').read_bytes()
  log = (run / 'metrics.jsonl').read_bytes()
  for field, value in (('seed', 1), ('optim.learning_rate', 0.1), ('model.shape_dense', 32)):
    c = _config(data_dir, epochs=1)
    section, _, name = field.rpartition('.')
    (c[section] if section else c)[name] = value
    with pytest.raises(ConfigError, match=field.replace('.', r'\.') + '.*new --workdir'):
      training.train(experiment.resolve_config(c), run, allow_changes=True)
    assert (run / 'config.json').read_bytes() == saved and (run / 'metrics.jsonl').read_bytes() == log
  more = experiment.resolve_config(_config(data_dir, epochs=2))
  with pytest.raises(ConfigError, match='train.epochs.*--allow_changes'):
    training.train(more, run)
  assert (run / 'config.json').read_bytes() == saved
  # A kill after an epoch's log line and before its checkpoint: the line is there, the checkpoint not.
  with open(run / 'metrics.jsonl', 'a') as f:
    f.write(json.dumps({'epoch': 2, 'step': 999, 'train_loss': 1.0}) + '\n{"epoch": 3, "st')
  first = json.loads(log.decode().splitlines()[-1])['step']
  assert not [e for e in _events(run / 'tensorboard') if e.HasField('session_log')]
  state, _ = training.train(more, run, allow_changes=True)
  lines = [json.loads(l) for l in (run / 'metrics.jsonl').read_text().splitlines()]
  assert [r['epoch'] for r in lines] == [1, 2] and lines[1]['step'] == int(state['step']) != 999
  # TensorBoard is told to hide the steps after the checkpoint the run resumed from, as the log is.
  starts = [e.step for e in _events(run / 'tensorboard')
            if e.HasField('session_log') and e.session_log.status == e.session_log.START]
  assert starts == [first + 1]
  assert json.loads((run / 'config.json').read_text())['train']['epochs'] == 2
  c = _config(data_dir, epochs=3)
  c.optim.schedule = 'warmup_cosine'
  with pytest.raises(ConfigError, match='new --workdir'):  # the schedule's length is part of the run
    training.train(experiment.resolve_config(c), run, allow_changes=True)


def test_options_added_later_keep_old_runs_resumable():
  old = ml_collections.ConfigDict({'data': {'dir': 'd'}, 'train': {'epochs': 1}})
  new = ml_collections.ConfigDict({'data': {'dir': 'd', 'train_sequences': 0}, 'train': {'epochs': 1}})
  assert training.config_differences(old, new) == {}
  new.data.train_sequences = 8  # the option switched on is a change
  assert training.config_differences(old, new) == {'data.train_sequences': (None, 8)}


def test_out_of_range_fields_and_a_dataset_of_another_size_are_refused(data_dir):
  for field, value in (('train.keep_checkpoints', -5), ('loss.alpha', -1.0), ('loss.beta', 0.0),
                       ('loss.alpha', float('nan'))):
    c = _config(data_dir)
    section, name = field.split('.')
    c[section][name] = value
    with pytest.raises(ConfigError, match=field):
      experiment.resolve_config(c)
  c = _config(data_dir)
  c.data.image_size = 32  # the tiny dataset is 16 px
  with pytest.raises(ConfigError, match='data.image_size: 32, but the dataset .* was prepared with 16'):
    experiment.load_data(experiment.resolve_config(c))


def test_strict_json_writes_null_for_non_finite_numbers():
  text = to_json({'mae': float('nan'), 'x': [1.0, float('inf')], 'ok': 0.5})
  assert json.loads(text) == {'mae': None, 'x': [1.0, None], 'ok': 0.5} and 'NaN' not in text


def test_nan_loss_stops_and_keeps_last_good_checkpoint(data_dir, tmp_path, capsys, monkeypatch):
  workdir = tmp_path / 'run'
  state, _ = training.train(experiment.resolve_config(_config(data_dir, epochs=1)), workdir)
  good = _leaves(state['params'])
  args = ['cforce.train', '--config', str(ROOT / 'experiments' / 'tiny.py:lstm_shape'),
          '--workdir', str(workdir), f'--config.data.dir={data_dir}', '--config.data.pad_multiple=40',
          '--config.train.epochs=2', '--allow_changes']
  make_step = training.make_train_step

  def poisoned(model, tx, config, **kwargs):  # the second epoch's loss weights become NaN
    step = make_step(model, tx, config, **kwargs)
    return lambda state, batch, alpha, beta: step(state, batch, alpha * jnp.nan, beta)

  monkeypatch.setattr(training, 'make_train_step', poisoned)
  capsys.readouterr()
  assert train.main(args) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err[-1].startswith('cforce: error: ') and 'loss is nan' in err[-1]
  assert f'last good checkpoint is step {int(state["step"])}' in err[-1]
  ckpts = checkpoint.Checkpoints(workdir)
  assert ckpts.latest_step() == int(state['step'])
  raw, _ = ckpts.restore_raw('latest')
  ckpts.close()
  for a, b in zip(_leaves(raw['params']), good):
    np.testing.assert_array_equal(a, b)


def test_checkpoint_from_another_model_is_refused(data_dir, tmp_path):
  from cforce.errors import CheckpointError
  workdir = tmp_path / 'run'
  training.train(experiment.resolve_config(_config(data_dir, epochs=1)), workdir)
  other = _config(data_dir, epochs=2)
  other.model.head = (12, 8)
  saved = (workdir / 'config.json').read_bytes()
  with pytest.raises(ConfigError, match='model.head.*new --workdir'):  # refused before anything is written
    training.train(experiment.resolve_config(other), workdir)
  assert (workdir / 'config.json').read_bytes() == saved
  (workdir / 'config.json').unlink()  # without its config, the checkpoint itself still refuses
  with pytest.raises(CheckpointError, match='another model'):
    training.train(experiment.resolve_config(other), workdir)


def test_unknown_config_key_is_one_line_exit_2(tmp_path):
  cmd = [sys.executable, '-m', 'cforce.train', '--config', str(ROOT / 'experiments' / 'tiny.py'),
         '--workdir', str(tmp_path / 'w'), '--config.loss.alpah=3']
  p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
  assert p.returncode == 2
  lines = p.stderr.strip().splitlines()
  assert len(lines) == 1, p.stderr
  assert lines[0].startswith('cforce: error: --config.loss.alpah') and 'alpha' in lines[0]
  assert not (tmp_path / 'w').exists()


# The paper's Table III: each network's loss and learning rate.
PAPER_LOSS_LR = {
    'lstm_shape': ('mae', 1e-3), 'lstm_flow': ('mae', 1e-3), 'lstm_concat': ('mae+msle', 1e-3),
    'lstm_mfn': ('mae+msle', 1e-4), 'gru_shape': ('mae', 1e-4), 'gru_flow': ('mae', 1e-4),
    'gru_concat': ('mae', 1e-4), 'transformer_shape': ('mae', 1e-4), 'transformer_flow': ('mae', 1e-4),
    'transformer_concat': ('mae+msle', 1e-4),
}


def test_paper_configs_read_like_table_iii():
  from cforce.models import estimator
  for name in estimator.NETWORKS:
    sys.modules.pop(name, None)
    c = __import__(name).get_config()
    loss, lr = PAPER_LOSS_LR[name]
    assert c.model.name == name and c.optim.learning_rate == lr
    assert c.loss.kind == 'mae' and c.loss.alpha == (10.0 if loss == 'mae+msle' else 0.0)
    assert c.loss.beta == 2.75 and c.optim.b1 == 0.9 and c.optim.b2 == 0.999
    assert c.model.backbone.depth == 101
  mfn = __import__('lstm_mfn').get_config()
  assert mfn.model.shape_layers == (512, 256, 64) and mfn.model.flow_layers == (256, 64)
  assert mfn.model.mfn.d_attention == 128 and mfn.model.mfn.d_mem == 32


def test_small_configs_keep_each_rows_network_and_loss():
  from cforce import configs
  from cforce.models import estimator
  sys.modules.pop('small', None)
  small = __import__('small')
  for name in estimator.NETWORKS:
    c, paper = small.get_config(name), configs.base(name)
    for field in ('modalities', 'temporal', 'fusion'):
      assert c.model[field] == paper.model[field]
    assert c.loss.to_dict() == paper.loss.to_dict()
    sees_shape = 'shape' in c.model.modalities
    assert c.model.use_geometry == c.model.geometry_history == c.model.geometry_skip == sees_shape
    assert c.data.image_size == 32 and c.train.steps == 1000
    model = estimator.build(experiment.resolve_config(c).model)  # every row builds at these sizes
    assert model is not None


def test_cross_validation_folds(data_dir, tmp_path):
  c = _config(data_dir, epochs=1)
  c.data.num_folds = 2
  summary = training.train_folds(c, tmp_path / 'cv')
  assert [r['fold'] for r in summary['folds']] == [0, 1]
  maes = np.array([r['mae'] for r in summary['folds']])
  assert summary['mae']['mean'] == pytest.approx(maes.mean())
  assert summary['mae']['std'] == pytest.approx(maes.std(ddof=1))
  assert json.loads((tmp_path / 'cv' / 'cv.json').read_text()) == summary
  tested = [json.loads((tmp_path / 'cv' / f'fold{k}' / 'eval' / 'metrics.json').read_text())['sequences']
            for k in range(2)]
  assert sorted(s for t in tested for s in t) == [f'seq{i:03d}' for i in range(12)]
  # A rerun reads the finished folds (their logs need not be there) instead of training them again.
  (tmp_path / 'cv' / 'fold1' / 'metrics.jsonl').rename(tmp_path / 'moved')
  again = training.train_folds(c, tmp_path / 'cv')
  assert again['folds'] == summary['folds'] and not (tmp_path / 'cv' / 'fold1' / 'metrics.jsonl').exists()
  # A row an earlier evaluation wrote is evaluated again, not trained: the same figures, this version.
  old = json.loads((tmp_path / 'cv' / 'cv.json').read_text())
  del old['folds'][1]['evaluation']
  old['folds'][1]['mae'] = -1.0
  (tmp_path / 'cv' / 'cv.json').write_text(json.dumps(old))
  redone = training.train_folds(c, tmp_path / 'cv')
  assert redone['folds'][1]['evaluation'] == evaluation.VERSION and not (tmp_path / 'cv' / 'fold1' / 'metrics.jsonl').exists()
  assert redone['folds'][1]['mae'] == pytest.approx(summary['folds'][1]['mae'], rel=1e-6)
  assert redone['folds'][0] == summary['folds'][0]
  # Another interval is fitted after training: every fold is evaluated again with it, not trained.
  c.interval.method = 'constant'
  (tmp_path / 'cv' / 'fold0' / 'metrics.jsonl').rename(tmp_path / 'moved0')
  other = training.train_folds(c, tmp_path / 'cv')
  assert [r['mae'] for r in other['folds']] == pytest.approx([r['mae'] for r in summary['folds']], rel=1e-6)
  for k in range(2):
    assert not (tmp_path / 'cv' / f'fold{k}' / 'metrics.jsonl').exists()
    assert checkpoint.load_config(tmp_path / 'cv' / f'fold{k}').interval.method == 'constant'
    assert json.loads((tmp_path / 'cv' / f'fold{k}' / 'calibration.json').read_text())['intervals']['method'] == 'constant'
  c.data.num_folds = 2
  only = training.train_folds(c, tmp_path / 'cv', folds=[0])
  assert only['folds'] == other['folds'][:1]


def test_fine_tuned_backbone_trains_from_images(data_dir, tmp_path):
  from cforce.models import convert, resnet
  config = _config(data_dir)
  config.model.backbone.frozen = False
  # Converted weights for the shape stream: they must land under shape_backbone.
  net = resnet.ResNet(depth=18, variant='keras', in_channels=3, width=4)
  variables = jax.device_get(net.init(jax.random.PRNGKey(7), np.zeros((1, 16, 16, 3), np.float32)))
  config.model.backbone.weights = str(convert.save_converted(variables, tmp_path / 'w', depth=18,
                                                             variant='keras'))
  config = experiment.resolve_config(config)
  data = experiment.load_data(config)
  assert data.prepare is not None and data.items[0]['shape'].dtype == np.uint8
  model, tx = experiment.build_model(config), training.make_optimizer(config, 100)
  _, it = experiment.batches_of(data, data.split.train[:2], config)
  batch = next(it)
  assert batch['shape'].shape[2:] == (16, 16, 3)
  state = training.init_state(config, model, tx, batch)
  for a, b in zip(_leaves(state['params']['shape_backbone']), _leaves(variables['params'])):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(_leaves(state['model_state']['batch_stats']['shape_backbone']),
                  _leaves(variables['batch_stats'])):
    np.testing.assert_array_equal(a, b)
  before = _leaves(state['params']['shape_backbone'])
  step = jax.jit(training.make_train_step(model, tx, config), donate_argnums=0)
  state, loss = step(state, batch, jnp.float32(0.0), jnp.float32(2.75))
  assert np.isfinite(float(loss))
  after = _leaves(state['params']['shape_backbone'])
  assert any(not np.array_equal(a, b) for a, b in zip(before, after))  # the backbone is trained


def test_input_statistics_use_training_frames_only():
  from cforce.data import pipeline
  items = [{'angle': np.array([10.0, 30.0]), 'force': np.array([[0.1, -0.2], [0.3, -0.2]]),
            'shape': np.array([[1.0, 5.0], [3.0, 5.0]])},
           {'angle': np.array([50.0]), 'force': np.array([[0.5, -0.2]]), 'shape': np.array([[5.0, 5.0]])},
           {'angle': np.array([900.0]), 'force': np.array([[9.0, 9.0]]), 'shape': np.array([[100.0, 7.0]])}]
  s = pipeline.input_statistics(items, [0, 1], ['shape'])
  a = np.deg2rad([10.0, 30.0, 50.0])
  np.testing.assert_allclose([s['angle_mean'], s['angle_std']], [a.mean(), a.std()], rtol=1e-6)
  np.testing.assert_allclose(s['force_mean'], [0.3, -0.2], rtol=1e-6)
  np.testing.assert_allclose(s['force_std'], [np.std([0.1, 0.3, 0.5]), 1.0], rtol=1e-6)  # constant → 1
  np.testing.assert_allclose(s['shape_mean'], [3.0, 5.0], rtol=1e-6)
  np.testing.assert_allclose(s['shape_std'], [np.std([1.0, 3.0, 5.0]), 1.0], rtol=1e-6)


def test_statistics_live_in_the_checkpointed_variables(data_dir):
  """The training split's statistics replace the identity, shift the output by force_mean and scale it
  by force_std, and standardize=False leaves the identity."""
  config = experiment.resolve_config(_config(data_dir))
  data = experiment.load_data(config)
  stats = experiment.data_statistics(data, config)
  assert set(stats) == {'angle_mean', 'angle_std', 'force_mean', 'force_std', 'shape_mean', 'shape_std'}
  model, tx = experiment.build_model(config), training.make_optimizer(config, 100)
  _, it = experiment.batches_of(data, data.split.train[:2], config)
  batch = next(it)
  state = training.init_state(config, model, tx, batch, stats)
  for k, v in stats.items():
    np.testing.assert_array_equal(state['model_state']['stats'][k], v)
  predict = jax.jit(experiment.make_predict(model, config))
  pred = np.asarray(predict(experiment.variables_of(state), batch))
  ident = jax.tree_util.tree_map(lambda x: x, experiment.variables_of(state))
  ident['stats'] = dict(ident['stats'], force_mean=jnp.zeros(2), force_std=jnp.ones(2))
  raw = np.asarray(predict(ident, batch))
  m = batch['mask']
  np.testing.assert_allclose(pred[m], stats['force_mean'] + stats['force_std'] * raw[m], rtol=1e-5, atol=1e-7)
  config.model.standardize = False
  assert experiment.data_statistics(data, config) is None


def test_statistics_of_a_flow_only_network_and_of_geometry_history(data_dir):
  """A network reads only its own statistics: a flow-only network no tip angle's; with
  model.geometry_history the moments and angle enter as their causal history's statistics."""
  config = experiment.resolve_config(_config(data_dir, network='lstm_flow'))
  data = experiment.load_data(config)
  model, tx = experiment.build_model(config), training.make_optimizer(config, 100)
  batch = next(experiment.batches_of(data, data.split.train[:2], config)[1])
  state = training.init_state(config, model, tx, batch, experiment.data_statistics(data, config))
  assert set(state['model_state']['stats']) == {'force_mean', 'force_std', 'flow_mean', 'flow_std'}

  config = experiment.resolve_config(_config(data_dir))
  config.model.use_geometry = config.model.geometry_history = config.model.geometry_skip = True
  data = experiment.load_data(config)
  stats = experiment.data_statistics(data, config)
  model = experiment.build_model(config)
  batch = next(experiment.batches_of(data, data.split.train[:2], config)[1])
  state = training.init_state(config, model, tx, batch, stats)
  kept = state['model_state']['stats']
  assert set(kept) == {'force_mean', 'force_std', 'shape_mean', 'shape_std', 'history_mean', 'history_std'}
  assert kept['history_mean'].shape == (49,)
  want = np.concatenate([history.causal_history(np.concatenate(
      [moments.shape_moments(data.examples[i]['shape']), np.deg2rad(data.examples[i]['angle'])[:, None]], 1))
      for i in data.split.train])
  np.testing.assert_allclose(kept['history_mean'], want.mean(0), rtol=1e-4, atol=1e-6)
  assert 'geometry_skip' in state['params']
  pred = np.asarray(jax.jit(experiment.make_predict(model, config))(experiment.variables_of(state), batch))
  assert np.all(np.isfinite(pred))


def test_warmup_cosine_schedule():
  c = _config('unused')
  c.optim.schedule, c.optim.learning_rate, c.optim.warmup_steps = 'warmup_cosine', 1e-2, 10
  lr = training.schedule(c, 110)
  assert float(lr(0)) == 0.0 and abs(float(lr(10)) - 1e-2) < 1e-9
  assert abs(float(lr(60)) - 5e-3) < 1e-6 and float(lr(110)) < 1e-9
  c.optim.schedule = 'constant'
  assert float(training.schedule(c, 110)(77)) == 1e-2


def test_random_windows_are_refused_with_geometry_history():
  c = _config('unused')
  c.model.geometry_history, c.train.window = True, 16
  with pytest.raises(ConfigError, match='train.window'):
    experiment.resolve_config(c)


def test_steps_set_the_duration():
  c = _config('unused')
  c.train.batch_size, c.train.epochs = 4, 3
  assert training.duration(c, 10) == (3, 3)
  c.train.steps = 20
  assert training.duration(c, 10) == (7, 3)  # 20 steps of 3 per epoch, rounded up to whole epochs


def test_early_stopping_bookkeeping_is_a_host_function():
  """update_progress: an improvement resets the count; otherwise the epochs since the last
  validation add up, and patience ends the run; patience 0 never does."""
  p = training.new_progress()
  p, improved = training.update_progress(p, 0.5, 2, patience=3)
  assert improved and p == {'epoch': 2, 'epoch_logged': 2, 'best_val': 0.5, 'bad_epochs': 0, 'stopped': False}
  p, improved = training.update_progress(p, 0.6, 4, patience=3)
  assert not improved and p['bad_epochs'] == 2 and not p['stopped'] and p['best_val'] == 0.5
  p, _ = training.update_progress(p, 0.7, 5, patience=3)
  assert p['bad_epochs'] == 3 and p['stopped']
  q, _ = training.update_progress({**p, 'stopped': False}, 0.9, 9, patience=0)
  assert not q['stopped']


def test_the_linear_path_starts_at_the_ridge_fit(data_dir):
  """model.geometry_skip_init='ridge': the linear path's start, applied to the standardised history
  and un-standardised, predicts what `baselines.fit_ridge` on the raw history predicts (the ridge
  model standardises its inputs itself, so the two are the same model), and init_state puts it in
  place; 'random' leaves Flax's initialiser."""
  from cforce import baselines  # pylint: disable=g-import-not-at-top
  config = experiment.resolve_config(_config(data_dir))
  config.model.use_geometry = config.model.geometry_history = config.model.geometry_skip = True
  config.model.geometry_skip_init = 'ridge'
  data = experiment.load_data(config)
  stats = experiment.data_statistics(data, config)
  start = experiment.linear_start(data, config, stats)
  raw = [history.causal_history(np.concatenate([moments.shape_moments(data.examples[i]['shape']),
                                                np.deg2rad(data.examples[i]['angle'])[:, None]], 1).astype(np.float64))
         for i in data.split.train]
  ridge = baselines.fit_ridge(raw, [data.examples[i]['force'] for i in data.split.train])
  x = np.concatenate(raw)
  ours = stats['force_mean'] + stats['force_std'] * (((x - stats['history_mean']) / stats['history_std']) @ start['kernel']
                                                      + start['bias'])
  np.testing.assert_allclose(ours, ridge.predict(x), rtol=1e-4, atol=1e-5)
  model, tx = experiment.build_model(config), training.make_optimizer(config, 100)
  batch = next(experiment.batches_of(data, data.split.train[:2], config)[1])
  state = training.init_state(config, model, tx, batch, stats, start)
  np.testing.assert_array_equal(state['params']['geometry_skip']['kernel'], start['kernel'])
  config.model.geometry_skip_init = 'random'
  assert experiment.linear_start(data, config, stats) is None


def test_a_run_starts_from_another_runs_parameters(data_dir, tmp_path, capsys):
  """train.init_from: with a negligible learning rate the new run is the source network (same parameters,
  same statistics, same predictions); 'data' statistics are this run's; another network is refused."""
  src = tmp_path / 'src'
  training.train(experiment.resolve_config(_config(data_dir, epochs=2)), src)
  c = _config(data_dir, epochs=1)
  c.train.init_from, c.optim.learning_rate = str(src), 1e-12
  state, _ = training.train(experiment.resolve_config(c), tmp_path / 'tuned')
  assert f'starting from {src}' in capsys.readouterr().err
  raw, _ = checkpoint.Checkpoints(src).restore_raw('best')
  for a, b in zip(_leaves(state['params']), _leaves(raw['params'])):
    np.testing.assert_allclose(a, b, atol=1e-8)
  for a, b in zip(_leaves(state['model_state']['stats']), _leaves(raw['model_state']['stats'])):
    np.testing.assert_array_equal(a, b)

  c.train.init_stats, c.data.train_sequences = 'data', 3
  config = experiment.resolve_config(c)
  state, _ = training.train(config, tmp_path / 'restat')
  want = experiment.data_statistics(experiment.load_data(config), config)
  got = state['model_state']['stats']
  np.testing.assert_allclose(np.asarray(got['angle_mean']), want['angle_mean'], rtol=1e-6)
  assert not np.allclose(np.asarray(got['angle_mean']), np.asarray(raw['model_state']['stats']['angle_mean']))

  other = _config(data_dir, epochs=1, network='lstm_flow')
  other.train.init_from = str(src)
  with pytest.raises(checkpoint.CheckpointError, match='another model'):
    training.train(experiment.resolve_config(other), tmp_path / 'other')
  c.seed = 5
  with pytest.raises(ConfigError, match='use --config.seed=0'):
    training.train(experiment.resolve_config(c), tmp_path / 'seeded')


def test_fine_tuning_can_refit_the_linear_path_on_the_new_recordings(data_dir, tmp_path):
  """train.init_linear=refit: the linear path starts at the ridge fit of this run's training split under
  the source's statistics; everything else is the source's. Without a linear path it is refused."""

  def geometric(epochs):
    c = _config(data_dir, epochs=epochs)
    c.model.use_geometry = c.model.geometry_history = c.model.geometry_skip = True
    c.model.geometry_skip_init = 'ridge'
    return c

  src = tmp_path / 'src'
  training.train(experiment.resolve_config(geometric(1)), src)
  c = geometric(1)
  c.train.init_from, c.train.init_linear, c.optim.learning_rate = str(src), 'refit', 1e-12
  c.data.train_sequences = 3
  config = experiment.resolve_config(c)
  state, _ = training.train(config, tmp_path / 'refit')
  raw, _ = checkpoint.Checkpoints(src).restore_raw('best')
  source_stats = {k: np.asarray(v) for k, v in raw['model_state']['stats'].items()}
  want = experiment.linear_start(experiment.load_data(config), config, source_stats,
                                 prior={k: np.asarray(v) for k, v in raw['params']['geometry_skip'].items()})
  got = state['params']['geometry_skip']
  np.testing.assert_allclose(np.asarray(got['kernel']), want['kernel'], atol=1e-6)
  assert not np.allclose(np.asarray(got['kernel']), np.asarray(raw['params']['geometry_skip']['kernel']), atol=1e-4)
  # One training sequence supports no grouped CV of the change: the source's path stays.
  c.data.train_sequences = 1
  one = experiment.resolve_config(c)
  prior = {k: np.asarray(v) for k, v in raw['params']['geometry_skip'].items()}
  kept = experiment.linear_start(experiment.load_data(one), one, source_stats, prior=prior)
  np.testing.assert_array_equal(kept['kernel'], prior['kernel'])
  for name in state['params']:
    if name != 'geometry_skip':
      for a, b in zip(_leaves(state['params'][name]), _leaves(raw['params'][name])):
        np.testing.assert_allclose(a, b, atol=1e-8)
  plain = _config(data_dir, epochs=1)
  plain.train.init_from, plain.train.init_linear = str(src), 'refit'
  plain.model.use_geometry = plain.model.geometry_history = True  # same network, no linear path
  with pytest.raises((ConfigError, checkpoint.CheckpointError)):
    training.train(experiment.resolve_config(plain), tmp_path / 'plain')
