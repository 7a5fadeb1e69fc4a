"""Frozen-backbone features, computed once per (backbone, weights, dataset) and cached on disk.

With `model.backbone.frozen` the ResNet streams never change during training, so running them on every
batch wastes nearly all of the compute. `load_or_compute` runs each modality's backbone
(`cforce.models.estimator.backbone` — the very network the estimator would use — after the
normalisation the config names) over every frame of a prepared dataset once, and stores

  <cache_dir>/<modality>-<key>.npz   features (N_frames, F) float32, lengths (n,), names (n,)

where <key> hashes the backbone config, the weights' identity (file sizes and mtimes, or the random-init
seed), the flow stacking and the dataset's identity (its metadata and sequence names/lengths). A changed
dataset, backbone or weights file therefore gets a new file; the write is atomic (temp file + rename).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pathlib
import sys
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cforce.errors import ConfigError
from cforce.models import convert
from cforce.models import estimator
from cforce.models import resnet
from cforce.preprocess import flow_encoding

CHUNK = 32  # frames per backbone call: one compiled shape, bounded memory


def weights_path(model_cfg, modality: str) -> str:
  """The converted weights folder (tools/convert_resnet.py) of a modality's backbone.

  `model.backbone.weights_<modality>` when the config has it and it is set (e.g. UCF101 flow weights
  in `weights_flow`), else `model.backbone.weights` ('' = random init). RGB weights used for the flow
  stream get their first convolution inflated to 2L channels (TSN cross-modality initialisation).
  """
  bb = model_cfg.backbone
  specific = bb.get(f'weights_{modality}', '')
  return specific or bb.weights


def _weights_identity(path: str) -> str:
  p = pathlib.Path(path)
  if not p.exists():
    raise ConfigError(f'model.backbone.weights: {path} does not exist')
  files = [p] if p.is_file() else sorted(q for q in p.rglob('*') if q.is_file())
  h = hashlib.sha256()
  for f in files:
    st = f.stat()
    h.update(f'{f.relative_to(p) if f != p else f.name}:{st.st_size}:{st.st_mtime_ns};'.encode())
  return f'{p.absolute()}#{h.hexdigest()[:16]}'


def backbone_variables(model_cfg, modality: str, module, in_channels: int, image_size: int,
                       seed: int) -> tuple[dict, str]:
  """Variables of a modality's backbone and a string naming where they came from.

  Pretrained weights are read with `cforce.models.convert.load_converted`; without a weights path the
  backbone is randomly initialised from `seed` and a loud warning says so (features of an untrained
  ResNet still carry shape information, but far less than ImageNet features).
  """
  path = weights_path(model_cfg, modality)
  if path:
    depth, variant, width = estimator.backbone_architecture(model_cfg, modality)
    variables = convert.load_converted(path, depth=depth, variant=variant, width=width)
    if variables['params']['conv1']['kernel'].shape[2] != in_channels:
      variables = convert.inflate_conv1(variables, in_channels)
    return variables, _weights_identity(path)
  warn_random_init(modality, seed)
  key = jax.random.fold_in(jax.random.PRNGKey(seed), 1 + ('shape', 'flow').index(modality))
  dummy = jnp.zeros((1, image_size, image_size, in_channels), jnp.float32)
  variables = module.init(key, dummy, train=False)
  return dict(variables), f'random-init-seed{seed}'


def warn_random_init(modality: str, seed: int) -> None:
  """The loud notice that a backbone runs without pretrained weights."""
  bar = '!' * 78
  print(f'{bar}\ncforce: WARNING: no pretrained weights for the {modality} backbone '
        f'(model.backbone.weights is empty):\ncforce: WARNING: it is RANDOMLY INITIALISED '
        f'(seed {seed}); expect much worse forces than with ImageNet/UCF101 weights.\n{bar}',
        file=sys.stderr, flush=True)


def dataset_identity(examples: Sequence[Mapping[str, Any]], info: Mapping[str, Any]) -> str:
  """A string that changes when the dataset's content could have changed."""
  seqs = [(str(e['name']), int(e['length'])) for e in examples]
  return json.dumps({'info': info, 'seqs': seqs}, sort_keys=True, default=str)


