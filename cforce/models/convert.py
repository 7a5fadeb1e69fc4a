"""Pretrained ResNet weights (Keras h5, torchvision .pth / .safetensors) -> `ResNet` variables.

Sources:

- Keras (`from_keras_h5`, variant 'keras'): the keras-applications files users download
  (``resnet101_weights_tf_dim_ordering_tf_kernels_notop.h5``: one HDF5 group per layer name, the
  group's ``weight_names`` attribute listing ``<layer>/kernel:0``-style names, with or without
  ``:0``), whole-model ``.h5`` saves (the same under ``model_weights``), and Keras 3 ``.weights.h5``
  (``layers/<class>_<n>/vars/<i>``: layers keyed by class name and creation order, not by layer
  name, so Conv2D / BatchNormalization layers are matched in the order keras-applications builds
  them: per block 1, 2, 0 (shortcut), 3).
- torchvision (`from_torchvision`, variant 'torchvision'): a state dict (torch tensors or numpy),
  a ``.safetensors`` file (read without torch), or a torch pickle (``.pth``, ``.pt``, ``.pth.tar``;
  needs torch). Checkpoints from two-stream action-recognition training are accepted as they are
  saved: a ``{'state_dict': ...}`` wrapper, ``module.`` (DataParallel) / ``base_model.`` (TSN)
  prefixes, the 20-channel flow stem named ``conv1_custom``, any classifier (``fc``,
  ``fc_custom``, ``new_fc``) ignored.

Every source tensor is accounted for in a `ConversionReport` (converted, ignored, unexpected;
target entries with no source are missing). Strict conversion (the default) raises
`CheckpointError` on anything missing or unexpected — the file is not a ResNet of that depth — and
always on a shape mismatch. The input channels and width are read from the file's stem conv, so a
20-channel flow ResNet converts as it is.

Converted variables are stored by `save_converted` as ``<dir>/variables.npz`` (flat keys
``params/stage2_block1/conv1/kernel``, float32) plus ``<dir>/meta.json`` (format, depth, variant,
in_channels, width, source file, report counts); configs point ``model.backbone.weights`` at
``<dir>`` and `load_converted` reads it back.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import logging
import os
import pathlib
import shutil
import tempfile
from typing import Any, Iterable, Mapping

import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from cforce.errors import CheckpointError
from cforce.models.resnet import ResNet, architecture

log = logging.getLogger(__name__)

FORMAT = "cforce-resnet-variables-v1"
_VARIABLES_FILE = "variables.npz"
_META_FILE = "meta.json"

Variables = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class ConversionReport:
  """Where every source tensor went.

  Attributes:
    source: the file (or '<state dict>') converted.
    converted: source keys copied into the variables.
    ignored: source keys deliberately dropped (classifier layers, torch's num_batches_tracked).
    unexpected: source keys that belong to no ResNet entry of this depth.
    missing: target entries ('params/stage4_block23/conv1/kernel') the source did not provide.
  """

  source: str
  converted: tuple[str, ...]
  ignored: tuple[str, ...]
  unexpected: tuple[str, ...]
  missing: tuple[str, ...]

  @property
  def ok(self) -> bool:
    return not self.unexpected and not self.missing

  def summary(self) -> str:
    """One line: counts, then the first few missing / unexpected names."""
    line = (f"{self.source}: {len(self.converted)} converted, {len(self.ignored)} ignored, "
            f"{len(self.unexpected)} unexpected, {len(self.missing)} missing")
    if self.missing:
      line += f"; missing {_first(self.missing)}"
    if self.unexpected:
      line += f"; unexpected {_first(self.unexpected)}"
    return line


def _first(names: Iterable[str], n: int = 3) -> str:
  names = list(names)
  more = f" (+{len(names) - n} more)" if len(names) > n else ""
  return ", ".join(names[:n]) + more


# ---------------------------------------------------------------------------------------------------
# The module table: one row per conv / BN of the network, in Keras' layer order.

@dataclasses.dataclass(frozen=True)
class _Layer:
  module: str        # flax path, 'stage2_block1/conv1'
  keras: str         # keras layer name, 'conv2_block1_1_conv'
  torch: str         # torch module prefix, 'layer1.0.conv1'
  is_conv: bool


def _layers(depth: int) -> list[_Layer]:
  """Every conv and BN layer of ResNet-`depth`, in keras-applications' model.layers order."""
  kind, blocks = architecture(depth)
  convs_in_block = 2 if kind == "basic" else 3
  rows = [_Layer("conv1", "conv1_conv", "conv1", True), _Layer("bn1", "conv1_bn", "bn1", False)]
  for s, n in enumerate(blocks):
    for b in range(n):
      module = f"stage{s + 2}_block{b + 1}"
      keras = f"conv{s + 2}_block{b + 1}"
      torch = f"layer{s + 1}.{b}"
      order = list(range(1, convs_in_block + 1))
      if b == 0 and (s > 0 or kind == "bottleneck"):
        # keras orders a projection block's layers 1, 2, 0 (shortcut), 3 (its topological sort).
        order.insert(convs_in_block - 1, 0)
      for i in order:
        for is_conv in (True, False):
          suffix = "conv" if is_conv else "bn"
          flax_name = f"conv{i}" if is_conv else f"bn{i}"
          torch_name = f"conv{i}" if is_conv else f"bn{i}"
          if i == 0:
            flax_name = "proj_conv" if is_conv else "proj_bn"
            torch_name = "downsample.0" if is_conv else "downsample.1"
          rows.append(_Layer(f"{module}/{flax_name}", f"{keras}_{i}_{suffix}", f"{torch}.{torch_name}",
                             is_conv))
  return rows


def _layers_keras_order(depth: int) -> tuple[list[_Layer], list[_Layer]]:
  """(Conv2D rows, BatchNormalization rows), each in keras' creation order."""
  rows = _layers(depth)
  convs = [r for r in rows if r.is_conv]
  bns = [r for r in rows if not r.is_conv]
  return convs, bns


def target_shapes(depth: int, variant: str, in_channels: int = 3, width: int = 64) -> dict[str, tuple]:
  """{'params/conv1/kernel': shape, 'batch_stats/bn1/mean': shape, ...} of ResNet's init tree."""
  return dict(_target_shapes(int(depth), variant, int(in_channels), int(width)))


@functools.lru_cache(maxsize=16)
def _target_shapes(depth: int, variant: str, in_channels: int, width: int) -> tuple[tuple[str, tuple], ...]:
  # Tracing ResNet-101 takes a second or two; conversion, saving and loading each need the tree.
  model = ResNet(depth=depth, variant=variant, in_channels=in_channels, width=width)
  tree = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 64, 64, in_channels), jnp.float32))
  flat = flax.traverse_util.flatten_dict(jax.tree.map(lambda s: tuple(s.shape), tree), sep="/")
  return tuple(flat.items())


