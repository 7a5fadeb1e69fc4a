"""`python -m cforce.prepare --raw DIR --out DIR [--image_size N] [--flow_stack L] [--flow_scale F]
[--flow_bound PX] [--tvl1 K=V ...] [--vibe K=V ...] [--beam [--beam_options K=V,...]]`: recordings ->
the prepared TFDS dataset. The command around the library `cforce.preparation` (see its doc for what
is computed, cached and written)."""

from __future__ import annotations

import ast
import sys
import time
from typing import Any

from absl import flags

from cforce import cli
from cforce.data import dataset
from cforce.errors import ConfigError, cli_main
from cforce.preparation import CACHE_DIR, FORMAT, beam_options, compute_example, fingerprint, make_params, prepare
from cforce.preprocess import flow_encoding

__all__ = ['CACHE_DIR', 'FORMAT', 'beam_options', 'compute_example', 'fingerprint', 'main', 'make_params',
           'prepare']


def _key_values(items: list[str] | None, flag: str) -> dict[str, Any]:
  out = {}
  for item in items or []:
    name, sep, value = item.partition("=")
    if not sep or not name:
      raise ConfigError(f"{flag} {item!r}: expected KEY=VALUE")
    try:
      out[name] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      out[name] = value
  return out


def _flags() -> flags.FlagValues:
  fv = flags.FlagValues()
  flags.DEFINE_string("raw", None, "folder of recording folders", flag_values=fv)
  flags.DEFINE_string("out", None, "dataset folder (TFDS data_dir)", flag_values=fv)
  flags.DEFINE_integer("image_size", 224, "S of the S x S images", flag_values=fv)
  flags.DEFINE_integer("flow_stack", 1, "L flow steps per input, stacked at read time", flag_values=fv)
  flags.DEFINE_float("flow_bound", flow_encoding.DEFAULT_BOUND, "flow clip bound, px of the crop", flag_values=fv)
  flags.DEFINE_float("flow_scale", 1.0, "run TV-L1 on frames resized by this factor, e.g. 0.5 (1.0 = full res)",
                     flag_values=fv)
  flags.DEFINE_integer("seed", 0, "ViBe seed", flag_values=fv)
  for group in ("vibe", "tvl1", "tip_angle", "shape"):
    flags.DEFINE_multi_string(group, [], f"override a {group} parameter, KEY=VALUE (repeatable)", flag_values=fv)
  flags.DEFINE_boolean("force", False, "rebuild even if up to date", flag_values=fv)
  flags.DEFINE_boolean("skip_bad", False, "leave out (and list) folders that are not valid recordings instead "
                       "of stopping", flag_values=fv)
  flags.DEFINE_boolean("drop_cache", False, "delete the per-recording cache after a successful build",
                       flag_values=fv)
  flags.DEFINE_boolean("progress", True, "show progress bars", flag_values=fv)
  flags.DEFINE_boolean("beam", False, "run the work as an Apache Beam pipeline (default: DirectRunner, one "
                       "worker process per core)", flag_values=fv)
  flags.DEFINE_string("beam_options", None, "Beam pipeline options, comma-separated, e.g. direct_num_workers=2 "
                      "or runner=FlinkRunner,flink_master=HOST:8081 (implies --beam)", flag_values=fv)
  return fv


def main(argv: list[str] | None = None) -> int:
  """argv: the flags (without the program name); None reads sys.argv."""
  argv = sys.argv[1:] if argv is None else list(argv)
  fv = cli.parse(["python -m cforce.prepare", *argv], _flags(),
                 "python -m cforce.prepare --raw DIR --out DIR [--image_size N] [--flow_stack L] "
                 "[--flow_scale F] [--flow_bound PX] [--tvl1 K=V ...] [--vibe K=V ...] [--beam]")
  cli.require(fv, "raw", "out")
  beam = fv.beam_options if fv.beam_options is not None else ("" if fv.beam else None)
  start = time.perf_counter()
  out = prepare(fv.raw, fv.out, image_size=fv.image_size, flow_stack=fv.flow_stack,
                flow_bound=fv.flow_bound, flow_scale=fv.flow_scale, seed=fv.seed,
                vibe_params=_key_values(fv.vibe, "--vibe"),
                tvl1_params=_key_values(fv.tvl1, "--tvl1"),
                tip_angle_params=_key_values(fv.tip_angle, "--tip_angle"),
                shape_params=_key_values(fv.shape, "--shape"), keep_cache=not fv.drop_cache,
                force=fv.force, progress=fv.progress, skip_bad=fv.skip_bad, beam=beam)
  info = dataset.dataset_info(out)
  print(f"dataset {dataset.version_dir(out)}: {info['num_sequences']} sequences, "
        f"{info['num_frames']} frames, S={info['image_size']} "
        f"({time.perf_counter() - start:.1f} s)")
  return 0


if __name__ == "__main__":
  sys.exit(cli_main(main)())
