"""Figures of the paper's evaluation (Figs 6–9), drawn with matplotlib's Agg backend into PNG files.

Forces are in newtons; X is the tangential and Z the normal axis. Every function writes one file
atomically (temp name, then rename) and returns its path. The figures are `matplotlib.figure.Figure`s
outside pyplot: drawing them sets no global backend (a live `cforce.stream --plot` window in the same
process keeps its own), and importing this module costs nothing until a figure is drawn.
"""

from __future__ import annotations

import os
import pathlib
from typing import Mapping, Sequence

import numpy as np

AXIS_LABELS = ('X', 'Z')


def _subplots(*grid: int, **kwargs):
  """(figure, axes) like pyplot.subplots, on a Figure of its own that pyplot does not track."""
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
  fig = Figure(figsize=kwargs.pop('figsize'))
  return fig, fig.subplots(*grid, **kwargs)


def _save(fig, path: str | os.PathLike) -> pathlib.Path:
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name('.tmp-' + path.name)
  fig.savefig(tmp, dpi=120, format='png')  # a bare Figure draws on the Agg canvas
  os.replace(tmp, path)
  return path


def force_over_time(path: str | os.PathLike, t: np.ndarray, measured: np.ndarray,
                    predicted: np.ndarray, title: str,
                    baselines: Mapping[str, np.ndarray] | None = None,
                    band: tuple[tuple[np.ndarray, np.ndarray], float] | None = None) -> pathlib.Path:
  """Figs 6–7: predicted vs measured force of one sequence, one subplot per axis.

  Args:
    t: (T,) frame times, s. measured, predicted: (T, 2) force, N.
    baselines: {name: (T, 2) force, N} drawn as thin dotted lines beside the network's prediction.
    band: ((lo, hi) each (T, 2) N, nominal level) of the prediction's interval, drawn shaded.
  """
  fig, axes = _subplots(2, 1, figsize=(8, 5), sharex=True)
  for i, ax in enumerate(axes):
    if band is not None:
      (lo, hi), level = band
      ax.fill_between(t, lo[:, i], hi[:, i], color='tab:red', alpha=0.18, lw=0,
                      label=f'{100 * level:.0f} % interval')
    ax.plot(t, measured[:, i], color='k', lw=1.2, label='measured')
    for (name, b), color in zip((baselines or {}).items(), ('tab:gray', 'tab:blue', 'tab:green')):
      ax.plot(t, b[:, i], color=color, lw=0.9, ls=':', label=f'{name} baseline')
    ax.plot(t, predicted[:, i], color='tab:red', lw=1.0, ls='--', label='predicted')
    ax.set_ylabel(f'F{AXIS_LABELS[i].lower()} (N)')
    ax.grid(alpha=0.3)
  axes[0].legend(loc='best', fontsize=8)
  axes[0].set_title(title)
  axes[-1].set_xlabel('time (s)')
  fig.tight_layout()
  return _save(fig, path)


def calibration(path: str | os.PathLike, levels: Sequence[float], coverage: Mapping[str, Sequence[float]],
                title: str) -> pathlib.Path:
  """Nominal against empirical coverage of the intervals, one line per axis ({'x': [...], 'z': [...]}
  at `levels`), with the diagonal a calibrated interval lies on."""
  fig, ax = _subplots(figsize=(4.5, 4.2))
  ax.plot([0, 1], [0, 1], color='k', lw=0.8, ls=':', label='calibrated')
  for (axis, cov), color in zip(coverage.items(), ('tab:blue', 'tab:red')):
    ax.plot(levels, cov, marker='o', ms=3, color=color, label=f'F{axis}')
  ax.set_xlim(0, 1)
  ax.set_ylim(0, 1)
  ax.set_xlabel('nominal coverage')
  ax.set_ylabel('empirical coverage')
  ax.set_title(title, fontsize=8)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8, loc='upper left')
  fig.tight_layout()
  return _save(fig, path)


def error_histogram(path: str | os.PathLike, errors: np.ndarray, bins: int = 50) -> pathlib.Path:
  """Fig 9: histogram (as density) and a Gaussian-kernel density of the signed error per axis.

  Args:
    errors: (N, 2) predicted − measured force, N.
  """
  fig, axes = _subplots(1, 2, figsize=(9, 3.6))
  for i, ax in enumerate(axes):
    e = np.asarray(errors[:, i], np.float64)
    ax.hist(e, bins=bins, density=True, color='tab:blue', alpha=0.5, label='histogram')
    grid = np.linspace(e.min(), e.max(), 256) if e.max() > e.min() else np.array([e.min()])
    ax.plot(grid, _kde(e, grid), color='tab:blue', lw=1.5, label='density')
    ax.axvline(e.mean(), color='tab:red', lw=1, label=f'mean {e.mean():.4f} N')
    ax.axvline(np.median(e), color='tab:green', lw=1, ls='--', label=f'median {np.median(e):.4f} N')
    ax.set_xlabel(f'error {AXIS_LABELS[i]} (N)')
    ax.set_ylabel('density')
    ax.legend(fontsize=7)
  fig.tight_layout()
  return _save(fig, path)


def _kde(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
  """Gaussian kernel density of samples x at `grid`, Scott's bandwidth."""
  sd = x.std()
  h = 1.06 * sd * len(x) ** (-1 / 5) if sd > 0 else 1.0
  if len(x) > 20000:  # the density is a visual aid; a strided subsample keeps it O(20000·256)
    x = np.sort(x)[::len(x) // 20000 + 1]
  z = (grid[:, None] - x[None, :]) / h
  return np.exp(-0.5 * z * z).sum(1) / (len(x) * h * np.sqrt(2 * np.pi))


def error_boxplot(path: str | os.PathLike, abs_errors: Mapping[str, np.ndarray]) -> pathlib.Path:
  """Fig 8: box plot of |error| (both axes pooled, N) of several networks, whiskers at 1.5 IQR."""
  names: Sequence[str] = list(abs_errors)
  fig, ax = _subplots(figsize=(1.6 * len(names) + 2.5, 4))
  ax.boxplot([np.ravel(abs_errors[n]) for n in names], flierprops={'markersize': 2})
  ax.set_xticks(range(1, len(names) + 1), names, rotation=20, ha='right', fontsize=8)
  ax.set_ylabel('|error| (N)')
  ax.grid(axis='y', alpha=0.3)
  fig.tight_layout()
  return _save(fig, path)


def learning_curve(path: str | os.PathLike, sizes: Sequence[int],
                   series: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> pathlib.Path:
  """Test MAE (N) against the number of training sequences: {name: (mean per size, std per size)},
  drawn as lines with ±1 std bands on a log-2 x axis."""
  fig, ax = _subplots(figsize=(6, 4))
  x = np.asarray(sizes, np.float64)
  for (name, (mean, std)), color in zip(series.items(), ('tab:red', 'tab:blue', 'tab:gray', 'tab:green')):
    m, s = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    ax.plot(x, m, marker='o', color=color, label=name)
    ax.fill_between(x, m - s, m + s, color=color, alpha=0.15)
  ax.set_xscale('log', base=2)
  ax.set_xticks(x, [str(int(v)) for v in x])
  ax.set_xlabel('training sequences')
  ax.set_ylabel('test MAE (N)')
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  return _save(fig, path)