# Leaf names: (flax collection/leaf) per source weight name.
_KERAS_CONV = {"kernel": ("params", "kernel"), "bias": ("params", "bias")}
_KERAS_BN = {"gamma": ("params", "scale"), "beta": ("params", "bias"),
             "moving_mean": ("batch_stats", "mean"), "moving_variance": ("batch_stats", "var")}
_TORCH_CONV = {"weight": ("params", "kernel"), "bias": ("params", "bias")}
_TORCH_BN = {"weight": ("params", "scale"), "bias": ("params", "bias"),
             "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}


def _assemble(source_name: str, depth: int, variant: str, entries: dict[str, tuple[str, np.ndarray, tuple]],
              ignored: list[str], unexpected: list[str], strict: bool
              ) -> tuple[Variables, ConversionReport]:
  """Builds the variables from {target path: (source key, array in flax layout, source shape)}."""
  stem = entries.get("params/conv1/kernel")
  if stem is None:
    raise CheckpointError(f"{source_name}: no stem convolution (conv1) found; not a ResNet weight file")
  if stem[1].ndim != 4 or stem[1].shape[:2] != (7, 7):
    raise CheckpointError(f"{source_name}: stem conv {stem[0]} has shape {stem[2]}, expected a 7x7 kernel")
  _, _, in_channels, width = stem[1].shape
  shapes = target_shapes(depth, variant, int(in_channels), int(width))
  flat, converted = {}, []
  for path, (key, array, source_shape) in entries.items():
    if path not in shapes:
      unexpected.append(key)
      continue
    if tuple(array.shape) != shapes[path]:
      raise CheckpointError(f"{source_name}: {key} has shape {source_shape}, ResNet-{depth} ({variant}) "
                            f"expects {shapes[path]} for {path} (flax layout)")
    flat[path] = np.asarray(array, np.float32)
    converted.append(key)
  missing = sorted(p for p in shapes if p not in flat)
  report = ConversionReport(source_name, tuple(converted), tuple(ignored), tuple(sorted(unexpected)),
                            tuple(missing))
  if strict and not report.ok:
    raise CheckpointError(f"{source_name}: not a {variant} ResNet-{depth} weight file: "
                          + report.summary().split(": ", 1)[1])
  log.info("converted %s", report.summary())
  return flax.traverse_util.unflatten_dict(flat, sep="/"), report


# ---------------------------------------------------------------------------------------------------
# Keras

def _open_h5(path: pathlib.Path):
  import h5py  # only the Keras path needs it
  if not path.is_file():
    raise CheckpointError(f"{path}: no such file")
  try:
    return h5py.File(path, "r")
  except OSError as e:
    raise CheckpointError(f"{path}: not a readable HDF5 file ({e})") from None


def _as_str(v: Any) -> str:
  return v.decode("utf8") if isinstance(v, bytes) else str(v)


def _read_keras_legacy(group) -> dict[str, dict[str, np.ndarray]]:
  """{layer name: {weight basename without ':0': array}} from the by-name h5 layout."""
  layers = {}
  for name in (_as_str(n) for n in group.attrs["layer_names"]):
    g = group[name]
    weights = {}
    for wn in (_as_str(w) for w in g.attrs.get("weight_names", [])):
      weights[wn.rsplit("/", 1)[-1].removesuffix(":0")] = np.asarray(g[wn])
    if weights:
      layers[name] = weights
  return layers


def _read_keras3(group, depth: int, path: pathlib.Path) -> dict[str, dict[str, np.ndarray]]:
  """{keras layer name: {weight name: array}} from a Keras 3 .weights.h5 (layers keyed by class)."""
  by_class: dict[str, list[tuple[int, str]]] = {}
  for key in group["layers"].keys():
    if "vars" not in group["layers"][key] or not len(group["layers"][key]["vars"]):
      continue
    cls, _, n = key.rpartition("_")
    if not n.isdigit():
      cls, n = key, "0"
    by_class.setdefault(cls, []).append((int(n), key))
  convs, bns = _layers_keras_order(depth)
  layers = {}
  for cls, rows, names in (("conv2d", convs, ("kernel", "bias")),
                           ("batch_normalization", bns, ("gamma", "beta", "moving_mean", "moving_variance"))):
    keys = [k for _, k in sorted(by_class.pop(cls, []))]
    if len(keys) != len(rows):
      raise CheckpointError(f"{path}: holds {len(keys)} {cls} layers, a Keras ResNet-{depth} has {len(rows)}")
    for row, key in zip(rows, keys):
      v = group["layers"][key]["vars"]
      layers[row.keras] = {names[i]: np.asarray(v[str(i)]) for i in range(len(v))}
  for cls, keys in by_class.items():
    for _, key in keys:
      v = group["layers"][key]["vars"]
      layers[f"layers/{key}"] = {str(i): np.asarray(v[str(i)]) for i in range(len(v))}
  return layers


def from_keras_h5(path: str | os.PathLike, depth: int = 101, *, strict: bool = True,
                  with_report: bool = False):
  """Converts a keras-applications ResNet weight file to ResNet(depth, variant='keras') variables.

  Args:
    path: legacy ``*_notop.h5`` / whole-model ``.h5``, or Keras 3 ``.weights.h5``.
    depth: 50, 101 or 152 (the depths keras-applications ships; 18/34 follow the same names).
    strict: raise CheckpointError when anything is missing or unexpected (else only report it).
    with_report: return (variables, ConversionReport) instead of variables.

  Returns:
    {'params': ..., 'batch_stats': ...} float32 numpy arrays (HWIO kernels), in_channels and width
    as the file's stem conv has them. The classifier ('predictions', Dense layers) is ignored.
  """
  path = pathlib.Path(path)
  with _open_h5(path) as f:
    if "layer_names" in f.attrs or "model_weights" in f:
      layers = _read_keras_legacy(f["model_weights"] if "model_weights" in f else f)
    elif "layers" in f:
      layers = _read_keras3(f, depth, path)
    else:
      raise CheckpointError(f"{path}: neither a Keras h5 weight file (no layer_names) nor a Keras 3 "
                            ".weights.h5 (no layers group)")
  entries: dict[str, tuple[str, np.ndarray, tuple]] = {}
  ignored, unexpected = [], []
  table = {r.keras: r for r in _layers(depth)}
  for name, weights in layers.items():
    row = table.get(name)
    if row is None:
      keys = [f"{name}/{w}" for w in weights]
      is_head = name == "predictions" or name.startswith(("layers/dense", "fc", "probs"))
      (ignored if is_head else unexpected).extend(keys)
      continue
    leaf_map = _KERAS_CONV if row.is_conv else _KERAS_BN
    for wname, array in weights.items():
      key = f"{name}/{wname}"
      if wname not in leaf_map:
        unexpected.append(key)
        continue
      collection, leaf = leaf_map[wname]
      entries[f"{collection}/{row.module}/{leaf}"] = (key, array, tuple(array.shape))
  variables, report = _assemble(str(path), depth, "keras", entries, ignored, unexpected, strict)
  return (variables, report) if with_report else variables


# ---------------------------------------------------------------------------------------------------
# torchvision

_TORCH_PICKLE_SUFFIXES = (".pth", ".pt", ".tar", ".bin", ".ckpt")
_STRIP_PREFIXES = ("module.", "base_model.")
_HEAD_PREFIXES = ("fc.", "fc_custom.", "new_fc.")


def _to_numpy(v: Any) -> np.ndarray | None:
  if hasattr(v, "detach"):  # torch.Tensor, without importing torch
    return v.detach().cpu().float().numpy() if v.is_floating_point() else v.detach().cpu().numpy()
  if isinstance(v, (np.ndarray, jax.Array)):
    return np.asarray(v)
  return None


def _read_torch_file(path: pathlib.Path, allow_pickle: bool) -> Mapping[str, Any]:
  if not path.is_file():
    raise CheckpointError(f"{path}: no such file")
  if path.suffix == ".safetensors":
    from safetensors.numpy import load_file
    try:
      return load_file(str(path))
    except Exception as e:  # safetensors raises its own SafetensorError and others
      raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None
  if path.name.endswith(_TORCH_PICKLE_SUFFIXES):
    try:
      import torch
    except ImportError:
      raise CheckpointError(f"{path}: reading a torch pickle needs torch installed; or save the state "
                            "dict with safetensors.torch.save_file and pass the .safetensors") from None
    try:
      return torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except Exception as e:
      hint = "" if allow_pickle else " (if it holds non-tensor objects and you trust it, allow pickles)"
      raise CheckpointError(f"{path}: torch.load failed: {str(e).splitlines()[0]}{hint}") from None
  raise CheckpointError(f"{path}: unknown weight file type (expected .safetensors, .pth, .pt, .pth.tar)")


def _canonical_torch_key(key: str) -> str:
  """Strips DataParallel / TSN prefixes and renames the two-stream flow stem to conv1."""
  changed = True
  while changed:
    changed = False
    for p in _STRIP_PREFIXES:
      if key.startswith(p):
        key, changed = key[len(p):], True
  if key.startswith("conv1_custom."):
    key = "conv1." + key[len("conv1_custom."):]
  return key


def from_torchvision(state_dict_or_path: Mapping[str, Any] | str | os.PathLike, depth: int = 101, *,
                     strict: bool = True, with_report: bool = False, allow_pickle: bool = False):
  """Converts a torchvision-layout ResNet state dict to ResNet(depth, variant='torchvision') variables.

  Args:
    state_dict_or_path: a mapping of names to tensors / arrays (a checkpoint wrapping it under
      'state_dict' or 'model' is unwrapped), or a .safetensors / torch pickle file.
    depth: 18, 34, 50, 101 or 152.
    strict: raise CheckpointError when anything is missing or unexpected (else only report it).
    with_report: return (variables, ConversionReport) instead of variables.
    allow_pickle: let torch.load unpickle arbitrary objects (only for files you trust).

  Returns:
    {'params': ..., 'batch_stats': ...} float32 numpy arrays, OIHW kernels transposed to HWIO;
    in_channels (e.g. 20 for a 10-step two-stream flow net) and width as in the stem conv.
  """
  if isinstance(state_dict_or_path, Mapping):
    source_name, state = "<state dict>", state_dict_or_path
  else:
    path = pathlib.Path(state_dict_or_path)
    source_name, state = str(path), _read_torch_file(path, allow_pickle)
  for wrapper in ("state_dict", "model"):
    if isinstance(state, Mapping) and isinstance(state.get(wrapper), Mapping):
      state = state[wrapper]
  if not isinstance(state, Mapping):
    raise CheckpointError(f"{source_name}: holds a {type(state).__name__}, not a state dict")
  table = {r.torch: r for r in _layers(depth)}
  entries: dict[str, tuple[str, np.ndarray, tuple]] = {}
  ignored, unexpected = [], []
  for key, value in state.items():
    key = str(key)
    canon = _canonical_torch_key(key)
    if canon.startswith(_HEAD_PREFIXES) or canon.endswith(".num_batches_tracked"):
      ignored.append(key)
      continue
    prefix, _, leaf = canon.rpartition(".")
    row = table.get(prefix)
    array = _to_numpy(value)
    leaf_map = None if row is None else (_TORCH_CONV if row.is_conv else _TORCH_BN)
    if array is None or leaf_map is None or leaf not in leaf_map:
      unexpected.append(key)
      continue
    collection, flax_leaf = leaf_map[leaf]
    source_shape = tuple(array.shape)
    if flax_leaf == "kernel":
      if array.ndim != 4:
        raise CheckpointError(f"{source_name}: {key} has shape {array.shape}, expected a 4-d OIHW kernel")
      array = array.transpose(2, 3, 1, 0)
    entries[f"{collection}/{row.module}/{flax_leaf}"] = (key, array, source_shape)
  variables, report = _assemble(source_name, depth, "torchvision", entries, ignored, unexpected, strict)
  return (variables, report) if with_report else variables


# ---------------------------------------------------------------------------------------------------
# Cross-modality initialisation

def inflate_conv1(variables: Variables, in_channels: int) -> Variables:
  """Cross-modality initialisation (TSN): the stem's RGB filters averaged over their input
  channels and replicated to `in_channels` (e.g. 2L stacked flow components).

  Args:
    variables: ResNet variables whose params/conv1/kernel is (7, 7, C, width).
    in_channels: new input channel count.

  Returns:
    A new variables tree (the input is not modified) with conv1/kernel (7, 7, in_channels, width);
    everything else shared.
  """
  if in_channels < 1:
    raise ValueError(f"in_channels must be positive, got {in_channels}")
  kernel = np.asarray(variables["params"]["conv1"]["kernel"])
  mean = kernel.mean(axis=2, keepdims=True)
  inflated = np.repeat(mean, in_channels, axis=2).astype(kernel.dtype)
  params = dict(variables["params"])
  params["conv1"] = {**params["conv1"], "kernel": inflated}
  return {**variables, "params": params}


# ---------------------------------------------------------------------------------------------------
# The converted checkpoint on disk

def save_converted(variables: Variables, out_dir: str | os.PathLike, *, depth: int, variant: str,
                   source: str = "", report: ConversionReport | None = None,
                   overwrite: bool = False) -> pathlib.Path:
  """Writes variables + meta.json into `out_dir` atomically (temp folder, then rename).

  Returns:
    The output folder.
  """
  out_dir = pathlib.Path(out_dir)
  if out_dir.exists() and not overwrite:
    raise CheckpointError(f"{out_dir}: already exists (choose another output folder or overwrite)")
  kernel = np.asarray(variables["params"]["conv1"]["kernel"])
  meta = {
      "format": FORMAT,
      "depth": int(depth),
      "variant": variant,
      "in_channels": int(kernel.shape[2]),
      "width": int(kernel.shape[3]),
      "source": source,
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
  }
  if report is not None:
    meta["report"] = {k: len(getattr(report, k)) for k in ("converted", "ignored", "unexpected", "missing")}
    meta["report"]["unexpected_keys"] = list(report.unexpected)
    meta["report"]["missing_keys"] = list(report.missing)
  _check_against_model(variables, meta, str(out_dir))
  flat = flax.traverse_util.flatten_dict(variables, sep="/")
  out_dir.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
  try:
    np.savez(tmp / _VARIABLES_FILE, **{k: np.asarray(v, np.float32) for k, v in flat.items()})
    (tmp / _META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    if out_dir.exists():
      old = out_dir.with_name(f".{out_dir.name}.old")
      shutil.rmtree(old, ignore_errors=True)
      out_dir.rename(old)
      tmp.rename(out_dir)
      shutil.rmtree(old)
    else:
      tmp.rename(out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out_dir


def read_meta(checkpoint_dir: str | os.PathLike) -> dict:
  """The meta.json of a converted checkpoint (depth, variant, in_channels, width, source, report)."""
  path = pathlib.Path(checkpoint_dir) / _META_FILE
  try:
    meta = json.loads(path.read_text())
  except FileNotFoundError:
    raise CheckpointError(f"{path}: missing; {checkpoint_dir} is not a converted ResNet checkpoint") from None
  except (OSError, json.JSONDecodeError) as e:
    raise CheckpointError(f"{path}: unreadable ({e})") from None
  if meta.get("format") != FORMAT:
    raise CheckpointError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
  return meta


def load_converted(checkpoint_dir: str | os.PathLike, *, depth: int | None = None,
                   variant: str | None = None, in_channels: int | None = None,
                   width: int | None = None) -> Variables:
  """Reads a checkpoint written by `save_converted` (tools/convert_resnet.py).

  Args:
    checkpoint_dir: the folder (config field model.backbone.weights).
    depth, variant, in_channels, width: when given, must match the checkpoint (CheckpointError
      otherwise) — the caller's ResNet configuration.

  Returns:
    {'params': ..., 'batch_stats': ...} float32 numpy arrays matching ResNet(**meta)'s init tree.
  """
  meta = read_meta(checkpoint_dir)
  for field, want in (("depth", depth), ("variant", variant), ("in_channels", in_channels), ("width", width)):
    if want is not None and meta[field] != want:
      raise CheckpointError(f"{checkpoint_dir}: checkpoint has {field}={meta[field]!r}, the model wants {want!r}")
  path = pathlib.Path(checkpoint_dir) / _VARIABLES_FILE
  try:
    with np.load(path) as npz:
      flat = {k: npz[k] for k in npz.files}
  except (OSError, ValueError) as e:
    raise CheckpointError(f"{path}: unreadable ({e})") from None
  variables = flax.traverse_util.unflatten_dict(flat, sep="/")
  _check_against_model(variables, meta, str(path))
  return variables


def _check_against_model(variables: Variables, meta: dict, name: str) -> None:
  shapes = target_shapes(meta["depth"], meta["variant"], meta["in_channels"], meta["width"])
  have = {k: tuple(np.shape(v)) for k, v in flax.traverse_util.flatten_dict(variables, sep="/").items()}
  if have != shapes:
    diff = sorted(set(have.items()) ^ set(shapes.items()))
    raise CheckpointError(f"{name}: variables do not match ResNet-{meta['depth']} ({meta['variant']}, "
                          f"in_channels={meta['in_channels']}, width={meta['width']}): first difference "
                          f"{diff[0][0]}")
