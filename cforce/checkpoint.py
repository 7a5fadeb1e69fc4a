"""Checkpoints of a training run: Orbax `CheckpointManager`s behind one small class.

Layout under the run directory DIR:
  DIR/config.json              the run's config (written before the first checkpoint)
  DIR/checkpoints/latest/<step>/  the last `keep` epochs' training states (resume from here)
  DIR/checkpoints/best/<step>/    the state with the lowest validation MAE so far (one kept)

A state is any pytree of arrays (the trainer's is {'params', 'opt_state', 'step', ...}); it is saved with
`ocp.args.StandardSave` and restored with `ocp.args.StandardRestore` against a template of the same
structure. Restoring into a template whose parameter tree differs (another network, other sizes) raises
`CheckpointError` naming the first differing parameter.

Every step folder gets `cforce_digest.json` once Orbax has committed it: the size and BLAKE2b digest
of each of its files. Restoring checks them first, so a file truncated or changed since (which Orbax
may read without an error) counts as damage, like a file that is missing. Steps written before the
digest existed are read unchecked.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pathlib
import sys
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from cforce.errors import CheckpointError, ConfigError, os_error_of, quiet_loggers
from cforce.io import atomic_write_text

CONFIG_FILE = 'config.json'
DIGEST_FILE = 'cforce_digest.json'


def save_config(workdir: str | os.PathLike, config: ml_collections.ConfigDict) -> pathlib.Path:
  """Writes DIR/config.json atomically; returns its path."""
  return atomic_write_text(pathlib.Path(workdir) / CONFIG_FILE,
                           config.to_json_best_effort(indent=2, sort_keys=True) + '\n')


def load_config(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
  """The config saved by `save_config` (lists come back as tuples, as the experiment files write them),
  with the fields added since it was saved filled in (`cforce.configs.complete`)."""
  path = pathlib.Path(workdir) / CONFIG_FILE
  if not path.is_file():
    raise ConfigError(f'{path}: no saved config (is {workdir} a training run directory?)')
  try:
    raw = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise ConfigError(f'{path}: not valid JSON ({e.msg} at line {e.lineno})') from None

  def to_tuples(x):
    if isinstance(x, dict):
      return {k: to_tuples(v) for k, v in x.items()}
    if isinstance(x, list):
      return tuple(to_tuples(v) for v in x)
    return x

  from cforce import configs  # pylint: disable=g-import-not-at-top  (configs -> models -> this module)
  return configs.complete(ml_collections.ConfigDict(to_tuples(raw)))


def _path_str(path) -> str:
  parts = []
  for k in path:
    for attr in ('key', 'name', 'idx'):
      if hasattr(k, attr):
        parts.append(str(getattr(k, attr)))
        break
  return '/'.join(parts)


def _leaf_shapes(tree) -> dict[str, tuple[int, ...]]:
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  return {_path_str(p): tuple(getattr(v, 'shape', np.shape(v))) for p, v in leaves}


def check_same_tree(saved, expected, where: str) -> None:
  """Raises CheckpointError when two parameter trees differ in a path or a shape."""
  a, b = _leaf_shapes(saved), _leaf_shapes(expected)
  missing = sorted(set(b) - set(a))
  extra = sorted(set(a) - set(b))
  if missing or extra:
    what = (f'lacks parameter {missing[0]}' if missing else f'has unexpected parameter {extra[0]}')
    raise CheckpointError(f'{where}: checkpoint {what} ({len(missing)} missing, {len(extra)} unexpected) '
                          '— it was written by another model')
  for k in sorted(b):
    if a[k] != b[k]:
      raise CheckpointError(f'{where}: parameter {k} has shape {a[k]} in the checkpoint but {b[k]} in '
                            'the model — it was written by another model')


class _Damaged(Exception):
  """A checkpoint step whose files cannot be read."""

  def __init__(self, where: str, error: BaseException):
    super().__init__(where)
    self.where = where
    lines = str(error).strip().splitlines()
    self.reason = f'{type(error).__name__}: {lines[0][:160]}' if lines else type(error).__name__


def _file_digests(step_dir: pathlib.Path) -> dict[str, list]:
  """{relative path: [size in bytes, BLAKE2b hex]} of every file under a step folder but the digest."""
  out = {}
  for f in sorted(step_dir.rglob('*')):
    if f.is_file() and f.name != DIGEST_FILE:
      h = hashlib.blake2b(digest_size=16)
      with open(f, 'rb') as fh:
        for block in iter(lambda: fh.read(1 << 20), b''):
          h.update(block)
      out[str(f.relative_to(step_dir))] = [f.stat().st_size, h.hexdigest()]
  return out


def _write_digest(step_dir: pathlib.Path) -> None:
  atomic_write_text(step_dir / DIGEST_FILE, json.dumps(_file_digests(step_dir), indent=0) + '\n')


def _check_digest(step_dir: pathlib.Path, where: str) -> None:
  """Raises _Damaged when a file of the step differs from (or is missing against) its digest."""
  try:
    want = json.loads((step_dir / DIGEST_FILE).read_text())
  except FileNotFoundError:
    return  # written before digests, or killed between Orbax's commit and the digest
  except (OSError, ValueError) as e:
    raise _Damaged(where, ValueError(f'{DIGEST_FILE} unreadable ({e})')) from None
  have = _file_digests(step_dir)
  for rel, (size, digest) in want.items():
    if rel not in have:
      raise _Damaged(where, FileNotFoundError(f'{rel} is missing'))
    if have[rel][0] != size:
      raise _Damaged(where, ValueError(f'{rel} has {have[rel][0]} bytes, {size} when written'))
    if have[rel][1] != digest:
      raise _Damaged(where, ValueError(f'{rel} differs from its digest (changed since written)'))


def _move_aside(step_dir: pathlib.Path) -> None:
  """Renames a damaged step folder out of Orbax's sight (kept for inspection, not deleted)."""
  target = step_dir.with_name(f'{step_dir.name}.damaged')
  n = 1
  while target.exists():
    target, n = step_dir.with_name(f'{step_dir.name}.damaged{n}'), n + 1
  if step_dir.exists():
    step_dir.rename(target)


