#!/usr/bin/env python
"""Converts downloaded ResNet weights into a cforce backbone checkpoint.

  python tools/convert_resnet.py --source keras --weights resnet101_weights_tf_dim_ordering_tf_kernels_notop.h5 \
      --out weights/resnet101_imagenet
  python tools/convert_resnet.py --source torchvision --weights motion_resnet101.safetensors \
      --out weights/resnet101_ucf101_flow --in_channels 20

The output folder (variables.npz + meta.json, see cforce.models.convert) is what a config's
model.backbone.weights names. --in_channels N inflates a 3-channel stem to N channels by averaging
its RGB filters (cross-modality initialisation); a stem that already has N channels is kept as is.
"""

from __future__ import annotations

import argparse
import sys

from cforce import cli
from cforce.errors import CheckpointError, cli_main
from cforce.models import convert


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--source", choices=("keras", "torchvision"), required=True,
                 help="keras: keras-applications .h5 / Keras 3 .weights.h5; torchvision: .safetensors / .pth")
  p.add_argument("--weights", required=True, help="the downloaded weight file")
  p.add_argument("--out", required=True, help="output folder (must not exist unless --overwrite)")
  p.add_argument("--depth", type=int, default=101, choices=(18, 34, 50, 101, 152))
  p.add_argument("--in-channels", type=int, default=None,
                 help="input channels of the converted network (e.g. 2L for L stacked flow fields)")
  p.add_argument("--allow-pickle", action="store_true",
                 help="let torch.load unpickle non-tensor objects (only for files you trust)")
  p.add_argument("--non-strict", action="store_true",
                 help="write the checkpoint even if keys are unexpected (missing keys always fail)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
  return cli.parse_args(p, sys.argv[1:] if argv is None else argv)


@cli_main
def main(argv: list[str] | None = None) -> int:
  args = parse_args(argv)
  if args.source == "keras":
    variables, report = convert.from_keras_h5(args.weights, args.depth, strict=not args.non_strict,
                                              with_report=True)
    variant = "keras"
  else:
    variables, report = convert.from_torchvision(args.weights, args.depth, strict=not args.non_strict,
                                                 with_report=True, allow_pickle=args.allow_pickle)
    variant = "torchvision"
  if report.missing:
    raise CheckpointError(report.summary())
  have = variables["params"]["conv1"]["kernel"].shape[2]
  if args.in_channels is not None and args.in_channels != have:
    if have != 3:
      raise CheckpointError(f"{args.weights}: stem has {have} input channels; only a 3-channel (RGB) "
                            f"stem can be inflated to {args.in_channels}")
    variables = convert.inflate_conv1(variables, args.in_channels)
  out = convert.save_converted(variables, args.out, depth=args.depth, variant=variant,
                               source=str(args.weights), report=report, overwrite=args.overwrite)
  print(report.summary())
  print(f"wrote {out} (ResNet-{args.depth}, {variant}, in_channels="
        f"{variables['params']['conv1']['kernel'].shape[2]})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
