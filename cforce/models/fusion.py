"""Fusions by name: how a network joins its streams, chosen by `model.fusion`.

A `Fusion` has a `fuse(specs, feats, mask, train, *, temporal, options, streaming) -> (B, T, D)`
called inside the estimator's compact scope (`temporal(spec, x, mask, train)` runs a stream's
temporal block), its own sub-config `model.<name>` with defaults (`options`), and a
`check(modalities, temporal, options)` that raises `ConfigError` for a network it cannot fuse:

  none    one modality: its temporal block's output;
  concat  late fusion: every stream's temporal output, concatenated per step;
  mfn     the Memory Fusion Network over LSTM stacks (`cforce.models.mfn`, sub-config `model.mfn`):
          per step [h of every stream, memory u].
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Sequence

import jax.numpy as jnp

from cforce import registry
from cforce.errors import ConfigError
from cforce.models import mfn as mfn_lib


@dataclasses.dataclass(frozen=True)
class Fusion:
  name: str
  fuse: Callable[..., Any]
  check: Callable[[Sequence[str], str, Mapping[str, Any]], None]
  defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)


REGISTRY: registry.Registry[Fusion] = registry.Registry('fusion', 'model.fusion')
register = REGISTRY.register
get = REGISTRY.lookup


def _concat(specs, feats, mask, train, *, temporal, options, streaming):
  del options, streaming
  return jnp.concatenate([temporal(s, f, mask, train) for s, f in zip(specs, feats)], axis=-1)


def _check_one(modalities, temporal, options):
  del temporal, options
  if len(modalities) != 1:
    raise ConfigError(f"model.fusion: 'none' takes one modality, got {tuple(modalities)}")


def _check_many(name):
  def check(modalities, temporal, options):
    del options
    if len(modalities) < 2:
      raise ConfigError(f'model.fusion: {name!r} needs two or more modalities, got {tuple(modalities)}')
    if name == 'mfn' and temporal != 'lstm':
      raise ConfigError(f"model.temporal: fusion 'mfn' runs on LSTMs, got {temporal!r}")
  return check


def _mfn(specs, feats, mask, train, *, temporal, options, streaming):
  del temporal
  y, _ = mfn_lib.MFN(layers=tuple(s.layers for s in specs), d_attention=int(options['d_attention']),
                     d_mem=int(options['d_mem']), hidden=int(options['hidden']), dropout=float(options['dropout']),
                     gates_see_memory=bool(options['gates_see_memory']), streaming=streaming,
                     name='mfn')(feats, mask, train)
  return y


register(Fusion('none', _concat, _check_one))
register(Fusion('concat', _concat, _check_many('concat')))
register(Fusion('mfn', _mfn, _check_many('mfn'),
                defaults=dict(d_attention=128, d_mem=32, hidden=32, dropout=0.0, gates_see_memory=True)))

BUILT_IN = tuple(REGISTRY)  # the fusions whose sub-configs every model config carries
