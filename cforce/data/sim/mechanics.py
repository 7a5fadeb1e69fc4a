"""Planar mechanics of the simulated rig: tendon-driven distal section, sheath, stage and phantom.

Model (all lengths mm, forces N, moments N·mm, time s; world frame x right, y up, angles CCW):

* Catheter. A pseudo-rigid-body 3R model of the deflectable distal section (Su 2009: four rigid
  links of lengths 0.10/0.35/0.40/0.15 of the section, three torsional springs with stiffness
  coefficients 3.51/2.99/2.58 · EI/L). It was chosen over a discretised elastica because three
  joints reproduce the large-deflection tip pose of a cantilever within a few per cent at a cost
  that lets the whole dataset be integrated in pure Python. The last link carries the 4 mm tip
  electrode, so the tip axis is exactly the last link's direction. The section hangs off a straight
  proximal shaft that leaves the sheath at a fixed exit point; the shaft's base slides along the
  sheath axis by `s` (insert/withdraw), held by an axial spring (the body's flexure in the sheath)
  whose rest point is pulled back a little by tendon tension and drifts slowly (the operator's
  insert/withdraw). Generalised coordinates q = (θ1, θ2, θ3, s); a joint angle is positive when it
  bends the section counter-clockwise, towards the pull-wire. The sheath comes in from the right of
  the image roughly along the phantom surface, so pulling the wire curls the tip down onto the
  tissue and drags it towards the sheath (+X), releasing it drags it back (−X).
* Tendon. Tension T = k_T · max(0, x_t − r Σθ): the coil-sheathed pull-wire is a compliant
  transmission, so the tension follows the knob almost like a force source (≈ 0.95 N per mm of
  knob, about 12 N at the full 12.5 mm); it acts as the moment T·r on every joint. The knob is
  driven by a linear stage modelled as a first-order lag with a dead zone, and the knob-to-wire
  transmission has backlash (a play operator).
* Contact. The tip is a sphere of radius R at the distal end; the phantom is a half-plane whose
  surface line has orientation φ (−37°…−10°) and is carried upward by the force-sensor stage.
  Normal force is Hunt–Crossley, N = k_n δ^1.5 (1 + λ δ̇) ≥ 0 (Hertz for a 1 mm sphere on
  Ecoflex 00-30, with rate-dependent dissipation). Tangential force is an elasto-plastic (bristle)
  Coulomb model in the phantom's frame: the tissue shears elastically with stiffness k_t about an
  anchor until |F_t| reaches μ_s N (stick), then slides at μ_k N (slip) until the motion reverses.
  The anchor is state, so the force depends on the history (hysteresis), not on the current shape
  alone. Rolling of the tip moves the material contact point by R·Δψ.
* Dynamics. Joints and the slide carry viscous damping (the polymer and the sheath), making the
  system overdamped: D q̇ = Q(q, t). It is integrated with the linearly implicit Euler method
  (stable for the stiff contact) at STEP_S = 5 ms (two steps per force-log sample); the contact's
  dissipation enters the implicit damping matrix and the tangential anchor is updated after each
  step by return mapping onto the friction cone. Damping, actuator lag, dead zone and the
  Hunt–Crossley term give the force a rate-dependent (dynamic) component.
* Stage. The phantom starts a small random gap below the tip and rises at a random speed. When the
  measured (noisy) net force exceeds the detection threshold (0.03 N), the stage stops after a
  random controller latency (< 0.5 s) and is then held. Its overshoot sets the static preload.

Calibration: EI, k_T, the friction and stiffness ranges (presets.draw_sequence) and the stage's
overshoot were tuned so the `paper` preset's frame-synchronised force statistics fall within a
factor 1.5 of the paper's Table I; the outputs are not rescaled.

Force convention (what the rig's sensor reports): the force exerted by the tip ON THE PHANTOM,
in the phantom frame. Z is the surface normal pointing out of the tissue towards the catheter
(pressing gives Fz < 0); X is the surface tangent oriented towards increasing image x (dragging
the tissue to the right of the image gives Fx > 0).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

PRB_GAMMA = (0.10, 0.35, 0.40, 0.15)  # link lengths as fractions of the distal section
PRB_K = (3.51, 2.99, 2.58)  # joint stiffness coefficients, times EI/L

DETECT_THRESHOLD_N = 0.03
LOG_RATE_HZ = 100.0
STEP_S = 5e-3  # integration step


@dataclasses.dataclass(frozen=True)
class Catheter:
  """The catheter and its actuation (fixed for the rig)."""
  section_mm: float = 30.0  # deflectable distal section length L
  bending_stiffness: float = 140.0  # EI, N·mm² (polymer tube with braid and flat wire)
  tendon_offset_mm: float = 0.7  # pull-wire offset from the neutral axis r
  tendon_stiffness: float = 0.95  # k_T, N/mm (wire + coil + body compliance)
  joint_damping: float = 0.7  # N·mm·s/rad (≈ 0.05 s time constant for free bending)
  shaft_stiffness: float = 0.3  # axial spring of the body in the sheath, N/mm
  shaft_damping: float = 0.05  # N·s/mm
  shortening: float = 0.01  # axial pull-back of the body per newton of tension (force ratio)
  tip_radius_mm: float = 1.0

  @property
  def links(self) -> tuple[float, float, float, float]:
    return tuple(g * self.section_mm for g in PRB_GAMMA)

  @property
  def joint_stiffness(self) -> tuple[float, float, float]:
    return tuple(k * self.bending_stiffness / self.section_mm for k in PRB_K)


@dataclasses.dataclass(frozen=True)
class Sequence:
  """Everything random about one sequence's mechanics.

  Attributes:
    duration_s: simulated time (frames are taken inside it).
    exit_xy: sheath exit point (mm, world, y up).
    shaft_angle_deg: sheath axis orientation (CCW from +x).
    shaft_mm: visible proximal shaft length between sheath exit and distal section at s = 0.
    tissue_angle_deg: phantom surface orientation φ.
    amplitude_mm: peak-to-peak knob stroke A of the sinusoid.
    frequency_hz: knob frequency.
    knob_offset_mm: knob position at rest (pre-pull); the stroke runs from there to offset + A.
    insertion_mm, insertion_hz, insertion_phase: slow insert/withdraw of the body in the sheath.
    actuator_lag_s, dead_zone_mm, backlash_mm: knob actuation imperfections.
    gap_mm: initial normal gap between tip sphere and phantom surface.
    stage_speed_mm_s, stage_latency_s: stage rise speed and detection-to-stop latency.
    contact_along_mm: where along the phantom surface the tip lands (rendering only).
    k_n: Hertz stiffness (N/mm^1.5); hc_damping: Hunt–Crossley λ (s/mm).
    k_t: tangential tissue stiffness (N/mm); mu_s, mu_k: static and kinetic friction.
    noise_n: sensor noise STD per axis (N); bias_n: (2,) sensor offset left after taring (N).
  """
  duration_s: float
  exit_xy: tuple[float, float]
  shaft_angle_deg: float
  shaft_mm: float
  tissue_angle_deg: float
  amplitude_mm: float
  frequency_hz: float
  knob_offset_mm: float
  insertion_mm: float
  insertion_hz: float
  insertion_phase: float
  actuator_lag_s: float
  dead_zone_mm: float
  backlash_mm: float
  gap_mm: float
  stage_speed_mm_s: float
  stage_latency_s: float
  contact_along_mm: float
  k_n: float
  hc_damping: float
  k_t: float
  mu_s: float
  mu_k: float
  noise_n: float
  bias_n: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """Simulated mechanics.

  Attributes:
    t: (M,) float64 s, internal steps of STEP_S.
    q: (M, 4) float64 (θ1, θ2, θ3 rad, s mm).
    stage_mm: (M,) float64 stage rise.
    force: (M, 2) float64 true (Fx, Fz) N on the phantom, phantom frame.
    contact: (M,) bool.
    knob_mm: (M,) float64 knob position; tendon_mm: (M,) wire pull after backlash.
    tension_n: (M,) float64.
    log_t: (N,) float64 s, 100 Hz sensor log times; log_force: (N, 2) float64 measured N.
    surface_origin: (2,) world point on the surface line at stage = 0.
    held_stage_mm: stage rise once held.
    detect_time_s: time the threshold was crossed (nan if never).
    stop_time_s: time the stage stopped (the end of the trajectory if it never did).
  """
  t: np.ndarray
  q: np.ndarray
  stage_mm: np.ndarray
  force: np.ndarray
  contact: np.ndarray
  knob_mm: np.ndarray
  tendon_mm: np.ndarray
  tension_n: np.ndarray
  log_t: np.ndarray
  log_force: np.ndarray
  surface_origin: np.ndarray
  held_stage_mm: float
  detect_time_s: float
  stop_time_s: float


def knob_command(seq: Sequence, t: float) -> float:
  """Commanded knob position (mm): a sinusoid from the rest offset up to offset + A and back."""
  return seq.knob_offset_mm + 0.5 * seq.amplitude_mm * (1.0 - math.cos(2.0 * math.pi * seq.frequency_hz * t))


def insertion(seq: Sequence, t: float) -> float:
  """Rest point of the body's axial spring (mm): slow insert/withdraw, zero at t = 0."""
  w = 2.0 * math.pi * seq.insertion_hz
  return seq.insertion_mm * (math.sin(w * t + seq.insertion_phase) - math.sin(seq.insertion_phase))


