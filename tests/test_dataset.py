"""The TFDS array_record dataset: written and read back without TensorFlow, atomically replaced."""

import importlib.util
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cforce.data import dataset
from cforce.errors import CforceError

S = 8


def _examples(lengths=(3, 5, 2), seed=0):
  rng = np.random.default_rng(seed)
  out = []
  for i, t in enumerate(lengths):
    out.append(dict(
        shape=rng.integers(0, 256, (t, S, S, 3), dtype=np.uint8),
        flow=rng.integers(0, 256, (t, S, S, 2), dtype=np.uint8),
        angle=rng.normal(size=t).astype(np.float32),
        force=rng.normal(size=(t, 2)).astype(np.float32),
        frame_times=(np.arange(t) / 30).astype(np.float32),
        length=np.int32(t), amplitude_mm=np.float32(1.5 + i), frequency_hz=np.float32(0.25 * (i + 1)),
        tissue_angle_deg=np.float32(-10.0 - i), name=f"seq_{2 - i:02d}"))  # written out of name order
  return out


def _assert_same(got, want):
  assert set(got) == set(want)
  for k in want:
    if k == "name":
      assert got[k] == want[k]
    else:
      assert np.asarray(got[k]).dtype == np.asarray(want[k]).dtype, k
      np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_write_read_all_round_trip(tmp_path):
  exs = _examples()
  meta = {"image_size": S, "flow_stack": 3, "flow_bound": 20.0, "tvl1": {"warps": 9}}
  out = dataset.write(tmp_path / "ds", image_size=S, metadata=meta, examples=lambda: iter(exs),
                      progress=False)
  assert dataset.is_complete(out)
  got = dataset.read_all(out)
  assert [g["name"] for g in got] == ["seq_00", "seq_01", "seq_02"]
  for g in got:
    _assert_same(g, next(e for e in exs if e["name"] == g["name"]))
  assert dataset.dataset_info(out) == meta
  # The versioned folder works as well as the data_dir.
  assert dataset.dataset_info(dataset.version_dir(out)) == meta
  files = sorted(p.name for p in dataset.version_dir(out).iterdir())
  assert files == ["cforce-train.array_record-00000-of-00001", "dataset_info.json", "features.json",
                   "metadata.json"]
  info = json.loads((dataset.version_dir(out) / "dataset_info.json").read_text())
  assert info["fileFormat"] == "array_record"
  # Nothing else is left under data_dir (no download or temp folders).
  assert sorted(p.name for p in out.iterdir()) == ["cforce"]


@pytest.mark.skipif(importlib.util.find_spec("tensorflow") is not None,
                    reason="checks the TensorFlow-free path; TensorFlow is installed here")
def test_readable_with_tfds_data_source_and_no_tensorflow(tmp_path):
  # A fresh interpreter, so no other test's imports count.
  code = textwrap.dedent(f"""
      import sys
      import numpy as np, tensorflow_datasets as tfds
      from cforce.data import dataset
      t = 4
      ex = dict(shape=np.full((t, {S}, {S}, 3), 7, np.uint8), flow=np.full((t, {S}, {S}, 2), 128, np.uint8),
                angle=np.zeros(t, np.float32), force=np.ones((t, 2), np.float32),
                frame_times=np.arange(t, dtype=np.float32), length=t, amplitude_mm=1.0,
                frequency_hz=0.5, tissue_angle_deg=-20.0, name="only")
      d = r"{tmp_path / 'ds'}"
      dataset.write(d, image_size={S}, metadata={{"image_size": {S}}}, examples=lambda: [ex],
                    progress=False)
      a = tfds.data_source("cforce", data_dir=d, split="train")[0]
      b = tfds.builder_from_directory(d + "/cforce/1.0.0").as_data_source()["train"][0]
      assert a["shape"].shape == (4, {S}, {S}, 3) and int(a["shape"][0, 0, 0, 0]) == 7
      assert b["name"] == b"only" and b["flow"].dtype == np.uint8
      assert not any(m == "tensorflow" or m.startswith("tensorflow.") for m in sys.modules)
      print("ok")
      """)
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert res.returncode == 0, res.stderr[-3000:]
  assert res.stdout.strip().endswith("ok")


def test_interrupted_write_leaves_no_dataset_and_keeps_the_old_one(tmp_path):
  out = tmp_path / "ds"
  old = _examples(lengths=(2,))
  dataset.write(out, image_size=S, metadata={"v": 1}, examples=lambda: iter(old), progress=False)

  def failing():
    yield _examples()[0]
    raise RuntimeError("disk on fire")

  with pytest.raises(RuntimeError, match="disk on fire"):
    dataset.write(out, image_size=S, metadata={"v": 2}, examples=failing, progress=False)
  # The finished dataset that was there is untouched, and nothing of the failed build remains.
  assert dataset.dataset_info(out) == {"v": 1}
  assert [e["name"] for e in dataset.read_all(out)] == [old[0]["name"]]
  assert sorted(p.name for p in out.iterdir()) == ["cforce"]

  fresh = tmp_path / "fresh"
  with pytest.raises(RuntimeError):
    dataset.write(fresh, image_size=S, metadata={}, examples=failing, progress=False)
  assert not dataset.is_complete(fresh)
  assert list(fresh.iterdir()) == []
  with pytest.raises(CforceError, match="no prepared cforce dataset"):
    dataset.read_all(fresh)


def test_rewrite_replaces_the_dataset(tmp_path):
  out = tmp_path / "ds"
  dataset.write(out, image_size=S, metadata={"v": 1}, examples=lambda: iter(_examples((2, 2))),
                progress=False)
  new = _examples((4,), seed=5)
  dataset.write(out, image_size=S, metadata={"v": 2}, examples=lambda: iter(new), progress=False)
  got = dataset.read_all(out)
  assert len(got) == 1
  _assert_same(got[0], new[0])
  assert dataset.dataset_info(out) == {"v": 2}


def test_wrong_image_size_is_rejected(tmp_path):
  exs = _examples((2,))
  with pytest.raises(Exception, match="[Ss]hape"):
    dataset.write(tmp_path / "ds", image_size=S + 1, metadata={}, examples=lambda: iter(exs),
                  progress=False)
  assert not dataset.is_complete(tmp_path / "ds")
