"""cforce.stream: a network fed one step at a time (its recurrent state, MFN memory, geometry history
and transformer cache carried between calls) computes what the offline network computes, and a
recording streamed frame by frame through the command gives the forces cforce.evaluate gives."""

import jax
import numpy as np
import pytest

from cforce.models import estimator
from cforce.models import resnet

T_STREAM = 9
FAST = {'xla_backend_optimization_level': 0}  # tiny networks run a few times: compiling dominates


IMAGE = 16  # end-to-end networks read (B, T, 16, 16, C) images


def _config(name, frozen=True):
  cfg = estimator.default_model_config(name)
  small = lambda v: max(2, v // 64)
  cfg.backbone.depth, cfg.backbone.width, cfg.backbone.frozen = 18, 8 if frozen else 2, frozen
  cfg.flow_stack = 2
  cfg.shape_dense, cfg.flow_dense = small(cfg.shape_dense), small(cfg.flow_dense)
  cfg.shape_layers = tuple(small(v) for v in cfg.shape_layers)
  cfg.flow_layers = tuple(small(v) for v in cfg.flow_layers)
  cfg.head = tuple(small(v) for v in cfg.head)
  if 'shape' in cfg.modalities:
    cfg.use_geometry = cfg.geometry_history = cfg.geometry_skip = True
    if cfg.temporal == 'transformer':
      cfg.shape_dense = 7  # d_model 7 + 49
  return cfg


def _inputs(cfg, t, seed=0):
  rng = np.random.default_rng(seed)
  inputs = {'angle': rng.uniform(-30, 30, (2, t)).astype(np.float32),
            'geometry': rng.normal(size=(2, t, 6)).astype(np.float32)}
  for m in cfg.modalities:
    if cfg.backbone.frozen:
      inputs[m] = rng.normal(size=(2, t, resnet.feature_dim(18, 8))).astype(np.float32)
    else:
      channels = 3 if m == 'shape' else 2 * cfg.flow_stack
      inputs[m] = rng.normal(size=(2, t, IMAGE, IMAGE, channels)).astype(np.float32)
  return inputs


def _variables(net, inputs, mask, seed=1):
  """Random variables of `net`'s shapes, drawn with NumPy from `jax.eval_shape` of its init so that
  no initialiser is compiled: fan-in-scaled normal weights, small biases, batch-norm scales near 1,
  and non-trivial running and standardisation statistics (so both are exercised)."""
  shapes = jax.eval_shape(lambda x: net.init(jax.random.key(seed), x, mask), inputs)
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = jax.tree_util.keystr(path[-1:])
    if path[0].key in ('stats', 'batch_stats') and 'mean' not in name:
      x = rng.uniform(0.5, 1.5, leaf.shape)  # standard deviations, variances
    elif 'mean' in name or 'bias' in name or leaf.ndim < 2:
      x = (1.0 if 'scale' in name else 0.0) + 0.1 * rng.normal(size=leaf.shape)
    else:
      x = rng.normal(size=leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
    return np.asarray(x, leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, shapes)


def _stream(net, variables, inputs, t):
  mask = np.ones((2, 1), bool)
  first = {k: v[:, :1] for k, v in inputs.items()}
  carry = jax.jit(lambda x: net.init(jax.random.key(0), x, mask)['carry'], compiler_options=FAST)(first)
  step = jax.jit(lambda v, c, x: net.apply({**v, 'carry': c}, x, mask, mutable=['carry']), compiler_options=FAST)
  out = []
  for k in range(t):
    y, c = step(variables, carry, {n: v[:, k:k + 1] for n, v in inputs.items()})
    carry = c['carry']
    out.append(np.asarray(y))
  return np.concatenate(out, axis=1)


@pytest.mark.parametrize('frozen', [True, False], ids=['frozen', 'end_to_end'])
@pytest.mark.parametrize('name', estimator.NETWORKS)
def test_streamed_network_equals_the_offline_network(name, frozen):
  cfg = _config(name, frozen)
  offline, streamed = estimator.build(cfg), estimator.build(cfg, streaming=True)
  inputs = _inputs(cfg, T_STREAM)
  mask = np.ones((2, T_STREAM), bool)
  variables = _variables(offline, inputs, mask)
  want = np.asarray(jax.jit(lambda v, x: offline.apply(v, x, mask), compiler_options=FAST)(variables, inputs))
  got = _stream(streamed, variables, inputs, T_STREAM)
  np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
  assert np.abs(want).max() > 1e-2


def test_streamed_transformer_sees_a_bounded_window():
  cfg = _config('transformer_flow')
  cfg.transformer.stream_window = 3
  offline, streamed = estimator.build(cfg), estimator.build(cfg, streaming=True)
  inputs = _inputs(cfg, T_STREAM)
  mask = np.ones((2, T_STREAM), bool)
  variables = _variables(offline, inputs, mask)
  want = np.asarray(jax.jit(lambda v, x: offline.apply(v, x, mask), compiler_options=FAST)(variables, inputs))
  got = _stream(streamed, variables, inputs, T_STREAM)
  np.testing.assert_allclose(got[:, :4], want[:, :4], atol=1e-5)  # ≤ window + 1 steps: exact
  assert np.abs(got[:, 4:] - want[:, 4:]).max() > 1e-4                # later: the window only
  cfg.transformer.causal = False
  with pytest.raises(Exception, match='model.transformer.causal'):
    estimator.build(cfg, streaming=True)


# --------------------------------------------------------------------------------------------------
# End to end: recordings through the command equal cforce.evaluate's predictions.

import csv  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

from cforce import evaluation  # noqa: E402
from cforce import stream  # noqa: E402
from cforce import streaming  # noqa: E402
from cforce import training  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'experiments'))
import tiny  # noqa: E402  pylint: disable=g-import-not-at-top,wrong-import-position