def chain(cath: Catheter, seq: Sequence, q) -> np.ndarray:
  """Catheter joint points, (6, 2) world mm: sheath exit, section base, J1, J2, J3, tip end."""
  a = math.radians(seq.shaft_angle_deg)
  th1, th2, th3, s = (float(v) for v in q)
  x, y = seq.exit_xy
  pts = [(x, y)]
  for length, ang in ((seq.shaft_mm + s, a),) + tuple(zip(cath.links, (a, a + th1, a + th1 + th2,
                                                                        a + th1 + th2 + th3))):
    x, y = x + length * math.cos(ang), y + length * math.sin(ang)
    pts.append((x, y))
  return np.asarray(pts, np.float64)


class _Model:
  """Evaluates the generalised forces of one sequence; scalar Python for speed in the step loop."""

  def __init__(self, cath: Catheter, seq: Sequence):
    self.l = cath.links
    self.k = cath.joint_stiffness
    self.r = cath.tendon_offset_mm
    self.kT = cath.tendon_stiffness
    self.ks = cath.shaft_stiffness
    self.beta = cath.shortening
    self.R = cath.tip_radius_mm
    self.c = (cath.joint_damping,) * 3 + (cath.shaft_damping,)
    self.a = math.radians(seq.shaft_angle_deg)
    self.ca, self.sa = math.cos(self.a), math.sin(self.a)
    phi = math.radians(seq.tissue_angle_deg)
    self.tx, self.ty = math.cos(phi), math.sin(phi)
    self.nx, self.ny = -math.sin(phi), math.cos(phi)
    self.ex, self.ey = seq.exit_xy
    self.shaft = seq.shaft_mm
    self.seq = seq

  def kinematics(self, q):
    """Sphere centre C, tip direction ψ3, and ∂C/∂q as 4 (dx, dy) pairs."""
    th1, th2, th3, s = q
    l0, l1, l2, l3 = self.l
    d = self.shaft + s
    bx, by = self.ex + d * self.ca, self.ey + d * self.sa
    j1x, j1y = bx + l0 * self.ca, by + l0 * self.sa
    p1 = self.a + th1
    j2x, j2y = j1x + l1 * math.cos(p1), j1y + l1 * math.sin(p1)
    p2 = p1 + th2
    j3x, j3y = j2x + l2 * math.cos(p2), j2y + l2 * math.sin(p2)
    p3 = p2 + th3
    c3, s3 = math.cos(p3), math.sin(p3)
    cx, cy = j3x + (l3 - self.R) * c3, j3y + (l3 - self.R) * s3
    # Rotating everything distal of joint i counter-clockwise by dθ moves C by dθ·(−(Cy−Jy), Cx−Jx).
    jac = ((j1y - cy, cx - j1x), (j2y - cy, cx - j2x), (j3y - cy, cx - j3x), (self.ca, self.sa))
    return cx, cy, p3, jac