def cache_key(model_cfg, modality: str, flow_stack: int, weights_id: str, dataset_id: str) -> str:
  bb = {k: v for k, v in model_cfg.backbone.items() if k != 'frozen'}
  blob = json.dumps({'backbone': bb, 'modality': modality, 'flow_stack': flow_stack,
                     'weights': weights_id, 'dataset': dataset_id}, sort_keys=True, default=str)
  return hashlib.sha256(blob.encode()).hexdigest()[:20]


def extract(module, variables, frames: np.ndarray, normalization: str,
            flow_stack: int = 1, chunk: int = CHUNK, apply_fn=None) -> np.ndarray:
  """Pooled features of every frame of one sequence.

  Args:
    module: the backbone (a `cforce.models.resnet.ResNet`).
    variables: its variables.
    frames: (T, S, S, C) uint8 — RGB shape images (C = 3) or encoded flow (C = 2, stacked here over
      `flow_stack` steps when normalization is a flow kind).
    normalization: a `cforce.models.resnet.normalize` kind.
    apply_fn: a jitted `(variables, x) -> features` to reuse across calls (built when None).

  Returns:
    (T, F) float32 features.
  """
  if apply_fn is None:
    apply_fn = jax.jit(lambda v, x: module.apply(v, resnet.normalize(x, normalization), train=False))
  if normalization.startswith('flow') and frames.shape[-1] == 2 and flow_stack > 1:
    frames = np.asarray(flow_encoding.stack(frames, flow_stack))
  t = len(frames)
  out = []
  for s in range(0, t, chunk):
    x = frames[s:s + chunk]
    n = len(x)
    if n < chunk:  # pad to the compiled shape; padded rows are dropped below
      x = np.concatenate([x, np.zeros((chunk - n,) + x.shape[1:], x.dtype)])
    out.append(np.asarray(apply_fn(variables, x))[:n])
  return np.concatenate(out).astype(np.float32)


def load_or_compute(examples: Sequence[Mapping[str, Any]], *, info: Mapping[str, Any], model_cfg,
                    flow_stack: int, cache_dir: str | os.PathLike, seed: int,
                    progress: bool = True) -> dict[str, list[np.ndarray]]:
  """Cached features of every sequence, per modality of `model_cfg.modalities`.

  Args:
    examples: the dataset's sequences (`cforce.data.dataset.read_all`), in that order.
    info: `cforce.data.dataset.dataset_info` of the dataset (part of the cache key).
    model_cfg: the config's `model` section.
    flow_stack: L, flow steps stacked per input.
    cache_dir: folder of the .npz files.
    seed: random-init seed when no weights are configured.

  Returns:
    {modality: [(T_i, F) float32 per example]}.
  """
  cache_dir = pathlib.Path(cache_dir)
  dataset_id = dataset_identity(examples, info)
  image_size = int(examples[0]['shape'].shape[1])
  out = {}
  for modality in model_cfg.modalities:
    module = estimator.backbone(model_cfg, modality)
    in_channels = 3 if modality == 'shape' else 2 * flow_stack
    path = weights_path(model_cfg, modality)
    weights_id = _weights_identity(path) if path else f'random-init-seed{seed}'
    key = cache_key(model_cfg, modality, flow_stack, weights_id, dataset_id)
    file = cache_dir / f'{modality}-{key}.npz'
    if file.is_file():
      with np.load(file) as z:
        feats, lengths, names = z['features'], z['lengths'], list(z['names'])
      if names == [str(e['name']) for e in examples]:
        out[modality] = np.split(feats, np.cumsum(lengths)[:-1])
        logging.info('features of %s from %s', modality, file)
        continue
    variables, _ = backbone_variables(model_cfg, modality, module, in_channels, image_size, seed)
    norm = (model_cfg.backbone.normalization_shape if modality == 'shape'
            else model_cfg.backbone.normalization_flow)
    apply_fn = jax.jit(lambda v, x, m=module, k=norm: m.apply(v, resnet.normalize(x, k), train=False))
    seqs = examples
    if progress:
      seqs = tqdm(examples, desc=f'{modality} features', unit='seq', file=sys.stderr)
    feats = [extract(module, variables, np.asarray(e[modality]), norm, flow_stack, apply_fn=apply_fn)
             for e in seqs]
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f'.tmp-{os.getpid()}-{file.name}')
    with open(tmp, 'wb') as f:
      np.savez(f, features=np.concatenate(feats), lengths=np.array([len(x) for x in feats]),
               names=np.array([str(e['name']) for e in examples]))
    os.replace(tmp, file)
    out[modality] = feats
  return out