@pytest.fixture(scope='module')
def recordings(simulated_small):
  return simulated_small


def _train(root, runs, network, frozen=True, val_fraction=0.0, **model):
  c = tiny.get_config(network)
  c.data.raw_dir, c.data.dir = str(root / 'raw'), str(root / 'prepared')
  c.data.pad_multiple, c.data.val_fraction = 48, val_fraction
  c.train.epochs, c.train.batch_size = 1, 4
  c.model.backbone.frozen = frozen
  for k, v in model.items():
    c.model[k] = v
  run = runs / network
  training.train(c, run)
  return run, evaluation.evaluate(run, checkpoint='latest', split='test')


@pytest.fixture(scope='module')
def runs(recordings, tmp_path_factory):
  """A frozen-feature MFN reading the links without the moments (the small preset's), with the
  geometry's history and a validation sequence to calibrate its interval on, and a GRU concat network (both streams, no geometry) without one. An end-to-end
  network streams its images the same way; its stepwise equality is tested above."""
  out = tmp_path_factory.mktemp('stream-runs')
  return {'lstm_mfn': _train(recordings, out, 'lstm_mfn', val_fraction=0.34, use_geometry=True, use_links=True,
                             use_moments=False, geometry_history=True, geometry_skip=True),
          'gru_concat': _train(recordings, out, 'gru_concat')}


def _streamed(run, rec, out):
  assert stream.main(['cforce.stream', '--workdir', str(run), '--checkpoint', 'latest',
                      '--recording', str(rec), '--out', str(out)]) == 0
  return np.array([[float(r['fx']), float(r['fz'])] for r in csv.DictReader(open(out))])


def _offline(run, name):
  rows = [r for r in csv.DictReader(open(run / 'eval' / 'predictions.csv')) if r['sequence'] == name]
  return np.array([[float(r['fx_pred']), float(r['fz_pred'])] for r in rows])


@pytest.mark.parametrize('network', ['lstm_mfn', 'gru_concat'])
def test_streaming_a_recording_equals_evaluate(recordings, runs, tmp_path, network):
  run, metrics = runs[network]
  assert (run / streaming.PREPROCESS_FILE).is_file()
  for name in metrics['sequences']:
    got = _streamed(run, recordings / 'raw' / name, tmp_path / f'{name}.csv')
    want = _offline(run, name)
    assert got.shape == want.shape and len(got) > 10
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_streamed_intervals_and_scores_equal_evaluate(recordings, runs, tmp_path, capsys):
  run, metrics = runs['lstm_mfn']
  assert metrics['interval']['calibration_sequences'] and 'ood' in metrics
  name = metrics['sequences'][0]
  out = tmp_path / 'f.csv'
  assert stream.main(['cforce.stream', '--workdir', str(run), '--checkpoint', 'latest',
                      '--recording', str(recordings / 'raw' / name), '--out', str(out)]) == 0
  assert 'no intervals' not in capsys.readouterr().err
  got = list(csv.DictReader(open(out)))
  want = [r for r in csv.DictReader(open(run / 'eval' / 'predictions.csv')) if r['sequence'] == name]
  cols = list(evaluation.INTERVAL_COLUMNS) + ['ood']
  np.testing.assert_allclose([[float(r[c]) for c in cols] for r in got],
                             [[float(r[c]) for c in cols] for r in want], atol=2e-4)
  lo, hi = (np.array([[float(r[f'f{a}_{k}']) for a in 'xz'] for r in got]) for k in ('lo', 'hi'))
  f = np.array([[float(r['fx']), float(r['fz'])] for r in got])
  assert np.all(lo < f) and np.all(f < hi)
  assert {r['flag'] for r in got} <= {'', *streaming.FLAGS}


