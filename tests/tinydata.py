"""A tiny prepared dataset for the training tests, written with cforce.data.dataset (no simulator).

Each sequence shows a bright bar whose height follows a sinusoid s(t); the force is a linear function
of s(t) and the tip angle is 20·s(t) degrees, so a model can learn it from either modality.
"""

import pathlib

import numpy as np

from cforce.data import dataset


def tiny_examples(num: int = 12, size: int = 16, seed: int = 0) -> list[dict]:
  rng = np.random.default_rng(seed)
  out = []
  for i in range(num):
    t = int(rng.integers(10, 34))
    amp, freq = float(rng.uniform(1, 12)), float(rng.uniform(0.2, 1.0))
    times = np.arange(t, dtype=np.float32) * 0.1
    s = np.sin(2 * np.pi * freq * times + rng.uniform(0, 6)) * amp / 12
    shape = np.zeros((t, size, size, 3), np.uint8)
    rows = np.clip(np.round((s + 1) / 2 * (size - 4)).astype(int), 0, size - 4)
    for k, r in enumerate(rows):
      shape[k, r:r + 3, 2:size - 2] = 200
    flow = np.full((t, size, size, 2), 128, np.uint8)
    flow[1:, ..., 1] = np.clip(128 + 40 * np.diff(s)[:, None, None], 0, 255).astype(np.uint8)
    force = np.stack([0.05 * s, -0.1 * s - 0.05], 1).astype(np.float32)
    out.append({
        'shape': shape, 'flow': flow, 'angle': (20 * s).astype(np.float32), 'force': force,
        'frame_times': times, 'length': np.int32(t), 'amplitude_mm': np.float32(amp),
        'frequency_hz': np.float32(freq), 'tissue_angle_deg': np.float32(rng.uniform(-37, -10)),
        'name': f'seq{i:03d}',
    })
  return out


def write_tiny_dataset(data_dir: pathlib.Path, num: int = 12, size: int = 16, seed: int = 0) -> pathlib.Path:
  examples = tiny_examples(num, size, seed)
  meta = {'image_size': size, 'flow_stack': 2, 'flow_bound': 20.0, 'num_sequences': num}
  dataset.write(data_dir, image_size=size, metadata=meta, examples=lambda: iter(examples), progress=False)
  return data_dir


def simulate_and_prepare(root: pathlib.Path, num: int, seed: int) -> pathlib.Path:
  """`num` simulated 'small' recordings in root/raw, prepared at 16 px (flow stack 2, TV-L1 at 1/8
  resolution) into root/prepared; returns the prepared dataset's folder."""
  from cforce import preparation as prepare  # pylint: disable=g-import-not-at-top
  from cforce.data import sim  # pylint: disable=g-import-not-at-top
  sim.simulate_dataset(root / 'raw', num, seed=seed, preset='small', progress=False)
  return prepare.prepare(root / 'raw', root / 'prepared', image_size=16, flow_stack=2, flow_scale=0.125,
                         progress=False)


# XLA's CPU backend at its lowest optimization level: the tests' networks are tiny, so compiling
# them, not running them, is what takes their time, and at level 0 it takes about a quarter less.
# Every test process and every command a test starts uses it (numbers compared within a test come
# from the same level).
XLA_TEST_FLAGS = '--xla_backend_optimization_level=0'


def xla_flags(host_devices: int = 0) -> str:
  """XLA_FLAGS for a command a test starts: the tests' level, and `host_devices` CPU devices (0: the
  default one)."""
  return XLA_TEST_FLAGS + (f' --xla_force_host_platform_device_count={host_devices}' if host_devices else '')


def use_compilation_cache() -> str:
  """Points JAX's persistent compilation cache at one folder shared by the training test files, so
  the tiny networks' steps are compiled once per machine rather than once per test file."""
  import tempfile  # pylint: disable=g-import-not-at-top
  import jax  # pylint: disable=g-import-not-at-top
  path = str(pathlib.Path(tempfile.gettempdir()) / 'cforce-test-jax-cache')
  jax.config.update('jax_compilation_cache_dir', path)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)
  return path
