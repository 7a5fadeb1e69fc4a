"""Parts chosen by name from a config: one small registry type for the preprocessing stages, the
temporal blocks and the fusions."""

from __future__ import annotations

from typing import Generic, TypeVar

from cforce.errors import ConfigError

T = TypeVar('T')


class Registry(dict, Generic[T]):
  """name -> part. `register(part)` adds a part under its `.name`; `lookup(name)` is one `ConfigError`
  line naming `field` and the registered names when `name` is unknown."""

  def __init__(self, what: str, field: str):
    super().__init__()
    self.what, self.field = what, field

  def register(self, part: T, *, replace: bool = False) -> T:
    if part.name in self and not replace:
      raise ValueError(f'a {self.what} named {part.name!r} is registered already')
    self[part.name] = part
    return part

  def lookup(self, name: str) -> T:
    if name not in self:
      raise ConfigError(f'{self.field}: must be one of {", ".join(map(repr, self))}, got {name!r}')
    return self[name]