def test_a_knocked_camera_is_flagged_unlike_training(recordings, runs):
  """Frames shifted by a fifth of the image from the middle of a recording on: the score rises far
  above the recording's own first frames, and the stream flags them."""
  import cv2  # pylint: disable=g-import-not-at-top
  from cforce.data import recording as recording_lib  # pylint: disable=g-import-not-at-top
  run, metrics = runs['lstm_mfn']
  loaded = streaming.load_run(run, 'latest')
  rec = recording_lib.load_recording(recordings / 'raw' / metrics['sequences'][0])
  h, w = rec.frames.shape[1:3]
  half = len(rec.frames) // 2
  shift = np.float32([[1, 0, 0.2 * w], [0, 1, 0.1 * h]])
  frames = [f if t < half else cv2.warpAffine(f, shift, (w, h), borderMode=cv2.BORDER_REPLICATE)
            for t, f in enumerate(rec.frames)]
  scores, flags = streaming.ood_scores(loaded, frames, rec.meta, background=rec.background, name=rec.name)
  assert min(scores[half + 1:]) > max(scores[1:half]), scores
  assert all(flags[half + 1:]) and not any(flags[1:half]), flags


def test_a_run_without_calibration_sequences_streams_without_intervals(recordings, runs, tmp_path, capsys):
  run, metrics = runs['gru_concat']
  assert 'interval' not in metrics
  out = tmp_path / 'f.csv'
  assert stream.main(['cforce.stream', '--workdir', str(run), '--checkpoint', 'latest',
                      '--recording', str(recordings / 'raw' / metrics['sequences'][0]), '--out', str(out)]) == 0
  assert 'no validation sequences to calibrate an interval on' in capsys.readouterr().err
  rows = list(csv.DictReader(open(out)))
  assert rows[0]['fx_lo'] == '' and float(rows[0]['ood']) >= 0  # the score needs no calibration sequences


