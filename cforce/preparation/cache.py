"""The per-recording cache of finished examples: <out>/cache/<name>-<key>.npz, written atomically,
so an interrupted build resumes where it stopped."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
from typing import Any, Mapping

import numpy as np

CACHE_DIR = "cache"
STAT_PREFIX = "stat_"


def save_example(path: pathlib.Path, example: Mapping[str, Any], stats: Mapping[str, int]) -> None:
  fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent)
  arrays = {**{k: np.asarray(v) for k, v in example.items()},
            **{STAT_PREFIX + k: np.asarray(v) for k, v in stats.items()}}
  try:
    with os.fdopen(fd, "wb") as f:
      np.savez_compressed(f, **arrays)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


def load_example(path: pathlib.Path) -> tuple[dict[str, Any], dict[str, int]]:
  with np.load(path, allow_pickle=False) as z:
    ex = {k: z[k] for k in z.files if not k.startswith(STAT_PREFIX)}
    stats = {k[len(STAT_PREFIX):]: int(z[k]) for k in z.files if k.startswith(STAT_PREFIX)}
  ex["name"] = str(ex["name"])
  for k in ("length", "amplitude_mm", "frequency_hz", "tissue_angle_deg"):
    ex[k] = ex[k][()]
  return ex, stats
