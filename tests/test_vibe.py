"""ViBe: unit properties on synthetic scenes, and segmentation quality on simulated recordings."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cforce.data import sim
from cforce.preprocess import vibe

H, W = 48, 64


def smooth_scene(seed: int = 0) -> np.ndarray:
  """A smooth RGB background (neighbouring pixels differ by far less than the radius)."""
  yy, xx = np.mgrid[0:H, 0:W]
  rng = np.random.default_rng(seed)
  base = rng.uniform(60, 160, 3)
  img = base + 20 * np.sin(xx / 9.0)[..., None] + 15 * np.cos(yy / 7.0)[..., None]
  return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def noisy(img: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
  return np.clip(np.rint(img + rng.normal(0, sigma, img.shape)), 0, 255).astype(np.uint8)


step = jax.jit(vibe.step)


def test_state_layout_and_paper_defaults():
  state = vibe.init(jax.random.key(0), smooth_scene())
  assert state.samples.shape == (30, 3, H, W) and state.samples.dtype == jnp.uint8
  assert (state.radius, state.subsampling, state.min_matches) == (20, 16, 2)


def test_init_samples_come_from_the_8_neighbourhood():
  rng = np.random.default_rng(0)
  img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)  # distinct values identify their source pixel
  samples = np.asarray(vibe.init(jax.random.key(1), img).samples)  # (N, C, H, W)
  pad = np.pad(img, ((1, 1), (1, 1), (0, 0)), mode='edge')
  hits = np.zeros((8,), int)
  for k, (dy, dx) in enumerate(vibe.NEIGHBOURS):
    src = np.moveaxis(pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W], -1, 0)
    hits[k] = (samples == src[None]).all(axis=1).sum()
  interior = np.moveaxis(samples, 1, -1)[:, 1:-1, 1:-1]
  own = (interior == img[None, 1:-1, 1:-1]).all(-1)
  assert hits.sum() >= samples.shape[0] * H * W  # every sample matches some neighbour
  assert own.mean() < 0.01  # the centre itself is not a source (only chance colour collisions)
  assert hits.min() > 0.8 * hits.mean()  # all eight directions used about equally


def test_static_scene_is_all_background():
  rng = np.random.default_rng(1)
  plate = smooth_scene()
  state = vibe.init(jax.random.key(0), plate)
  for t in range(5):
    state, mask = step(state, noisy(plate, rng), jax.random.key(t))
    assert not np.asarray(mask).any()


def test_pasted_object_is_exactly_the_foreground():
  rng = np.random.default_rng(2)
  plate = smooth_scene()
  state = vibe.init(jax.random.key(0), plate)
  truth = np.zeros((H, W), bool)
  truth[10:30, 20:41] = True
  frame = noisy(plate, rng)
  frame[truth] = (250, 10, 250)
  _, mask = step(state, frame, jax.random.key(3))
  np.testing.assert_array_equal(np.asarray(mask), truth)


def test_colour_distance_is_the_euclidean_sphere():
  plate = np.full((H, W, 3), 100, np.uint8)
  state = vibe.init(jax.random.key(0), plate)
  frame = plate.copy()
  frame[:, :W // 2] += 11   # |d| = 11 * sqrt(3) = 19.05 < 20: inside (L-inf 11, L1 33)
  frame[:, W // 2:] += 12   # |d| = 20.8 > 20: outside (L-inf 12 would still match)
  edge = plate.copy()
  edge[..., 0] += 19        # 19 < 20 on one channel: inside
  exact = plate.copy()
  exact[..., 0] += 20       # the sphere's surface: outside (strict)
  fg = np.asarray(vibe.segment(state, frame))
  assert not fg[:, :W // 2].any() and fg[:, W // 2:].all()
  assert not np.asarray(vibe.segment(state, edge)).any()
  assert np.asarray(vibe.segment(state, exact)).all()


def test_grayscale_frames():
  plate = smooth_scene()[..., 1]
  state = vibe.init(jax.random.key(0), plate)
  frame = plate.copy()
  frame[5:9, 5:9] = 255 - frame[5:9, 5:9]
  _, mask = step(state, frame, jax.random.key(1))
  assert state.samples.shape == (30, 1, H, W)
  assert np.asarray(mask)[5:9, 5:9].all() and np.asarray(mask).sum() == 16


def test_conservative_update_and_propagation_by_construction():
  """Foreground colours never enter any model; background pixels pull only from background ones.

  The plate is uniform 100; frames show background 110 (a match, so it is learnt) and an object of a
  colour that occurs nowhere else. With subsampling 1 every pixel updates every frame.
  """
  plate = np.full((H, W, 3), 100, np.uint8)
  obj = np.zeros((H, W), bool)
  obj[12:30, 16:40] = True
  frame = np.full((H, W, 3), 110, np.uint8)
  frame[obj] = (250, 10, 250)
  state = vibe.init(jax.random.key(0), plate, subsampling=1)
  for t in range(25):
    state, mask = step(state, frame, jax.random.key(100 + t))
    np.testing.assert_array_equal(np.asarray(mask), obj)
  s = np.moveaxis(np.asarray(state.samples), 1, -1)  # (N, H, W, 3)
  assert not (s == (250, 10, 250)).all(-1).any()  # no foreground value anywhere, own model included
  learnt = (s == 110).all(-1).any(0)  # pixels whose model received the new background value
  ring = obj & ~np.pad(obj[1:-1, 1:-1] & obj[:-2, 1:-1] & obj[2:, 1:-1] & obj[1:-1, :-2] & obj[1:-1, 2:]
                       & obj[:-2, :-2] & obj[:-2, 2:] & obj[2:, :-2] & obj[2:, 2:], 1)
  assert learnt[~obj].all()  # background pixels updated themselves
  assert learnt[ring].mean() > 0.9  # object pixels next to background received pulled values...
  assert not learnt[obj & ~ring].any()  # ...but no value travels through foreground


def test_update_rate_is_one_over_subsampling():
  plate = np.full((96, 128, 3), 100, np.uint8)
  frame = np.full_like(plate, 105)
  state = jax.jit(vibe.init)(jax.random.key(0), plate)
  state, _ = step(state, frame, jax.random.key(7))
  s = np.moveaxis(np.asarray(state.samples), 1, -1)[:, 1:-1, 1:-1]
  changed = (s == 105).all(-1).sum(0)
  assert changed.max() <= 2  # at most one own and one pulled sample per frame
  # Own write and pull each happen with probability 1/16 (interior pixels: all neighbours background).
  p_any = 1 - (15 / 16) ** 2
  assert abs((changed > 0).mean() - p_any) < 0.01
  assert abs(changed.mean() - 2 / 16) < 0.01


def test_run_matches_steps_and_vmaps_over_sequences():
  rng = np.random.default_rng(5)
  plates = np.stack([smooth_scene(1), smooth_scene(2)])
  frames = np.stack([[noisy(p, rng) for _ in range(6)] for p in plates])
  for k in range(2):
    for t in range(6):
      frames[k, t, 5 + 3 * t:15 + 3 * t, 10 + 2 * k:25 + 2 * k] = 240
  keys = jax.random.split(jax.random.key(0), 2)
  run = functools.partial(vibe.run, subsampling=2, num_samples=8)
  batched = np.asarray(jax.vmap(run)(keys, frames, plates))
  for k in range(2):
    np.testing.assert_array_equal(batched[k], np.asarray(run(keys[k], frames[k], plates[k])))
  # The scan equals stepping by hand with the same key schedule.
  init_key, scan_key = jax.random.split(keys[0])
  state = vibe.init(init_key, plates[0], subsampling=2, num_samples=8)
  for t, key in enumerate(jax.random.split(scan_key, 6)):
    state, mask = step(state, frames[0, t], key)
    np.testing.assert_array_equal(np.asarray(mask), batched[0, t])


def test_rejects_non_uint8_frames():
  with pytest.raises(TypeError, match='uint8'):
    vibe.init(jax.random.key(0), np.zeros((4, 4, 3), np.float32))


# Simulated recordings: the stage rises at the start of a sequence and stops at most 0.6 s (the
# simulator's largest controller latency) after contact is detected; the plate shows the held stage,
# so frames from then on are scored.
STAGE_SETTLED_S = 0.6


@pytest.fixture(scope='module')
def simulated():
  seqs = [sim.simulate_sequence(np.random.default_rng(seed), 30) for seed in (11, 12)]
  return [s for s in seqs if s.meta['contact_detect_time_s'] is not None]


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  return (a & b).sum((-2, -1)) / np.maximum((a | b).sum((-2, -1)), 1)


def test_foreground_matches_the_simulated_catheter(simulated):
  assert simulated
  for seq in simulated:
    settled = seq.frame_times >= seq.meta['contact_detect_time_s'] + STAGE_SETTLED_S
    assert settled.sum() >= 10
    truth = seq.truth['mask']
    plate = np.asarray(vibe.run(jax.random.key(0), seq.frames, seq.background))
    first = np.asarray(vibe.run(jax.random.key(0), seq.frames))
    # Initialised from frame 0 (samples from its pixels' 8-neighbours): only sharp edges, where no
    # two neighbours lie within the radius, are foreground in frame 0 itself.
    assert first[0].mean() < 0.01, first[0].mean()
    plate_iou, first_iou = iou(plate, truth)[settled], iou(first, truth)[settled]
    print(f'ViBe IoU after warm-up: plate init min {plate_iou.min():.3f} mean {plate_iou.mean():.3f}; '
          f'first-frame init mean {first_iou.mean():.3f}')
    assert plate_iou.min() >= 0.9
