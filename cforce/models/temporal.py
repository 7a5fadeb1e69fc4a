"""Temporal blocks by name: what runs over each stream's per-frame features, chosen by `model.temporal`.

A block is a `TemporalBlock`: a `build(layers, options, *, streaming, name)`, called inside the
estimator's compact scope, that returns a module (or a function of modules it creates there, named
`name`) mapping (x (B, T, D), mask (B, T) bool, train) to per-step outputs (B, T, D'), causal so that a
streamed network (`streaming=True`, state in the `carry` collection) equals the offline one; its own
sub-config `model.<name>` with its defaults (`options`); and an optional `check(options, d_model,
streaming)` that raises `ConfigError` for a configuration it cannot run. `register` adds one; the
Table-III blocks are 'lstm' and 'gru' (`cforce.models.recurrent`: stacks of the widths in
`model.<modality>_layers`) and 'transformer' (`cforce.models.transformer`, sub-config
`model.transformer`). A new block is one module and one `register` call.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping


from cforce import registry
from cforce.errors import ConfigError
from cforce.models import recurrent
from cforce.models import transformer as transformer_lib


@dataclasses.dataclass(frozen=True)
class TemporalBlock:
  name: str
  build: Callable[..., Callable]           # (layers, options, *, streaming, name) -> (x, mask, train) -> y
  defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # model.<name> sub-config
  uses_layers: bool = True                 # reads model.<modality>_layers (at least one)
  check: Callable[[Mapping[str, Any], int, bool], None] | None = None


REGISTRY: registry.Registry[TemporalBlock] = registry.Registry('temporal block', 'model.temporal')
register = REGISTRY.register
get = REGISTRY.lookup


def _recurrent(kind: str):
  def build(layers, options, *, streaming, name):
    del options
    stack = recurrent.RecurrentStack(kind, tuple(layers), streaming=streaming, name=name)
    return lambda x, mask, train=False: stack(x, mask)[0]  # per-step outputs; the carries stay inside
  return build


def _build_transformer(layers, options, *, streaming, name):
  del layers
  return transformer_lib.TransformerDecoder(
      num_layers=int(options['num_layers']), num_heads=int(options['num_heads']), mlp_dim=int(options['mlp_dim']),
      dropout=float(options['dropout']), causal=bool(options['causal']), streaming=streaming,
      window=int(options['stream_window']), name=name)


def _check_transformer(options, d_model: int, streaming: bool) -> None:
  heads = int(options['num_heads'])
  if not (heads > 0 and d_model % heads == 0):
    raise ConfigError(f"model.transformer.num_heads: {heads} heads do not divide the stream's model "
                      f'dimension {d_model}')
  if streaming and not bool(options['causal']):
    raise ConfigError('model.transformer.causal: a streamed transformer must be causal: a frame cannot '
                      'attend to frames that have not arrived')
  if streaming and int(options['stream_window']) < 1:
    raise ConfigError('model.transformer.stream_window: must be ≥ 1')


register(TemporalBlock('lstm', _recurrent('lstm')))
register(TemporalBlock('gru', _recurrent('gru')))
# stream_window: past steps a streamed (cforce.stream) transformer attends to, 25.6 s at 10 Hz
register(TemporalBlock('transformer', _build_transformer, uses_layers=False, check=_check_transformer,
                       defaults=dict(num_heads=1, mlp_dim=2, num_layers=1, dropout=0.0, causal=True,
                                     stream_window=256)))

BUILT_IN = tuple(REGISTRY)  # the blocks whose sub-configs every model config carries