class Checkpoints:
  """Latest-N and best-by-validation-MAE checkpoints of one run directory."""

  def __init__(self, workdir: str | os.PathLike, keep: int = 3):
    root = pathlib.Path(workdir).absolute() / 'checkpoints'
    self.latest_dir = root / 'latest'
    self.best_dir = root / 'best'
    opts = dict(create=True, enable_async_checkpointing=False)
    # The handler is named up front so a fresh manager can read metadata before any save/restore.
    self._latest = ocp.CheckpointManager(
        self.latest_dir, options=ocp.CheckpointManagerOptions(max_to_keep=max(1, keep), **opts),
        item_handlers=ocp.StandardCheckpointHandler())
    self._best = ocp.CheckpointManager(
        self.best_dir, options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts),
        item_handlers=ocp.StandardCheckpointHandler())

  def latest_step(self) -> int | None:
    return self._latest.latest_step()

  def best_step(self) -> int | None:
    return self._best.latest_step()

  def all_steps(self) -> list[int]:
    return sorted(set(self._latest.all_steps()) | set(self._best.all_steps()))

  def save(self, step: int, state: Any, *, metrics: dict | None = None, is_best: bool = False) -> None:
    """Saves `state` as the latest checkpoint at `step` (and as the best one when `is_best`).

    A checkpoint already at `step` (a step trained again after a fallback past a damaged one) is
    replaced.
    """
    for mgr, wanted in ((self._latest, True), (self._best, is_best)):
      if wanted and step in mgr.all_steps():
        mgr.delete(step)
    where = str(self.latest_dir.parent / f'*/{step}')
    try:
      # Orbax logs a failed write from each of its threads; the error below is the one line kept.
      with quiet_loggers('absl', 'asyncio'):
        self._latest.save(step, args=ocp.args.StandardSave(state), metrics=metrics, force=True)
        if is_best:
          self._best.save(step, args=ocp.args.StandardSave(state), metrics=metrics, force=True)
        self._latest.wait_until_finished()
        self._best.wait_until_finished()
    except (OSError, ValueError) as e:
      # A full disk, say: reported as an OSError without a file, or as TensorStore's status error.
      os_error = (e if e.filename else OSError(e.errno, e.strerror or str(e), where)) \
          if isinstance(e, OSError) else os_error_of(e, where)
      if os_error is None:
        raise
      # Orbax's other threads go on failing and logging while the command exits on this one line.
      for name in ('absl', 'asyncio'):
        logging.getLogger(name).setLevel(logging.CRITICAL)
      raise os_error from e
    if jax.process_index() == 0:  # the step folders are shared by every process of a run
      for mgr, wanted in ((self._latest, True), (self._best, is_best)):
        if wanted:
          _write_digest(pathlib.Path(mgr.directory) / str(step))

  def _manager_for(self, which: str | int) -> tuple[ocp.CheckpointManager, int]:
    if which == 'latest':
      step, mgr = self.latest_step(), self._latest
    elif which == 'best':
      step, mgr = self.best_step(), self._best
    else:
      try:
        step = int(which)
      except ValueError:
        raise CheckpointError(f"checkpoint {which!r} is not 'best', 'latest' or a step number") from None
      if step in self._latest.all_steps():
        mgr = self._latest
      elif step in self._best.all_steps():
        mgr = self._best
      else:
        raise CheckpointError(f'{self.latest_dir.parent}: no checkpoint at step {step} '
                              f'(have {self.all_steps()})')
    if step is None:
      raise CheckpointError(f'{mgr.directory}: no {which} checkpoint')
    return mgr, step

  def _restore_one(self, mgr: ocp.CheckpointManager, step: int, template: Any) -> Any:
    """One checkpoint, checked against `template`'s params first (None: as saved). Raises
    CheckpointError for another model's checkpoint and _Damaged for one that cannot be read."""
    where = f'{mgr.directory}/{step}'
    _check_digest(pathlib.Path(where), where)
    try:
      saved = mgr.item_metadata(step)
    except Exception as e:  # pylint: disable=broad-except  (Orbax raises many kinds on damaged files)
      raise _Damaged(where, e) from None
    saved = getattr(saved, 'tree', saved)
    if isinstance(template, dict) and 'params' in template:
      if not isinstance(saved, dict) or 'params' not in saved:
        raise _Damaged(where, ValueError('holds no params'))
      check_same_tree(saved['params'], template['params'], where)
    if template is None:
      # As saved, onto this process's first device: a checkpoint written on a mesh of many devices
      # reads back on a machine with one.
      device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
      template = jax.tree_util.tree_map(
          lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device) if hasattr(m, 'shape') else m, saved)
    try:
      return mgr.restore(step, args=ocp.args.StandardRestore(template))
    except Exception as e:  # pylint: disable=broad-except
      raise _Damaged(where, e) from None

  def _restore(self, which: str | int, template: Any) -> tuple[Any, int]:
    """'latest' falls back to the newest intact checkpoint, with a warning naming each damaged one,
    which is moved aside (`<step>.damaged`) so that training can write that step again; 'best' or a
    step number that cannot be read is one CheckpointError naming it and the steps available."""
    mgr, step = self._manager_for(which)
    candidates = sorted(mgr.all_steps(), reverse=True) if which == 'latest' else [step]
    damaged = []
    for s in candidates:
      try:
        state = self._restore_one(mgr, s, template)
      except _Damaged as e:
        damaged.append(e)
        continue
      for d in damaged:
        print(f'cforce: WARNING: checkpoint {d.where} is damaged ({d.reason}); moved aside, using step {s}',
              file=sys.stderr)
        if jax.process_index() == 0:  # one rename; the other processes of a run see its result
          _move_aside(pathlib.Path(d.where))
      if damaged:
        mgr.reload()
      return state, s
    first = damaged[0]
    raise CheckpointError(f'{first.where}: damaged checkpoint ({first.reason}); '
                          f'{"no intact one left" if which == "latest" else "available: " + str(self.all_steps())}'
                          f'{" in " + str(mgr.directory) if which == "latest" else " (try --checkpoint latest or a step)"}')

  def restore(self, template: Any, which: str | int = 'latest') -> tuple[Any, int]:
    """Restores into `template`'s structure (arrays or ShapeDtypeStructs); returns (state, step).
    A damaged 'latest' falls back to the newest intact checkpoint (see `_restore`)."""
    return self._restore(which, template)

  def restore_raw(self, which: str | int = 'best') -> tuple[Any, int]:
    """Restores a checkpoint as saved (NumPy leaves), without a template; returns (state, step)."""
    return self._restore(which, None)

  def close(self) -> None:
    self._latest.close()
    self._best.close()