def simulate_mechanics(cath: Catheter, seq: Sequence, noise: np.ndarray, *, dt: float = STEP_S,
                       settle_s: float = 1.5, stage_enabled: bool = True,
                       surface_origin: tuple[float, float] | None = None) -> Trajectory:
  """Integrates one sequence.

  Args:
    cath: catheter constants.
    seq: the sequence's random draws.
    noise: (N, 2) float64 sensor noise (N) for the 100 Hz log samples, N = floor(duration·100)+1.
    dt: integration step (s); must divide the 10 ms log period.
    settle_s: time to settle the free catheter at the rest knob position before t = 0.
    stage_enabled: if False the phantom stays where it starts (used to probe the mechanics).
    surface_origin: place the surface line through this world point at stage 0 instead of a gap
      below the settled tip.

  Returns:
    The trajectory; t = 0 is when knob and stage start.
  """
  m = _Model(cath, seq)
  steps_per_log = int(round(1.0 / (LOG_RATE_HZ * dt)))
  if abs(steps_per_log * dt * LOG_RATE_HZ - 1.0) > 1e-9:
    raise ValueError(f"dt={dt} does not divide the log period")
  n_log = int(math.floor(seq.duration_s * LOG_RATE_HZ + 1e-9)) + 1
  if noise.shape != (n_log, 2):
    raise ValueError(f"noise must be ({n_log}, 2), got {noise.shape}")
  n_steps = (n_log - 1) * steps_per_log + 1

  r, kT, R = m.r, m.kT, m.R
  tx, ty, nx, ny = m.tx, m.ty, m.nx, m.ny

  # Relax the free catheter at the rest knob position (no contact) with the same dynamics.
  q = [0.0, 0.0, 0.0, 0.0]
  x_t = seq.knob_offset_mm
  for _ in range(int(settle_s / dt)):
    q = _free_step(m, q, x_t, 0.0, dt)
  cx0, cy0, _, _ = m.kinematics(q)
  if surface_origin is None:
    ox = cx0 - (R + seq.gap_mm) * nx + seq.contact_along_mm * tx
    oy = cy0 - (R + seq.gap_mm) * ny + seq.contact_along_mm * ty
  else:
    ox, oy = surface_origin

  t_arr = np.empty(n_steps)
  q_arr = np.empty((n_steps, 4))
  stage_arr = np.empty(n_steps)
  f_arr = np.empty((n_steps, 2))
  contact_arr = np.empty(n_steps, bool)
  knob_arr = np.empty(n_steps)
  tendon_arr = np.empty(n_steps)
  tension_arr = np.empty(n_steps)
  log_force = np.empty((n_log, 2))

  knob = seq.knob_offset_mm
  stage = 0.0
  stop_time = math.inf
  detect_time = math.nan
  anchor = None  # tangential anchor (material coordinate) while in contact
  slipping = False
  lag = max(seq.actuator_lag_s, dt)
  fx = fz = 0.0
  for i in range(n_steps):
    t = i * dt
    if i > 0:
      # Knob: first-order lag with a dead zone (the stage ignores errors below it).
      err = knob_command(seq, t) - knob
      if abs(err) > seq.dead_zone_mm:
        knob += (err - math.copysign(seq.dead_zone_mm, err)) * dt / lag
      # Backlash between knob and wire (play operator of width w).
      w = seq.backlash_mm
      x_t = min(max(x_t, knob - w), knob)
      stage_rate = seq.stage_speed_mm_s if stage_enabled and t < stop_time else 0.0
      stage += stage_rate * dt
      q, anchor, slipping, fx, fz = _contact_step(
          m, q, x_t, insertion(seq, t), ox, oy + stage, stage_rate, anchor, slipping, seq, dt)
    t_arr[i] = t
    q_arr[i] = q
    stage_arr[i] = stage
    f_arr[i] = (fx, fz)
    contact_arr[i] = anchor is not None
    knob_arr[i] = knob
    tendon_arr[i] = x_t
    tension_arr[i] = kT * max(0.0, x_t - r * (q[0] + q[1] + q[2]))
    if i % steps_per_log == 0:
      k = i // steps_per_log
      mx, mz = fx + noise[k, 0] + seq.bias_n[0], fz + noise[k, 1] + seq.bias_n[1]
      log_force[k] = (mx, mz)
      if stage_enabled and math.isnan(detect_time) and math.hypot(mx, mz) > DETECT_THRESHOLD_N:
        detect_time = t
        stop_time = t + seq.stage_latency_s
  return Trajectory(t=t_arr, q=q_arr, stage_mm=stage_arr, force=f_arr, contact=contact_arr,
                    knob_mm=knob_arr, tendon_mm=tendon_arr, tension_n=tension_arr,
                    log_t=t_arr[::steps_per_log].copy(), log_force=log_force,
                    surface_origin=np.array([ox, oy]), held_stage_mm=float(stage),
                    detect_time_s=detect_time, stop_time_s=min(stop_time, t_arr[-1]))


