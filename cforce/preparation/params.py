"""The parameter record of a prepared dataset, and the identities that key its work: `make_params`
(every stage's parameters, checked), `fingerprint` (a recording's bytes) and `digest`."""

from __future__ import annotations

import hashlib
import inspect
import json
import pathlib
from typing import Any, Mapping, Sequence

from cforce.errors import ConfigError
from cforce.preprocess import flow_encoding, shape, tip_angle, tvl1, vibe
from cforce.preprocess import stages as stages_lib

# Bumped whenever the meaning of a prepared example changes, so older caches are not reused.
# 2: the links stage; the simulator renders the tube by exact coverage. 3: the tip angle's coverage
# weights against each rim pixel's local scene level. 4: the tip angle read by levels measured on the
# recording, NaN where the electrode is not found.
FORMAT = 4


def _check_keys(group: str, given: Mapping[str, Any], fn) -> dict[str, Any]:
  allowed = [n for n, p in inspect.signature(fn).parameters.items() if p.kind == p.KEYWORD_ONLY]
  unknown = sorted(set(given) - set(allowed))
  if unknown:
    raise ConfigError(f"{group}: unknown parameter(s) {', '.join(unknown)}; "
                      f"known: {', '.join(allowed)}")
  return dict(given)


def make_params(*, image_size: int = 224, flow_stack: int = 1,
                flow_bound: float = flow_encoding.DEFAULT_BOUND, flow_scale: float = 1.0,
                seed: int = 0, vibe_params: Mapping[str, Any] | None = None,
                tvl1_params: Mapping[str, Any] | None = None,
                tip_angle_params: Mapping[str, Any] | None = None,
                shape_params: Mapping[str, Any] | None = None,
                stage_names: Sequence[str] = stages_lib.DEFAULT,
                stage_params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
  """The JSON-serialisable parameter record of a prepared dataset (see `prepare` for the fields)."""
  if image_size < 8:
    raise ConfigError(f"image_size: must be at least 8, got {image_size}")
  if flow_stack < 1:
    raise ConfigError(f"flow_stack: must be at least 1, got {flow_stack}")
  if not flow_bound > 0:
    raise ConfigError(f"flow_bound: must be positive, got {flow_bound}")
  if not 0 < flow_scale <= 1:
    raise ConfigError(f"flow_scale: must lie in (0, 1], got {flow_scale}")
  return {
      "image_size": int(image_size),
      "flow_stack": int(flow_stack),
      "flow_bound": float(flow_bound),
      "flow_scale": float(flow_scale),
      "seed": int(seed),
      "vibe": _check_keys("vibe", vibe_params or {}, vibe.init),
      "tvl1": _check_keys("tvl1", tvl1_params or {}, tvl1.tvl1_flow),
      "tip_angle": _check_keys("tip_angle", tip_angle_params or {}, tip_angle.tip_angle),
      "shape": _check_keys("shape", shape_params or {}, shape.shape_images),
      "stages": list(_check_stages(stage_names, stage_params or {})),
      **{name: dict(v) for name, v in (stage_params or {}).items()},
      "format": FORMAT,
  }


_BUILT_IN_GROUPS = ("vibe", "tvl1", "tip_angle", "shape")


def _check_stages(names: Sequence[str], stage_params: Mapping[str, Any]) -> tuple[str, ...]:
  """The pipeline's stage names, checked (`stages.resolve`); `stage_params` may only name its stages."""
  names = tuple(names)
  stages_lib.resolve(names)
  unknown = sorted(set(stage_params) - set(names) | set(stage_params) & set(_BUILT_IN_GROUPS))
  if unknown:
    raise ConfigError(f"stage parameters for {', '.join(unknown)}: not a further stage of the pipeline "
                      f"{', '.join(names)}")
  return names


def digest(*parts: Any) -> str:
  h = hashlib.blake2b(digest_size=16)
  for p in parts:
    h.update(json.dumps(p, sort_keys=True).encode())
  return h.hexdigest()


def fingerprint(rec_dir: pathlib.Path) -> str:
  """Hash of every file's relative path and bytes in a recording folder (hidden files skipped)."""
  h = hashlib.blake2b(digest_size=16)
  for p in sorted(rec_dir.rglob("*")):
    rel = p.relative_to(rec_dir)
    if p.is_dir() or any(part.startswith(".") for part in rel.parts):
      continue
    h.update(str(rel).encode() + b"\0")
    with open(p, "rb") as f:
      for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    h.update(b"\0")
  return h.hexdigest()
