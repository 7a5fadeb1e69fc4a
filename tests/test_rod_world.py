"""The rod world as a whole (cforce.data.rod): what it writes is a recording like any other, the same
seed writes the same bytes, and its ground truth is consistent with its frames and the format's
force convention. Its physics and its renderer have tests of their own (test_rod_mechanics.py,
test_rod_render.py)."""

import hashlib
import json
import pathlib

import numpy as np
import pytest

pytest.importorskip('elastica')
pytest.importorskip('mitsuba')

from cforce import baselines  # noqa: E402
from cforce.data import recording  # noqa: E402
from cforce.data import worlds  # noqa: E402
from cforce.errors import ConfigError  # noqa: E402


def _digest(folder: pathlib.Path) -> dict[str, str]:
  return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
          for p in sorted(folder.rglob('*')) if p.is_file()}


@pytest.fixture(scope='module')
def rod_dataset(tmp_path_factory):
  out = tmp_path_factory.mktemp('rod') / 'raw'
  stats = worlds.simulate_dataset(out, 2, seed=7, preset='tiny', progress=False, world='rod')
  return out, stats


def test_same_seed_writes_the_same_bytes(rod_dataset, tmp_path):
  out, stats = rod_dataset
  assert stats['world'] == 'rod' and stats['num_sequences'] == 2
  again = tmp_path / 'raw'
  worlds.simulate_dataset(again, 2, seed=7, preset='tiny', progress=False, world='rod')
  assert _digest(out) == _digest(again)


def test_recordings_are_valid_and_carry_the_centerline(rod_dataset, capsys):
  out, _ = rod_dataset
  assert recording.main([str(out)]) == 0
  assert len(capsys.readouterr().out.splitlines()) == 2
  for path in recording.list_recordings(out):
    rec = recording.load_recording(path)
    meta = rec.meta
    assert meta['source'] == 'cforce.data.rod' and meta['world'] == 'rod'
    assert rec.frames.shape[1:] == (480, 640, 3) and rec.background.shape == (480, 640, 3)
    truth = rec.truth
    t = rec.num_frames
    assert truth['centerline_mm'].shape[0] == t and truth['centerline_mm'].shape[2] == 2
    assert truth['centerline_px'].shape == truth['centerline_mm'].shape
    assert 'q' not in truth  # no joints: its oracle is the centerline's
    # The tip in the image is the centerline's last point, and it lies in the catheter's mask.
    np.testing.assert_allclose(truth['tip_xy_px'], truth['centerline_px'][:, -1], atol=1e-3)
    assert (truth['electrode_mask'] <= truth['mask']).all() and truth['electrode_mask'].any(axis=(1, 2)).all()
    # Where the catheter is, the frame differs from the empty plate.
    diff = np.abs(rec.frames.astype(int) - rec.background.astype(int)).sum(-1)
    assert diff[truth['mask']].mean() > 4 * diff[~truth['mask']].mean()
    # The label is the noise-free force plus the sensor's noise (3–4 mN, and a small bias).
    assert np.abs(rec.force - truth['force_true']).mean() < 0.008
    assert (truth['force_true'][:, 1] <= 1e-9).all()  # the phantom pushes back: Fz ≤ 0
    assert np.isfinite(baselines.centerline_features(truth['centerline_mm'], meta['tissue_angle_deg'])).all()


def test_the_rod_world_refuses_a_named_rig(tmp_path):
  with pytest.raises(ConfigError, match='draws its own rigs'):
    worlds.simulate_dataset(tmp_path, 1, 0, 'tiny', progress=False, rig='lighting', world='rod')


def test_recordings_of_another_world_are_refused(rod_dataset):
  """A config of one world pointed at another world's recordings is one line, not a silent run."""
  from cforce import experiment  # pylint: disable=g-import-not-at-top
  out, _ = rod_dataset
  experiment.check_world(out, 'rod')
  assert experiment.world_of(out) == 'rod'  # evaluating a run of the other world on them takes theirs
  with pytest.raises(ConfigError, match="simulated in the 'rod' world"):
    experiment.check_world(out, 'prb')
  assert json.loads((out / 'stats.json').read_text())['world'] == 'rod'
