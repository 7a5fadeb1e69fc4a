"""ViBe background subtraction (Barnich & Van Droogenbroeck, IEEE TIP 20(6), 2011) in pure JAX.

Model: every pixel keeps `num_samples` past colour samples. A pixel is background when at least
`min_matches` samples lie inside the sphere of radius `radius` around its colour.

Choices (the paper's where it is explicit):

* Colour distance: Euclidean in the frame's colour space (RGB for (H, W, 3) frames, the gray level for
  (H, W) ones); a sample matches when `sum_c (v_c - s_c)^2 < radius^2` (strict, as the paper's
  Algorithm 1 `distance < R`). Computed exactly in int16: per-channel |v_c - s_c| clipped at `radius`
  (a clipped channel alone reaches radius^2, so clipping never changes the answer), squared and summed
  (int32 when 3 * radius^2 does not fit int16).
* Initialisation (`init`): each sample of pixel x is the value of a random 8-neighbour of x (the
  paper's Section IV-B; the pixel itself is not a source; edge pixels clamp to the image) in the
  initialising image: the recording's background plate when it has one, else the first frame.
* Update, conservative: only background pixels update their own model. With probability
  1/`subsampling` a background pixel writes its colour over one of its samples.
* Spatial propagation without write conflicts: the paper lets a background pixel p write its colour
  into the model of a random 8-neighbour q, so several p may hit the same q. Here every pixel q pulls
  instead: with probability 1/`subsampling` it picks one random 8-neighbour p and, if p is background
  in this frame, writes p's colour over one of its own samples. Each ordered pair (p, q) still
  transfers with probability 1 / (8 * subsampling) per frame, as in the push form, but q receives at
  most one value per frame, so the update is a per-pixel select (no scatter). Neighbours outside the
  image are never background. A foreground pixel can receive a background neighbour's colour (that
  is how ViBe absorbs ghosts) but its own colour never enters any model.
* Which sample is replaced: the paper draws the sample index per pixel. Here one index is drawn per
  frame for all own writes and another for all pulled writes, so an update rewrites two sample planes
  in place instead of selecting over all N planes (the update then costs ~1/15 as much memory
  traffic). Each pixel's model evolves exactly as in the paper (every write replaces a uniformly
  random sample, independent of the pixel's history, so sample lifetimes decay exponentially); only
  the slots of different pixels are correlated, which segmentation, a count over each pixel's own
  samples, cannot see. If both writes pick the same slot the own write wins.
* Randomness: one `jax.random.bits` call per frame gives the seeds and the two slots; per-pixel draws
  are a counter-based integer hash (Wellons' lowbias32) of the flat pixel index and a seed, a few
  uint32 ops per pixel: 16 bits -> update lottery (probability 1/subsampling, exact for powers of two,
  otherwise within 2^-16), 3 bits -> the neighbour's direction.

Samples are stored planar, (N, C, H, W) uint8, so each sample's channels are contiguous planes.
Frames are uint8 (H, W, C); masks are bool (H, W), True for foreground.
"""

import functools

import flax.struct
import jax
import jax.numpy as jnp

RADIUS = 20
SUBSAMPLING = 16
NUM_SAMPLES = 30
MIN_MATCHES = 2

# (dy, dx) of the 8-neighbours; the index is the random "direction".
NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@flax.struct.dataclass
class VibeState:
  """ViBe model: samples (N, H, W, C) uint8 plus the (static) parameters."""
  samples: jax.Array
  radius: int = flax.struct.field(pytree_node=False, default=RADIUS)
  subsampling: int = flax.struct.field(pytree_node=False, default=SUBSAMPLING)
  min_matches: int = flax.struct.field(pytree_node=False, default=MIN_MATCHES)


def _hash(x: jax.Array) -> jax.Array:
  """lowbias32: a bijective uint32 -> uint32 mixer with good avalanche."""
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x7FEB352D)
  x = x ^ (x >> 15)
  x = x * jnp.uint32(0x846CA68B)
  return x ^ (x >> 16)