def _solve4(a, b):
  """Solves the 4×4 system a x = b (lists) by Gaussian elimination with partial pivoting."""
  a = [row[:] + [bi] for row, bi in zip(a, b)]
  for col in range(4):
    piv = max(range(col, 4), key=lambda rr: abs(a[rr][col]))
    a[col], a[piv] = a[piv], a[col]
    inv = 1.0 / a[col][col]
    for rr in range(col + 1, 4):
      f = a[rr][col] * inv
      if f:
        row, prow = a[rr], a[col]
        for cc in range(col, 5):
          row[cc] -= f * prow[cc]
  x = [0.0] * 4
  for rr in range(3, -1, -1):
    acc = a[rr][4]
    for cc in range(rr + 1, 4):
      acc -= a[rr][cc] * x[cc]
    x[rr] = acc / a[rr][rr]
  return x


def _internal(m: _Model, q, x_t: float, s_rest: float):
  """Elastic + tendon generalised forces Q_int and their Jacobian H_int (lists)."""
  k1, k2, k3 = m.k
  r, kT, ks, beta = m.r, m.kT, m.ks, m.beta
  stretch = x_t - r * (q[0] + q[1] + q[2])
  taut = stretch > 0.0
  tension = kT * stretch if taut else 0.0
  qf = [-k1 * q[0] + tension * r, -k2 * q[1] + tension * r, -k3 * q[2] + tension * r,
        -ks * (q[3] - s_rest) - beta * tension]
  h = [[0.0] * 4 for _ in range(4)]
  h[0][0], h[1][1], h[2][2], h[3][3] = -k1, -k2, -k3, -ks
  if taut:
    for i in range(3):
      for j in range(3):
        h[i][j] -= kT * r * r
      h[3][i] += beta * kT * r
  return qf, h