def test_frames_of_another_size_than_training_are_refused(runs):
  loaded = streaming.load_run(runs['lstm_mfn'][0], 'latest')
  (h, w), = loaded.calibration['frame_sizes']
  meta = {'tissue_angle_deg': -20.0, 'mm_per_px': 0.1}
  with pytest.raises(streaming.RecordingError, match=f'is {w // 2}x{h // 2}, but .* was trained on {w}x{h} frames'):
    streaming.init(loaded, np.zeros((h // 2, w // 2, 3), np.uint8), meta)
  state = streaming.init(loaded, np.zeros((h, w, 3), np.uint8), meta)
  with pytest.raises(streaming.RecordingError, match='the stream started with'):
    streaming.step(loaded, state, np.zeros((h - 8, w, 3), np.uint8))
  with pytest.raises(streaming.RecordingError, match='the background plate'):
    streaming.init(loaded, np.zeros((h, w, 3), np.uint8), meta, background=np.zeros((h, w - 2, 3), np.uint8))


def test_a_plate_from_the_first_frames_or_a_file(tmp_path):
  import types  # pylint: disable=g-import-not-at-top
  import cv2  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  frames = [(0.1 * t, rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)) for t in range(7)]
  args = types.SimpleNamespace(background=None, background_frames=3)
  plate, rest = stream._plate(args, iter(frames))  # pylint: disable=protected-access
  np.testing.assert_array_equal(plate, np.median(np.stack([f for _, f in frames[:3]]), 0).round())
  assert [t for t, _ in rest] == [0.1 * t for t in range(3, 7)]  # the plate's frames are not estimated
  cv2.imwrite(str(tmp_path / 'plate.png'), frames[0][1][..., ::-1])
  args = types.SimpleNamespace(background=str(tmp_path / 'plate.png'), background_frames=0)
  plate, _ = stream._plate(args, iter(frames))  # pylint: disable=protected-access
  np.testing.assert_array_equal(plate, frames[0][1])
  args.background_frames = 2
  with pytest.raises(stream.ConfigError, match='give one of them'):
    stream._plate(args, iter(frames))  # pylint: disable=protected-access
  args = types.SimpleNamespace(background=None, background_frames=9)
  with pytest.raises(stream.ConfigError, match='has only 7 frames'):
    stream._plate(args, iter(frames))  # pylint: disable=protected-access


def test_stream_errors_are_one_line(recordings, runs, tmp_path, capsys):
  rec = recordings / 'raw' / 'seq_0000'
  (tmp_path / 'empty').mkdir()
  assert stream.main(['cforce.stream', '--workdir', str(tmp_path / 'empty'), '--recording', str(rec)]) == 2
  assert 'no saved config' in capsys.readouterr().err
  run, _ = runs['lstm_mfn']
  assert stream.main(['cforce.stream', '--workdir', str(run), '--camera', '9', '--tissue_angle', '-20',
                      '--mm_per_px', '0.1']) == 2
  assert 'camera 9: cannot be opened' in capsys.readouterr().err
  assert stream.main(['cforce.stream', '--workdir', str(run), '--camera', '9']) == 2
  assert 'rig geometry' in capsys.readouterr().err
  assert stream.main(['cforce.stream', '--workdir', str(run), '--recording', str(rec), '--background_frames',
                      '3']) == 2
  assert 'a recording brings its own background.png' in capsys.readouterr().err


def test_annotated_video_and_plot(recordings, runs, tmp_path, monkeypatch, capsys):
  import cv2  # pylint: disable=g-import-not-at-top
  run, _ = runs['lstm_mfn']
  monkeypatch.delenv('DISPLAY', raising=False)
  monkeypatch.delenv('WAYLAND_DISPLAY', raising=False)
  monkeypatch.setattr(sys, 'platform', 'linux')
  rec = recordings / 'raw' / 'seq_0001'
  video = tmp_path / 'annotated.mp4'
  assert stream.main(['cforce.stream', '--workdir', str(run), '--checkpoint', 'latest', '--recording',
                      str(rec), '--out', str(tmp_path / 'f.csv'), '--video_out', str(video), '--plot']) == 0
  assert 'no display here' in capsys.readouterr().err
  cap = cv2.VideoCapture(str(video))
  frames = 0
  while cap.read()[0]:
    frames += 1
  assert frames == len(list(csv.DictReader(open(tmp_path / 'f.csv')))) > 10

  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use('Agg')
  plot = stream._live_plot(every=2)  # pylint: disable=protected-access
  for t in range(6):
    plot(0.1 * t, np.array([0.01 * t, -0.02 * t]))
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  line = plt.gcf().axes[0].lines[1]
  np.testing.assert_allclose(line.get_ydata()[-1], -0.1)
  plt.close('all')


def test_evaluating_on_other_recordings_matches_the_same_sequences_as_a_split(recordings, runs, tmp_path):
  """`cforce.evaluate --data DIR`: the run's test recordings in a folder of their own give the test
  split's numbers, baselines fitted on the run's training split included, in DIR's own output."""
  run, metrics = runs['lstm_mfn']
  lab = tmp_path / 'lab'
  lab.mkdir()
  for name in metrics['sequences']:
    (lab / name).symlink_to(recordings / 'raw' / name, target_is_directory=True)
  before = (run / 'eval' / 'metrics.json').read_text()
  m = evaluation.evaluate(run, checkpoint='latest', on=lab)
  assert m['split'] == 'external' and m['data'] == str(lab)
  assert sorted(m['sequences']) == sorted(metrics['sequences'])
  assert m['mae'] == pytest.approx(metrics['mae'], rel=1e-5)
  for b in ('median', 'ridge', 'oracle', 'noise_floor'):
    assert m['baselines'][b]['mae'] == pytest.approx(metrics['baselines'][b]['mae'], rel=1e-5)
  assert (run / 'eval-lab' / 'metrics.json').is_file() and (run / 'eval-lab' / 'predictions.csv').is_file()
  assert (run / 'eval' / 'metrics.json').read_text() == before
  with pytest.raises(stream.ConfigError, match="no recordings"):
    evaluation.evaluate(run, checkpoint='latest', on=tmp_path / 'empty')