def _pixel_bits(seed: jax.Array, shape: tuple[int, int]) -> jax.Array:
  """(H, W) uint32 pseudo-random bits from a uint32 seed."""
  h, w = shape
  index = jnp.arange(h * w, dtype=jnp.uint32).reshape(h, w)
  return _hash(index ^ _hash(seed))


def _below(bits: jax.Array, n: int, nbits: int) -> jax.Array:
  """Maps uniform `nbits`-bit integers to [0, n) by multiply-shift."""
  return ((bits & jnp.uint32((1 << nbits) - 1)) * jnp.uint32(n)) >> nbits


def _lottery(bits16: jax.Array, subsampling: int) -> jax.Array:
  """True with probability 1/subsampling from 16 uniform bits."""
  return (bits16 & jnp.uint32(0xFFFF)) < jnp.uint32(max(1, 65536 // subsampling))


def _shift(x: jax.Array, dy: int, dx: int, fill=None) -> jax.Array:
  """y[..., i, j] = x[..., i + dy, j + dx]; outside: `fill`, or the nearest edge pixel when None."""
  h, w = x.shape[-2:]
  pad = [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)]
  p = jnp.pad(x, pad, mode='edge') if fill is None else jnp.pad(x, pad, constant_values=fill)
  return p[..., 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]


def _select_neighbour(x: jax.Array, direction: jax.Array, fill=None) -> jax.Array:
  """Per pixel, the value of x (..., H, W) at its 8-neighbour `direction` (H, W) in [0, 8)."""
  out = _shift(x, *NEIGHBOURS[0], fill=fill)
  for k in range(1, 8):
    out = jnp.where(direction == k, _shift(x, *NEIGHBOURS[k], fill=fill), out)
  return out


def _planar(frame: jax.Array) -> jax.Array:
  """(H, W, C) or (H, W) uint8 -> (C, H, W) uint8."""
  frame = jnp.asarray(frame)
  if frame.dtype != jnp.uint8:
    raise TypeError(f'ViBe frames must be uint8, got {frame.dtype}')
  return frame[None] if frame.ndim == 2 else jnp.moveaxis(frame, -1, 0)


def init(key: jax.Array, frame: jax.Array, *, radius: int = RADIUS, subsampling: int = SUBSAMPLING,
         num_samples: int = NUM_SAMPLES, min_matches: int = MIN_MATCHES) -> VibeState:
  """Builds the model from one image (background plate, or the first frame).

  Args:
    key: PRNG key.
    frame: (H, W, C) or (H, W) uint8 initialising image.
    radius: matching sphere radius R in colour units (paper: 20).
    subsampling: time subsampling factor phi (paper: 16).
    num_samples: samples per pixel N (paper: 30).
    min_matches: cardinality threshold #min (paper: 2).
  Returns:
    VibeState with samples (N, C, H, W) uint8.
  """
  frame = _planar(frame)
  h, w = frame.shape[1:]
  seeds = jax.random.bits(key, (num_samples,), jnp.uint32)

  def one(seed):
    return _select_neighbour(frame, _below(_pixel_bits(seed, (h, w)), 8, 16))

  samples = jax.vmap(one)(seeds)
  return VibeState(samples=samples, radius=radius, subsampling=subsampling, min_matches=min_matches)


def _count_matches(samples: jax.Array, frame: jax.Array, radius: int, chunk: int = 10) -> jax.Array:
  """(H, W) uint8 (int32 for N > 255) number of samples (N, C, H, W) within the sphere around a (C, H, W) frame."""
  r = min(int(radius), 256)
  # |v - s| clipped at r: a clipped channel alone reaches r^2, so clipping never changes the answer,
  # and the clipped squares fit int16 for r <= 104 (int32 above).
  wide = jnp.int16 if 3 * r * r < 2 ** 15 else jnp.int32
  f = frame.astype(wide)

  def add(count, start):
    for s in samples[start:start + chunk]:
      d = jnp.minimum(jnp.abs(s.astype(wide) - f), r)
      # Explicit channel sum: XLA:CPU reductions over a short axis are slow.
      dist2 = functools.reduce(jnp.add, [d[c] * d[c] for c in range(d.shape[0])])
      count = count + (dist2 < r * r).astype(count.dtype)
    return count

  # Chunks of samples run as the branches of a switch inside a loop, for two reasons. The loop makes
  # XLA materialise the count once: unrolled whole, the 30-sample pass is fused into (and recomputed
  # by) every consumer of the mask. And static slices in the branches: a dynamic slice of the samples
  # fused into the body defeats vectorisation.
  branches = [functools.partial(add, start=a) for a in range(0, samples.shape[0], chunk)]
  count_dtype = jnp.uint8 if samples.shape[0] < 256 else jnp.int32
  return jax.lax.fori_loop(0, len(branches), lambda i, c: jax.lax.switch(i, branches, c),
                           jnp.zeros(frame.shape[1:], count_dtype))


def segment(state: VibeState, frame: jax.Array) -> jax.Array:
  """Foreground mask (H, W) bool of a uint8 (H, W, C) / (H, W) frame against the model (no update)."""
  return _count_matches(state.samples, _planar(frame), state.radius) < state.min_matches


def step(state: VibeState, frame: jax.Array, key: jax.Array) -> tuple[VibeState, jax.Array]:
  """Segments one frame and updates the model.

  Args:
    state: model from `init` or a previous `step`.
    frame: (H, W, C) or (H, W) uint8, same size as the model.
    key: PRNG key for this frame's random draws.
  Returns:
    (new state, mask (H, W) bool, True = foreground).
  """
  frame = _planar(frame)
  fg = _count_matches(state.samples, frame, state.radius) < state.min_matches
  bg = ~fg
  n, _, h, w = state.samples.shape
  seeds = jax.random.bits(key, (3,), jnp.uint32)
  own_bits = _pixel_bits(seeds[0], (h, w))
  pull_bits = _pixel_bits(seeds[1], (h, w))
  own_slot = _below(seeds[2], n, 16).astype(jnp.int32)
  pull_slot = _below(seeds[2] >> 16, n, 16).astype(jnp.int32)

  own = bg & _lottery(own_bits, state.subsampling)
  direction = _below(pull_bits >> 16, 8, 3)
  pull = _lottery(pull_bits, state.subsampling) & _select_neighbour(bg, direction, fill=False)
  pulled = _select_neighbour(frame, direction, fill=0)  # outside values are never pulled (bg is False)

  samples = state.samples
  plane = jax.lax.dynamic_index_in_dim(samples, pull_slot, 0, keepdims=False)
  samples = jax.lax.dynamic_update_index_in_dim(samples, jnp.where(pull, pulled, plane), pull_slot, 0)
  plane = jax.lax.dynamic_index_in_dim(samples, own_slot, 0, keepdims=False)
  samples = jax.lax.dynamic_update_index_in_dim(samples, jnp.where(own, frame, plane), own_slot, 0)
  return state.replace(samples=samples), fg


@functools.partial(jax.jit, static_argnames=('radius', 'subsampling', 'num_samples', 'min_matches'))
def run(key: jax.Array, frames: jax.Array, background: jax.Array | None = None, *, radius: int = RADIUS,
        subsampling: int = SUBSAMPLING, num_samples: int = NUM_SAMPLES,
        min_matches: int = MIN_MATCHES) -> jax.Array:
  """ViBe over a sequence with `lax.scan`.

  Args:
    key: PRNG key.
    frames: (T, H, W, C) or (T, H, W) uint8.
    background: optional (H, W, C) / (H, W) uint8 background plate to initialise from; None initialises
      from frames[0] (which is then segmented against itself: all background).
    radius, subsampling, num_samples, min_matches: see `init`.
  Returns:
    (T, H, W) bool foreground masks.
  """
  frames = jnp.asarray(frames)
  init_key, scan_key = jax.random.split(key)
  first = frames[0] if background is None else background
  state = init(init_key, first, radius=radius, subsampling=subsampling, num_samples=num_samples,
               min_matches=min_matches)
  keys = jax.random.split(scan_key, frames.shape[0])

  def body(s, xs):
    frame, k = xs
    return step(s, frame, k)

  _, masks = jax.lax.scan(body, state, (frames, keys))
  return masks