def _free_step(m: _Model, q, x_t: float, s_rest: float, dt: float):
  qf, h = _internal(m, q, x_t, s_rest)
  a = [[(m.c[i] if i == j else 0.0) - dt * h[i][j] for j in range(4)] for i in range(4)]
  dq = _solve4(a, [dt * v for v in qf])
  return [q[i] + dq[i] for i in range(4)]


def _material_u(m: _Model, cx: float, cy: float, p3: float, ox: float, oy: float) -> float:
  """Tangential slip coordinate: the tip's material contact point (rolling included) relative to
  the phantom's surface point (ox, oy), which moves with the stage."""
  return (cx - ox) * m.tx + (cy - oy) * m.ty + m.R * p3


def _contact_step(m: _Model, q, x_t, s_rest, ox, oy, stage_rate, anchor, slipping, seq: Sequence, dt):
  """One linearly implicit Euler step with contact; the phantom rises at stage_rate (mm/s).

  Returns:
    (q, anchor, slipping, Fx, Fz): the new state and the force of the tip on the phantom in the
    phantom frame (Fz = −N, Fx = −F_t); anchor is None when out of contact.
  """
  qf, h = _internal(m, q, x_t, s_rest)
  cx, cy, p3, jac = m.kinematics(q)
  nx, ny, tx, ty, R = m.nx, m.ny, m.tx, m.ty, m.R
  delta = R - ((cx - ox) * nx + (cy - oy) * ny)
  damp = [[0.0] * 4 for _ in range(4)]
  if delta > 0.0:
    g = [-(jx * nx + jy * ny) for jx, jy in jac]  # ∂δ/∂q
    hu = [jx * tx + jy * ty + (R if i < 3 else 0.0) for i, (jx, jy) in enumerate(jac)]  # ∂u/∂q
    sq = math.sqrt(delta)
    normal = seq.k_n * delta * sq
    u = _material_u(m, cx, cy, p3, ox, oy)
    if anchor is None:
      anchor = u
    ft = -seq.k_t * (u - anchor)
    limit = (seq.mu_k if slipping else seq.mu_s) * normal
    if abs(ft) > limit:
      ft = math.copysign(limit, ft)
    kn = 1.5 * seq.k_n * sq
    # Hunt–Crossley dissipation λ·k_n δ^1.5·δ̇ with δ̇ = g·q̇ + (stage rate)·n_y: the q̇ part enters
    # the implicit damping matrix, the stage's part the right-hand side.
    hc = seq.hc_damping * normal
    push = hc * stage_rate * ny
    for i in range(4):
      qf[i] += -(normal + push) * g[i] + ft * hu[i]
      for j in range(4):
        h[i][j] -= kn * g[i] * g[j] + seq.k_t * hu[i] * hu[j]
        damp[i][j] = hc * g[i] * g[j]
  a = [[(m.c[i] if i == j else 0.0) + damp[i][j] - dt * h[i][j] for j in range(4)] for i in range(4)]
  dq = _solve4(a, [dt * v for v in qf])
  q = [q[i] + dq[i] for i in range(4)]
  # Return mapping of the tangential anchor onto the friction cone at the new configuration.
  cx, cy, p3, _ = m.kinematics(q)
  delta_new = R - ((cx - ox) * nx + (cy - oy) * ny)
  if delta_new <= 0.0:
    return q, None, False, 0.0, 0.0
  u = _material_u(m, cx, cy, p3, ox, oy)
  if anchor is None:
    anchor = u
  elastic = seq.k_n * delta_new * math.sqrt(delta_new)
  # δ was taken with the stage already moved, so its own rate is added back.
  rate = (delta_new - max(delta, 0.0)) / dt + (stage_rate * ny if delta > 0.0 else 0.0)
  normal = max(0.0, elastic * (1.0 + seq.hc_damping * rate))
  ft = -seq.k_t * (u - anchor)
  limit = (seq.mu_k if slipping else seq.mu_s) * normal
  if abs(ft) > limit:
    ft = math.copysign(seq.mu_k * normal, ft)
    anchor = u + ft / seq.k_t
    slipping = True
  elif slipping and abs(ft) < seq.mu_k * normal * 0.999:
    slipping = False
  return q, anchor, slipping, -ft, -normal
