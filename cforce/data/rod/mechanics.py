"""Planar Cosserat-rod mechanics of the catheter rig (PyElastica): shaft, tendon-driven section, tip.

Model (outputs in mm, N, s; world frame x right, y up, angles CCW; the bending plane is z = 0 and
the camera looks along −z; internally SI, converted at the boundary):

* Catheter. One Cosserat rod (PyElastica's `CosseratRod`, shear and extension included) from its
  base, `inside_mm` inside the sheath, to the tip: a stiff proximal shaft, the deflectable section
  (the distal `deflect_mm` short of the tip electrode; EI ≈ 140 N·mm²) and the metal tip electrode
  (`tip_mm`, EI ×50: practically rigid). Element lengths are ≈ 1.45 mm in the section and tip and
  ≈ 2 mm in the shaft, with nodes on the part boundaries; a Voronoi joint between two parts takes
  the series (length-weighted harmonic) bending stiffness. Extension and shear stiffness are the
  section's (EA = E_section·A, GA = E_section·A/3 · 27/28) along the whole rod, so only bending
  differs between the parts (and the step is not set by the stiff tip's extension). No gravity (the catheter is about neutrally buoyant, and mass
  scaling, below, would inflate it).
* Tendon. The pull-wire runs at offset r parallel to the neutral axis through the section and is
  anchored at the tip electrode's base. Cutting the rod anywhere in the section, the wire pulls on
  the distal part with T along the local tangent at offset r, so (as in the tendon-driven
  continuum-robot models, e.g. Rucker & Webster 2011, for straight routing) it loads the backbone
  with the constant internal moment T·r along the section and the axial compression T: a couple +T·r
  (about +z, curling the tip counter-clockwise) on the tip's first element and −T·r on the shaft's
  last, and on each section element a pair of forces ±T·t̂ at its two nodes (the wire's wrapping
  pressure T·(t̂_j − t̂_{j−1}) on the interior nodes; the sum over the rod is zero). The wire's path
  shortens by r·Δθ when the section bends by Δθ, so with a compliant transmission of stiffness k_T
  (N per mm of knob) T = k_T·max(0, x − r·Δθ), where the knob position x follows the command
  offset + A·(1 − cos 2πft)/2 through a first-order lag (τ 0.05–0.3 s).
* Sheath and slide. The base node's position is prescribed on the sheath axis, s(t) = a slow
  sinusoid (insert/withdraw, ≤ 0.5 mm) minus a pull-back β·T (the tendon's reaction compresses the
  body), and its orientation is clamped. Nodes behind the exit plane are held on the axis by a stiff
  frictionless lateral penalty (the sheath's lumen); the visible catheter begins at the exit.
* Phantom and contact. The half-plane below a line of orientation φ (the tissue angle) through
  `surface_origin + (0, stage)`; the stage starts a gap (0.1–1 mm) below the catheter and rises at
  3.5–4.5 mm/s until the measured net force exceeds 0.03 N, then stops after a latency
  (0.3–0.55 s) and is held. Every node outside the sheath is a sphere of the rod's radius (for the
  last node, the tip's rounded cap: a sphere whose centre is one radius behind the tip end) pressed
  into the tissue by a penalty: Hunt–Crossley N = k_n·δ^1.5·(1 + λ·δ̇) ≥ 0. Friction is an
  elasto-plastic (bristle) Coulomb model per node: the tissue shears with stiffness k_t (and a
  Kelvin–Voigt damping k_t·1 ms) about an anchor fixed in the phantom until the tangential force
  reaches μ_s·N (stick), then slides at μ_k·N (slip, μ_k = 0.8–0.95 μ_s) until the motion reverses;
  the material contact point includes rolling (r·ψ, ψ the element's angle) and the friction's
  couple r·f_t acts on the elements. The anchors are state, so the force shows hysteresis.
* Dynamics. PyElastica's Cosserat kernels (internal forces and torques, accelerations, the
  position-Verlet kinematic update with Rodrigues rotations) are driven by one numba loop instead
  of PyElastica's Python system collection, whose per-step overhead (≈ 80 µs, against ≈ 10 µs for
  the whole step here) would forbid the small explicit step STEP_S = 10 µs. Quasi-static: the
  masses are scaled uniformly (×≈ 40 for the nominal catheter) so that the stiffest translational
  mode sits at ω·dt = CFL, and each element's rotary inertia is raised until its stiffest rotational
  mode does too (rotary inertia is irrelevant to the statics); velocities and spins are damped
  analytically each step (as PyElastica's AnalyticalLinearDamper, v ← v·exp(−ν·dt), ν = 60/s, near
  critical for the first bending mode: a free bend settles within a camera frame). The contact's dissipation
  (Hunt–Crossley and bristle damping) is integrated exactly on the node's relative velocity after
  the kick, since an explicit one would be unstable on nodes of scaled mass.

Measured on the 2-core development machine (loaded by other jobs; process CPU time): 0.10–0.13 s
of CPU per 0.1 s simulated (one camera frame), physics alone. Numba compiles the loop once per
machine and caches it on disk: ≈ 45 s with an empty cache (PyElastica's own kernels included;
≈ 15 s when only this module changed), ≈ 0.3 s per process afterwards. Inertia check (the same
sequence at dt/2 and dt/4, i.e. mass scaling /4 and /16, stage stop time held equal): frictionless,
the frame forces differ by < 1 mN RMS (inertia negligible); with friction, Fz differs by 4–10 mN
RMS and Fx by 15–20 mN RMS (of |Fx| ≈ 50 mN RMS), and the difference does not shrink with the mass:
while the tip slips, the split of the tangential load between stuck and slipping nodes depends on
the integration (an open issue).

Force convention (what the rig's sensor reports, as in cforce.data.sim.mechanics): the force of the
catheter ON THE PHANTOM, summed over the contact nodes, in the phantom frame: Z is the surface
normal pointing out of the tissue towards the catheter (pressing gives Fz < 0), X is the surface
tangent oriented towards increasing image x (dragging the tissue to the right gives Fx > 0).
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np
from elastica.rod import cosserat_rod as _cr
from elastica.rod import data_structures as _ds
from elastica.rod.cosserat_rod import CosseratRod

DETECT_THRESHOLD_N = 0.03
LOG_RATE_HZ = 100.0
FREQUENCIES_HZ = (0.02, 0.05, 0.1, 0.15, 0.2, 0.25)
MAX_STROKE_MM = 12.5
MAX_PREPULL_MM = 4.0
TISSUE_ANGLE_RANGE_DEG = (-37.0, -10.0)
STEP_S = 1e-5  # explicit step (s); stable with the mass scaling below
CFL = 1.4  # ω_max·dt the mass scaling aims at (position Verlet is stable below 2)
AXIAL_FACTOR = 1.0  # EA / (E_section·A): the braid stiffens the tube axially
DAMPING_PER_S = 60.0  # ν of the analytical damper on node velocities and element spins (1/s)
BRISTLE_RELAX_S = 1e-3  # tissue shear relaxation time: bristle damping = k_t × this
SHEATH_STIFFNESS_N_MM = 20.0  # lateral penalty holding the nodes inside the sheath
SECTION_ELEMENT_MM = 1.45
SHAFT_ELEMENT_MM = 2.0
SETTLE_S = 0.4  # free relaxation at the rest knob before t = 0
MM = 1e-3


# ----------------------------------------------------------------------------------------------
# Draws.


@dataclasses.dataclass(frozen=True)
class Catheter:
  """Geometry and stiffness of one catheter (lengths mm, EI N·mm², density kg/m³).

  Attributes:
    length_mm: free length past the sheath exit at slide 0 (shaft + section + tip).
    deflect_mm: deflectable section (between the shaft and the tip electrode).
    tip_mm: tip electrode (rigid metal, rounded cap of the rod's radius).
    diameter_mm: outer diameter (6–9 Fr).
    inside_mm: length of rod inside the sheath, base node to exit.
    ei_deflect: bending stiffness EI of the section.
    shaft_ratio, tip_ratio: EI of the shaft and of the tip electrode relative to the section.
    tendon_offset_mm: pull-wire offset r from the neutral axis.
    pullback_mm_per_n: base pull-back per newton of tension (the body's axial compliance in the sheath).
    density: of the tube (mass scaling applies on top).
  """
  length_mm: float = 50.0
  deflect_mm: float = 32.0
  tip_mm: float = 4.0
  diameter_mm: float = 2.33
  inside_mm: float = 4.0
  ei_deflect: float = 140.0
  shaft_ratio: float = 6.0
  tip_ratio: float = 50.0
  tendon_offset_mm: float = 0.7
  pullback_mm_per_n: float = 0.03
  density: float = 1100.0

  @property
  def radius_mm(self) -> float:
    return 0.5 * self.diameter_mm

  @property
  def second_moment_mm4(self) -> float:
    """I = π r⁴ / 4 (mm⁴)."""
    return math.pi * self.radius_mm ** 4 / 4.0

  @property
  def youngs_modulus_mpa(self) -> tuple[float, float, float]:
    """E of shaft, section and tip (MPa = N/mm²), from EI and the cross-section."""
    e = self.ei_deflect / self.second_moment_mm4
    return (e * self.shaft_ratio, e, e * self.tip_ratio)

  @property
  def shaft_mm(self) -> float:
    """Free shaft length between the sheath exit and the section at slide 0."""
    return self.length_mm - self.deflect_mm - self.tip_mm


def draw_catheter(rng: np.random.Generator, randomize: bool) -> Catheter:
  """Draws a catheter: nominal ±3 % (randomize False) or a wide range of models (True)."""
  if not randomize:
    j = lambda: rng.uniform(0.97, 1.03)  # noqa: E731 — manufacturing scatter
    return Catheter(length_mm=50.0 * j(), deflect_mm=32.0 * j(), tip_mm=4.0,
                    diameter_mm=2.33 * j(), inside_mm=4.0, ei_deflect=140.0 * j(),
                    tendon_offset_mm=0.7 * j())
  length = rng.uniform(40.0, 60.0)
  deflect = rng.uniform(25.0, min(40.0, length - 10.0))
  return Catheter(length_mm=length, deflect_mm=deflect, tip_mm=rng.uniform(3.0, 5.0),
                  diameter_mm=rng.uniform(2.0, 3.0), inside_mm=rng.uniform(3.0, 5.0),
                  ei_deflect=140.0 * rng.uniform(0.6, 1.6), shaft_ratio=rng.uniform(4.0, 8.0),
                  tendon_offset_mm=rng.uniform(0.55, 0.9),
                  pullback_mm_per_n=rng.uniform(0.015, 0.045))


@dataclasses.dataclass(frozen=True)
class Setup:
  """One sequence's random draws (mm, N, s, degrees).

  Attributes:
    duration_s: simulated time.
    tissue_angle_deg: phantom surface orientation φ (CCW from +x).
    exit_xy: sheath exit (world mm).
    shaft_angle_deg: direction the catheter leaves the sheath (CCW from +x).
    amplitude_mm, frequency_hz, knob_offset_mm: knob command offset + A·(1 − cos 2πft)/2.
    knob_lag_s: time constant of the knob's first-order lag.
    transmission_n_per_mm: k_T, tension per mm of knob (wire, coil and body compliance).
    slide_mm, slide_hz, slide_phase: the operator's slow insert/withdraw s = a·(sin(2πft + p) − sin p).
    gap_mm: initial gap between the lowest rod sphere and the phantom.
    stage_speed_mm_s, stage_latency_s: the stage's rise and its detection-to-stop latency.
    k_n: Hertz stiffness per node (N/mm^1.5); hc_damping: Hunt–Crossley λ (s/mm).
    k_t: tangential (bristle) stiffness per node (N/mm); mu_s, mu_k: static and kinetic friction.
    noise_n: sensor noise STD per axis (N); bias_n: (2,) sensor offset left after taring (N).
  """
  duration_s: float
  tissue_angle_deg: float
  exit_xy: tuple[float, float]
  shaft_angle_deg: float
  amplitude_mm: float
  frequency_hz: float
  knob_offset_mm: float
  knob_lag_s: float
  transmission_n_per_mm: float
  slide_mm: float
  slide_hz: float
  slide_phase: float
  gap_mm: float
  stage_speed_mm_s: float
  stage_latency_s: float
  k_n: float
  hc_damping: float
  k_t: float
  mu_s: float
  mu_k: float
  noise_n: float
  bias_n: tuple[float, float]


def phantom_frame(tissue_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
  """Unit tangent t̂ (towards +x) and outward normal n̂ (out of the tissue) of the surface, (2,) each."""
  phi = math.radians(tissue_angle_deg)
  return np.array([math.cos(phi), math.sin(phi)]), np.array([-math.sin(phi), math.cos(phi)])


def knob_command(setup: Setup, t: float) -> float:
  """Commanded knob position (mm) at time t (s)."""
  return setup.knob_offset_mm + 0.5 * setup.amplitude_mm * (
      1.0 - math.cos(2.0 * math.pi * setup.frequency_hz * t))


# ----------------------------------------------------------------------------------------------
# The rod.

# Indices into the float64 parameter vector of the numba loop (SI units).
(_AX, _AY, _BX, _BY, _EX, _EY, _R, _RT, _KT, _LAG, _KOFF, _KAMP, _KF, _SAMP, _SW, _SPH, _PULL,
 _OX, _OY, _TX, _TY, _NX, _NY, _KN, _HC, _KTAN, _MUS, _MUK, _KSH, _CSH, _DT_V, _DT_W, _CONTACT,
 _FIXED_T, _CT, _NPARAM) = range(36)
# Indices into the state vector.
_XLAG, _TENSION, _FX, _FZ, _NCONTACT, _SLIDE, _STAGE, _STAGE_RATE, _NSTATE = range(9)


def _layout(cath: Catheter) -> tuple[np.ndarray, int, int]:
  """Node arc lengths from the base (mm), (N+1,), and the section's elements [e0, e1)."""
  shaft = cath.inside_mm + cath.shaft_mm
  n_shaft = max(2, int(round(shaft / SHAFT_ELEMENT_MM)))
  n_sec = max(4, int(round(cath.deflect_mm / SECTION_ELEMENT_MM)))
  n_tip = max(2, int(round(cath.tip_mm / SECTION_ELEMENT_MM)))
  s = np.concatenate([np.linspace(0.0, shaft, n_shaft + 1),
                      shaft + np.linspace(0.0, cath.deflect_mm, n_sec + 1)[1:],
                      shaft + cath.deflect_mm + np.linspace(0.0, cath.tip_mm, n_tip + 1)[1:]])
  return s, n_shaft, n_shaft + n_sec


class _Rod:
  """A PyElastica Cosserat rod laid along the sheath axis, with its parameter and state vectors.

  Args:
    cath: the catheter.
    exit_xy: sheath exit (mm); shaft_angle_deg: sheath axis direction (CCW from +x).
    dt: the step (s); mass_scale: factor on the translational masses (None: the automatic scaling
      for dt, see the module docstring).
    damping_per_s: ν of the analytical damper.
  """

  def __init__(self, cath: Catheter, exit_xy, shaft_angle_deg: float, *, dt: float = STEP_S,
               mass_scale: float | None = None, damping_per_s: float = DAMPING_PER_S):
    self.cath = cath
    s_mm, self.e0, self.e1 = _layout(cath)
    self.s_mm = s_mm
    n = s_mm.size - 1
    a = math.radians(shaft_angle_deg)
    self.axis = np.array([math.cos(a), math.sin(a)])
    self.exit_mm = np.asarray(exit_xy, np.float64)
    base = (self.exit_mm - cath.inside_mm * self.axis) * MM
    pos = np.zeros((3, n + 1))
    pos[:2] = base[:, None] + np.outer(self.axis, s_mm * MM)
    r = cath.radius_mm * MM
    e_shaft, e_sec, e_tip = (e * 1e6 for e in cath.youngs_modulus_mpa)  # Pa
    rod = CosseratRod.straight_rod(
        n, pos[:, 0].copy(), np.array([self.axis[0], self.axis[1], 0.0]), np.array([0.0, 0.0, 1.0]),
        float(s_mm[-1] * MM), r, cath.density, youngs_modulus=e_sec, shear_modulus=e_sec / 3.0,
        position=pos)
    area, inertia = math.pi * r * r, math.pi * r ** 4 / 4.0
    # Extension and shear of a braided tube, uniform; only bending differs between the parts.
    ga, ea = 27.0 / 28.0 * e_sec / 3.0 * area, AXIAL_FACTOR * e_sec * area
    rod.shear_matrix[:] = 0.0
    rod.shear_matrix[0, 0] = rod.shear_matrix[1, 1] = ga
    rod.shear_matrix[2, 2] = ea
    e_elem = np.full(n, e_sec)
    e_elem[: self.e0] = e_shaft
    e_elem[self.e1:] = e_tip
    l = rod.rest_lengths.copy()
    # Joints between elements are springs in series: length-weighted harmonic mean of EI.
    ei = (l[1:] + l[:-1]) / (l[1:] / (e_elem[1:] * inertia) + l[:-1] / (e_elem[:-1] * inertia))
    rod.bend_matrix[:] = 0.0
    rod.bend_matrix[0, 0] = rod.bend_matrix[1, 1] = ei
    rod.bend_matrix[2, 2] = ei * 2.0 / 3.0  # GJ = G·2I with G = E/3
    # Mass scaling: the uniform factor that puts the stiffest translational mode (axial, of the
    # shortest element) at ω·dt = CFL; rotary inertia per element likewise for its stiffest mode
    # (bending of both joints, or shear). Neither changes the statics.
    m0 = rod.mass.copy()
    if mass_scale is None:
      k_ax = max(ea, ga) / l.min()
      mass_scale = max(1.0, (2.0 * dt / CFL) ** 2 * 2.0 * k_ax / m0.min())
    rod.mass[:] = m0 * mass_scale
    k_bend = np.zeros(n)
    k_bend[1:] += ei / rod.rest_voronoi_lengths
    k_bend[:-1] += ei / rod.rest_voronoi_lengths
    k_rot = np.maximum(k_bend, ga * l)
    j0 = rod.mass_second_moment_of_inertia[0, 0].copy()
    j = np.maximum(j0 * mass_scale, (2.0 * dt / CFL) ** 2 * k_rot)
    for i in range(3):
      rod.mass_second_moment_of_inertia[i, i] *= j / j0
      rod.inv_mass_second_moment_of_inertia[i, i] /= j / j0
    self.mass_scale = float(mass_scale)
    self.rod = rod
    self.d0 = rod.director_collection[..., 0].copy()
    self.base0 = base
    p = np.zeros(_NPARAM)
    p[_AX], p[_AY] = self.axis
    p[_BX], p[_BY] = base
    p[_EX], p[_EY] = self.exit_mm * MM
    p[_R] = r
    p[_RT] = cath.tendon_offset_mm * MM
    p[_PULL] = cath.pullback_mm_per_n * MM
    p[_KSH] = SHEATH_STIFFNESS_N_MM * 1e3
    p[_CSH] = 2.0 * math.sqrt(p[_KSH] * float(rod.mass[1]))
    self.dt = dt
    p[_DT_V] = damping_per_s  # the loop turns ν into exp(−ν·dt) for its own dt
    p[_DT_W] = damping_per_s
    p[_FIXED_T] = -1.0
    p[_LAG] = 0.1
    self.p = p
    self.state = np.zeros(_NSTATE)
    self.anchor = np.zeros(n + 1)
    self.flags = np.zeros((n + 1, 2), np.int64)  # (in contact, slipping) per node
    self.node_force = np.zeros((n + 1, 2))  # last step's force of the phantom on each node (N)
    self._psi = np.zeros(n)  # scratch: unwrapped element angles
    self._cdamp = np.zeros((n + 1, 2))  # scratch: contact damping coefficients (N·s/m)

  def set_phantom(self, tissue_angle_deg: float, origin_mm, *, k_n: float, hc_damping: float,
                  k_t: float, mu_s: float, mu_k: float) -> None:
    """Enables contact with the half-plane (units as in Setup)."""
    t_hat, n_hat = phantom_frame(tissue_angle_deg)
    p = self.p
    p[_OX], p[_OY] = np.asarray(origin_mm, np.float64) * MM
    p[_TX], p[_TY] = t_hat
    p[_NX], p[_NY] = n_hat
    p[_KN] = k_n * 1e3 ** 1.5
    p[_HC] = hc_damping * 1e3
    p[_KTAN] = k_t * 1e3
    p[_CT] = BRISTLE_RELAX_S * p[_KTAN]  # viscous tissue shear (Kelvin–Voigt bristle)
    p[_MUS], p[_MUK] = mu_s, mu_k
    p[_CONTACT] = 1.0

  def set_actuation(self, setup: Setup) -> None:
    p = self.p
    p[_KT] = setup.transmission_n_per_mm * 1e3
    p[_LAG] = setup.knob_lag_s
    p[_KOFF] = setup.knob_offset_mm * MM
    p[_KAMP] = setup.amplitude_mm * MM
    p[_KF] = setup.frequency_hz
    p[_SAMP] = setup.slide_mm * MM
    p[_SW] = 2.0 * math.pi * setup.slide_hz
    p[_SPH] = setup.slide_phase

  def advance(self, t0: float, t1: float) -> None:
    """Integrates from t0 to t1 (s) with steps of at most STEP_S."""
    if t1 <= t0:
      return
    n = max(1, int(math.ceil((t1 - t0) / self.dt - 1e-9)))
    rod = self.rod
    _advance(n, (t1 - t0) / n, float(t0), rod.position_collection, rod.director_collection,
             rod.velocity_collection, rod.omega_collection, rod.acceleration_collection,
             rod.alpha_collection, rod.volume, rod.lengths, rod.tangents, rod.radius,
             rod.rest_lengths, rod.rest_voronoi_lengths, rod.dilatation, rod.voronoi_dilatation,
             rod.sigma, rod.rest_sigma, rod.shear_matrix, rod.internal_stress, rod.internal_forces,
             rod.ghost_elems_idx, rod.bend_matrix, rod.rest_kappa, rod.kappa,
             rod.mass_second_moment_of_inertia, rod.internal_couple, rod.dilatation_rate,
             rod.internal_torques, rod.ghost_voronoi_idx, rod.mass,
             rod.inv_mass_second_moment_of_inertia, rod.external_forces, rod.external_torques,
             self.d0, self.p, self.state, self.anchor, self.flags, self.node_force, self._psi, self._cdamp,
             self.e0, self.e1)

  # Read-outs (mm, N).
  def centerline_mm(self) -> np.ndarray:
    return self.rod.position_collection[:2].T / MM

  def tip_dir(self) -> np.ndarray:
    d = self.rod.director_collection[2, :2, -1]
    return d / np.linalg.norm(d)

  def exit_arclength_mm(self) -> float:
    """Arc length of the sheath exit from the base (mm): inside_mm minus the slide."""
    return self.cath.inside_mm - self.state[_SLIDE] / MM

  def visible_from(self) -> int:
    return int(np.searchsorted(self.s_mm, self.exit_arclength_mm() - 1e-9))


@numba.njit(cache=True)
def _advance(n_steps, dt, t, pos, dirs, vel, omega, acc, alpha, volume, lengths, tangents, radius,
             rest_lengths, rest_vor, dil, vdil, sigma, rest_sigma, shear, stress, fint, ghost_e,
             bend, rest_kappa, kappa, inertia, couple, dil_rate, tint, ghost_v, mass, inv_inertia,
             fext, text, d0, p, state, anchor, flags, node_force, psi, cdamp, e0, e1):
  """Position-Verlet steps of the rod with tendon, sheath, base motion and contact (SI units).

  Mutates the rod's arrays, `state` (knob lag, tension, phantom-frame force on the phantom,
  contact count, slide, stage), the friction anchors and flags, and `node_force` (the phantom's
  force on each node at the last step, (N+1, 2)).
  """
  n_nodes = pos.shape[1]
  n_el = n_nodes - 1
  ax, ay = p[_AX], p[_AY]
  r, rt = p[_R], p[_RT]
  cv = math.exp(-p[_DT_V] * dt)
  cw = math.exp(-p[_DT_W] * dt)
  lag_c = 1.0 - math.exp(-dt / p[_LAG])
  half = 0.5 * dt
  for _ in range(n_steps):
    # --- first half drift, then constrain the base at the mid-step time.
    _ds.overload_operator_kinematic_numba(half, pos, dirs, vel, omega)
    t += half
    slide = p[_SAMP] * (math.sin(p[_SW] * t + p[_SPH]) - math.sin(p[_SPH])) - p[_PULL] * state[_TENSION]
    slide_rate = p[_SAMP] * p[_SW] * math.cos(p[_SW] * t + p[_SPH])
    _set_base(pos, dirs, d0, p, slide)
    state[_STAGE] += state[_STAGE_RATE] * dt
    # --- knob lag and tension.
    cmd = p[_KOFF] + 0.5 * p[_KAMP] * (1.0 - math.cos(2.0 * math.pi * p[_KF] * t))
    state[_XLAG] += (cmd - state[_XLAG]) * lag_c
    _cr._compute_internal_forces(pos, volume, lengths, tangents, radius, rest_lengths, rest_vor,
                                 dil, vdil, dirs, sigma, rest_sigma, shear, stress, fint, ghost_e)
    _cr._compute_internal_torques(pos, vel, tangents, lengths, rest_lengths, dirs, rest_vor, bend,
                                  rest_kappa, kappa, vdil, inertia, omega, stress, couple, dil,
                                  dil_rate, tint, ghost_v)
    fext[:] = 0.0
    text[:] = 0.0
    # Bend of the section (all its joints, boundaries included), for the wire's path length.
    bend_total = 0.0
    for k in range(e0, e1 + 1):
      c = dirs[2, 0, k - 1] * dirs[2, 1, k] - dirs[2, 1, k - 1] * dirs[2, 0, k]
      d = dirs[2, 0, k - 1] * dirs[2, 0, k] + dirs[2, 1, k - 1] * dirs[2, 1, k]
      bend_total += math.atan2(c, d)
    if p[_FIXED_T] >= 0.0:
      tension = p[_FIXED_T]
    else:
      tension = p[_KT] * max(0.0, state[_XLAG] - rt * bend_total)
    state[_TENSION] = tension
    # Tendon: axial compression of each section element, couples ±T·r at the section's ends.
    for k in range(e0, e1):
      for i in range(2):
        fext[i, k] += tension * tangents[i, k]
        fext[i, k + 1] -= tension * tangents[i, k]
    m = tension * rt
    for i in range(3):
      text[i, e1] += m * dirs[i, 2, e1]
      text[i, e0 - 1] -= m * dirs[i, 2, e0 - 1]
    # Sheath lumen: lateral penalty on the nodes behind the exit plane.
    first_out = n_nodes
    for k in range(1, n_nodes):
      rx, ry = pos[0, k] - p[_EX], pos[1, k] - p[_EY]
      along = rx * ax + ry * ay
      if along >= 0.0:
        first_out = k
        break
      lx, ly = rx - along * ax, ry - along * ay
      va = vel[0, k] * ax + vel[1, k] * ay
      fext[0, k] -= p[_KSH] * lx + p[_CSH] * (vel[0, k] - va * ax)
      fext[1, k] -= p[_KSH] * ly + p[_CSH] * (vel[1, k] - va * ay)
    # Contact with the phantom.
    fsx = 0.0
    fsy = 0.0
    ncontact = 0
    node_force[:] = 0.0
    if p[_CONTACT] > 0.0:
      ox, oy = p[_OX], p[_OY] + state[_STAGE]
      tx, ty, nx, ny = p[_TX], p[_TY], p[_NX], p[_NY]
      # Unwrapped element angles, for rolling: a sphere turning by dψ moves its material contact
      # point along the surface by r·dψ.
      psi[0] = math.atan2(dirs[2, 1, 0], dirs[2, 0, 0])
      for k in range(1, n_el):
        c = dirs[2, 0, k - 1] * dirs[2, 1, k] - dirs[2, 1, k - 1] * dirs[2, 0, k]
        d = dirs[2, 0, k - 1] * dirs[2, 0, k] + dirs[2, 1, k - 1] * dirs[2, 1, k]
        psi[k] = psi[k - 1] + math.atan2(c, d)
      for k in range(first_out, n_nodes):
        cx, cy = pos[0, k], pos[1, k]
        if k == n_nodes - 1:  # the tip's rounded cap: centre one radius behind the end
          cx -= r * tangents[0, n_el - 1]
          cy -= r * tangents[1, n_el - 1]
        delta = r - ((cx - ox) * nx + (cy - oy) * ny)
        if delta <= 0.0:
          flags[k, 0] = 0
          flags[k, 1] = 0
          continue
        # Elastic part here; the Hunt–Crossley dissipation λ·k_n·δ^1.5·δ̇ is applied implicitly
        # after the kick (an explicit one would be unstable on a node of scaled-down mass).
        normal = p[_KN] * delta * math.sqrt(delta)
        cdamp[k, 0] = p[_HC] * normal
        cdamp[k, 1] = 0.0
        roll = psi[n_el - 1] if k == n_nodes - 1 else 0.5 * (psi[k - 1] + psi[k])
        u = (cx - ox) * tx + (cy - oy) * ty + r * roll
        if flags[k, 0] == 0:
          anchor[k] = u
          flags[k, 0] = 1
          flags[k, 1] = 0
        ft = -p[_KTAN] * (u - anchor[k])
        limit_k = p[_MUK] * normal
        cdamp[k, 1] = p[_CT]  # bristle damping while it sticks
        if flags[k, 1] == 1:
          if abs(ft) > limit_k:
            ft = math.copysign(limit_k, ft)
            anchor[k] = u + ft / p[_KTAN]
          else:
            flags[k, 1] = 0  # the motion reversed: the tissue sticks again
        elif abs(ft) > p[_MUS] * normal:
          ft = math.copysign(limit_k, ft)
          anchor[k] = u + ft / p[_KTAN]
          flags[k, 1] = 1
        if flags[k, 1] == 1:
          cdamp[k, 1] = 0.0
        fx = normal * nx + ft * tx
        fy = normal * ny + ft * ty
        fext[0, k] += fx
        fext[1, k] += fy
        node_force[k, 0] = fx
        node_force[k, 1] = fy
        ncontact += 1
        # The friction acts at the contact point, one radius below the sphere's centre: couple r·f_t.
        if k == n_nodes - 1:  # ... and the cap's centre lies one radius behind the end node
          tz = r * ft - r * (tangents[0, n_el - 1] * fy - tangents[1, n_el - 1] * fx)
          for i in range(3):
            text[i, n_el - 1] += tz * dirs[i, 2, n_el - 1]
        else:
          for i in range(3):
            text[i, k - 1] += 0.5 * r * ft * dirs[i, 2, k - 1]
            text[i, k] += 0.5 * r * ft * dirs[i, 2, k]
    state[_NCONTACT] = ncontact
    # --- kick, damping, rate constraints, second half drift.
    _cr._update_accelerations(acc, fint, fext, mass, alpha, inv_inertia, tint, text, dil)
    for i in range(3):
      for k in range(n_nodes):
        vel[i, k] = (vel[i, k] + dt * acc[i, k]) * cv
      for k in range(n_el):
        omega[i, k] = (omega[i, k] + dt * alpha[i, k]) * cw
    if p[_CONTACT] > 0.0:
      # Contact dissipation, exactly integrated over the step on the node's velocity relative to
      # the phantom (v ← v·exp(−c·dt/m)); its impulse is part of the contact force, which stays
      # within N ≥ 0 and the static friction cone.
      srate = state[_STAGE_RATE]
      for k in range(first_out, n_nodes):
        if node_force[k, 0] == 0.0 and node_force[k, 1] == 0.0 and flags[k, 0] == 0:
          continue
        elastic_n = node_force[k, 0] * nx + node_force[k, 1] * ny
        elastic_t = node_force[k, 0] * tx + node_force[k, 1] * ty
        wn = vel[0, k] * nx + (vel[1, k] - srate) * ny
        wt = vel[0, k] * tx + (vel[1, k] - srate) * ty
        dn = wn * (math.exp(-cdamp[k, 0] * dt / mass[k]) - 1.0)
        dn = max(dn, -elastic_n * dt / mass[k])  # total normal force ≥ 0
        f_n = mass[k] * dn / dt
        f_t = mass[k] * wt * (math.exp(-cdamp[k, 1] * dt / mass[k]) - 1.0) / dt
        cone = p[_MUS] * (elastic_n + f_n)
        if abs(elastic_t + f_t) > cone:
          f_t = math.copysign(cone, elastic_t + f_t) - elastic_t
        vel[0, k] += (f_n * nx + f_t * tx) * dt / mass[k]
        vel[1, k] += (f_n * ny + f_t * ty) * dt / mass[k]
        node_force[k, 0] += f_n * nx + f_t * tx
        node_force[k, 1] += f_n * ny + f_t * ty
        fsx += node_force[k, 0]
        fsy += node_force[k, 1]
      state[_FX] = -(fsx * tx + fsy * ty)
      state[_FZ] = -(fsx * nx + fsy * ny)
    vel[0, 0] = slide_rate * ax
    vel[1, 0] = slide_rate * ay
    vel[2, 0] = 0.0
    for i in range(3):
      omega[i, 0] = 0.0
    _ds.overload_operator_kinematic_numba(half, pos, dirs, vel, omega)
    t += half
    _set_base(pos, dirs, d0, p, slide)
    state[_SLIDE] = slide


@numba.njit(cache=True)
def _set_base(pos, dirs, d0, p, slide):
  """Base node on the sheath axis at `slide` (m) from its rest point, orientation clamped."""
  pos[0, 0] = p[_BX] + slide * p[_AX]
  pos[1, 0] = p[_BY] + slide * p[_AY]
  pos[2, 0] = 0.0
  for i in range(3):
    for j in range(3):
      dirs[i, j, 0] = d0[i, j]


# ----------------------------------------------------------------------------------------------
# One sequence.


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """A simulated sequence (mm, N, s; world frame unless said otherwise).

  Attributes:
    frame_times: (T,) float64 s.
    centerline_mm: (T, N+1, 2) float64 node positions, base (inside the sheath) to tip end.
    visible_from: (T,) int64 first node index outside the sheath (at or past the exit).
    exit_arclength_mm: (T,) float64 arc length from the base to the sheath exit.
    node_arclength_mm: (N+1,) float64 rest arc length of each node from the base.
    section_nodes: (first, last) node indices of the deflectable section (its base and the tip
      electrode's base).
    tip_dir: (T, 2) float64 unit tangent of the tip electrode (pointing distally).
    contact: (T,) bool, any node in contact.
    force_true: (T, 2) float64 N, (Fx, Fz) noise-free on the phantom, phantom frame.
    stage_mm: (T,) float64 the phantom's rise.
    tendon_n: (T,) float64 tension; slide_mm: (T,) float64 base slide along the sheath axis.
    log_t: (L,) float64 s, 100 Hz over [0, duration]; log_force: (L, 2) float64 measured N.
    log_force_true: (L, 2) float64 noise-free N at log_t.
    held_stage_mm: final stage rise.
    detect_time_s: time the threshold was crossed (nan if never).
    stop_time_s: time the stage stopped (the duration if it never did).
    surface_origin: (2,) float64 mm, a point of the surface line at stage 0 (below the tip).
  """
  frame_times: np.ndarray
  centerline_mm: np.ndarray
  visible_from: np.ndarray
  exit_arclength_mm: np.ndarray
  node_arclength_mm: np.ndarray
  section_nodes: tuple[int, int]
  tip_dir: np.ndarray
  contact: np.ndarray
  force_true: np.ndarray
  stage_mm: np.ndarray
  tendon_n: np.ndarray
  slide_mm: np.ndarray
  log_t: np.ndarray
  log_force: np.ndarray
  log_force_true: np.ndarray
  held_stage_mm: float
  detect_time_s: float
  stop_time_s: float
  surface_origin: np.ndarray


def _contact_points_mm(rod: _Rod) -> np.ndarray:
  """Contact sphere centres outside the sheath (mm), (K, 2): the nodes and the tip's cap centre."""
  pts = rod.centerline_mm()
  pts[-1] = pts[-1] - rod.cath.radius_mm * rod.tip_dir()
  return pts[rod.visible_from():]


def simulate(catheter: Catheter, setup: Setup, frame_times: np.ndarray, rng: np.random.Generator,
             *, dt: float = STEP_S, mass_scale: float | None = None,
             stage_enabled: bool = True, stop_time_s: float | None = None) -> Trajectory:
  """Simulates one sequence and samples it at the frame times.

  Args:
    catheter, setup: the draws.
    frame_times: (T,) s, inside [0, setup.duration_s].
    rng: draws the sensor noise, (L, 2) normal samples.
    dt, mass_scale: integration step and mass scaling (defaults: STEP_S and the automatic
      scaling); for checks of the quasi-static assumption.
    stage_enabled: False keeps the phantom where it starts.
    stop_time_s: stop the stage at this time instead of after the detection (for comparisons of
      the integration that the 10 ms quantisation of the detection would blur).

  Returns:
    The trajectory; t = 0 is when the knob and the stage start, after SETTLE_S of free relaxation
    at the rest knob position.
  """
  frame_times = np.asarray(frame_times, np.float64)
  n_log = int(math.floor(setup.duration_s * LOG_RATE_HZ + 1e-9)) + 1
  noise = rng.normal(0.0, setup.noise_n, (n_log, 2))
  rod = _Rod(catheter, setup.exit_xy, setup.shaft_angle_deg, dt=dt, mass_scale=mass_scale)
  rod.set_actuation(setup)
  # Settle the free catheter at the rest knob (no stroke, no slide), then start the clock.
  amp, slide = rod.p[_KAMP], rod.p[_SAMP]
  rod.p[_KAMP] = rod.p[_SAMP] = 0.0
  rod.state[_XLAG] = setup.knob_offset_mm * MM
  rod.advance(-SETTLE_S, 0.0)
  rod.p[_KAMP], rod.p[_SAMP] = amp, slide
  t_hat, n_hat = phantom_frame(setup.tissue_angle_deg)
  pts = _contact_points_mm(rod)
  level = float((pts @ n_hat).min()) - catheter.radius_mm - setup.gap_mm
  origin = pts[-1] - (float(pts[-1] @ n_hat) - level) * n_hat
  rod.set_phantom(setup.tissue_angle_deg, origin, k_n=setup.k_n, hc_damping=setup.hc_damping,
                  k_t=setup.k_t, mu_s=setup.mu_s, mu_k=setup.mu_k)

  log_t = np.arange(n_log) / LOG_RATE_HZ
  events = sorted([(t, 0, k) for k, t in enumerate(log_t)] + [(t, 1, k) for k, t in enumerate(frame_times)])
  n_frames = frame_times.size
  centerline = np.empty((n_frames, rod.s_mm.size, 2))
  visible = np.empty(n_frames, np.int64)
  exit_s = np.empty(n_frames)
  tip_dir = np.empty((n_frames, 2))
  contact = np.empty(n_frames, bool)
  force = np.empty((n_frames, 2))
  stage = np.empty(n_frames)
  tendon = np.empty(n_frames)
  slide_mm = np.empty(n_frames)
  log_force = np.empty((n_log, 2))
  log_true = np.empty((n_log, 2))
  speed = setup.stage_speed_mm_s * MM if stage_enabled else 0.0
  stop = math.inf if stop_time_s is None else float(stop_time_s)
  detect = math.nan
  t = 0.0
  bias = np.asarray(setup.bias_n, np.float64)
  for t_ev, kind, k in events:
    # Events closer than a step apart (a frame on a log sample, up to rounding) share one state:
    # a sliver of a step would report the contact's dissipative impulse over a vanishing time.
    if t_ev - t >= 0.5 * dt:
      for t_a, t_b in ((t, min(t_ev, stop)), (max(t, stop), t_ev)):
        if t_b - t_a >= 0.5 * dt:
          rod.state[_STAGE_RATE] = speed if t_a < stop else 0.0
          rod.advance(t_a, t_b)
        elif t_b > t_a:  # the stage's stop within half a step of an event: move it exactly there
          rod.state[_STAGE] += (speed if t_a < stop else 0.0) * (t_b - t_a)
      t = t_ev
    f = rod.state[[_FX, _FZ]]
    if kind == 0:
      log_true[k] = f
      log_force[k] = f + noise[k] + bias
      if stage_enabled and math.isnan(detect) and math.hypot(*log_force[k]) > DETECT_THRESHOLD_N:
        detect = float(t_ev)
        if stop_time_s is None:
          stop = detect + setup.stage_latency_s
    else:
      centerline[k] = rod.centerline_mm()
      visible[k] = rod.visible_from()
      exit_s[k] = rod.exit_arclength_mm()
      tip_dir[k] = rod.tip_dir()
      contact[k] = rod.state[_NCONTACT] > 0
      force[k] = f
      stage[k] = rod.state[_STAGE] / MM
      tendon[k] = rod.state[_TENSION]
      slide_mm[k] = rod.state[_SLIDE] / MM
  return Trajectory(
      frame_times=frame_times, centerline_mm=centerline, visible_from=visible,
      exit_arclength_mm=exit_s, node_arclength_mm=rod.s_mm.copy(), section_nodes=(rod.e0, rod.e1),
      tip_dir=tip_dir, contact=contact, force_true=force, stage_mm=stage, tendon_n=tendon,
      slide_mm=slide_mm, log_t=log_t, log_force=log_force, log_force_true=log_true,
      held_stage_mm=float(rod.state[_STAGE] / MM), detect_time_s=detect,
      stop_time_s=float(min(stop, setup.duration_s)), surface_origin=np.asarray(origin, np.float64))


def equilibrium(catheter: Catheter, tension_n: float, *, settle_s: float = 0.5,
                shaft_angle_deg: float = 180.0) -> _Rod:
  """The free rod (no phantom) relaxed under a fixed tendon tension, sheath exit at the origin."""
  rod = _Rod(catheter, (0.0, 0.0), shaft_angle_deg)
  rod.p[_FIXED_T] = tension_n
  rod.advance(0.0, settle_s)
  return rod


def tip_angle_rad(rod: _Rod) -> float:
  """Tip direction relative to the sheath axis (rad, CCW positive, unwrapped over the section)."""
  d = rod.rod.director_collection[2, :2]
  return float(np.sum(np.arctan2(d[0, :-1] * d[1, 1:] - d[1, :-1] * d[0, 1:],
                                 d[0, :-1] * d[0, 1:] + d[1, :-1] * d[1, 1:])))


def valid(traj: Trajectory, view_mm: tuple[float, float], margin_mm: float = 3.6) -> bool:
  """Whether the centreline of the section and the tip (nodes from the section's base on) stays at
  least margin_mm inside the field x ∈ [0, width], y ∈ [−height, 0] in every frame (the default is
  40 px at 0.09 mm/px; add the tube's radius to it to keep the whole tube inside)."""
  w, h = view_mm
  pts = traj.centerline_mm[:, traj.section_nodes[0]:]
  return bool(np.all(pts[..., 0] >= margin_mm) and np.all(pts[..., 0] <= w - margin_mm)
              and np.all(pts[..., 1] >= -h + margin_mm) and np.all(pts[..., 1] <= -margin_mm))


def _arc(length_mm: float, angle0: float, bend: float, n: int = 16) -> np.ndarray:
  """Points (n, 2) of a constant-curvature arc from the origin, initial direction angle0, total
  turn `bend` (rad, CCW)."""
  s = np.linspace(0.0, length_mm, n)
  ang = angle0 + bend * s / length_mm
  ds = np.diff(s)[:, None] * np.stack([np.cos(0.5 * (ang[1:] + ang[:-1])),
                                       np.sin(0.5 * (ang[1:] + ang[:-1]))], -1)
  return np.concatenate([np.zeros((1, 2)), np.cumsum(ds, 0)])


def draw_setup(rng: np.random.Generator, catheter: Catheter, duration_s: float,
               view_mm: tuple[float, float], margin_mm: float = 3.6) -> Setup:
  """Draws one sequence's set-up for a camera field of view_mm = (width, height) mm.

  The sheath comes in from the right of the image roughly along the phantom surface, 5–25° steeper
  (converging on it), so pulling the wire curls the tip down onto the tissue. The section's base is
  placed so that both the straight section and its estimated rest pose (the pre-pull's constant
  curvature) lie inside the field with room above (the section can arch when its tip is held) and
  below (the phantom's overshoot); the sheath exit itself may lie beyond the right edge. `valid`
  checks a simulated trajectory; redraw when it fails.
  """
  w, h = view_mm
  tissue = rng.uniform(*TISSUE_ANGLE_RANGE_DEG)
  shaft_angle = 180.0 + tissue + rng.uniform(5.0, 25.0)
  amplitude = rng.uniform(0.0, MAX_STROKE_MM)
  offset = rng.uniform(0.0, min(MAX_STROKE_MM - amplitude, MAX_PREPULL_MM))
  transmission = rng.uniform(0.8, 1.1)
  a = math.radians(shaft_angle)
  axis = np.array([math.cos(a), math.sin(a)])
  distal = catheter.deflect_mm + catheter.tip_mm
  rest_bend = (transmission * offset * catheter.tendon_offset_mm * catheter.deflect_mm
               / catheter.ei_deflect)
  rest = _arc(catheter.deflect_mm, a, rest_bend)
  rest = np.concatenate([rest, rest[-1:] + catheter.tip_mm * np.array(
      [[math.cos(a + rest_bend), math.sin(a + rest_bend)]])])
  shape = np.concatenate([rest, distal * axis[None]])  # relative to the section's base
  slack = 1.5  # slide and tension pull-back move the base along the axis
  x_lo = margin_mm + slack - shape[:, 0].min()
  x_hi = w - margin_mm - slack - shape[:, 0].max()
  y_lo = -h + margin_mm + 4.0 - shape[:, 1].min()  # below: the phantom's overshoot and the press
  y_hi = -margin_mm - 6.0 - shape[:, 1].max()  # above: the section arching under a held tip
  bx = rng.uniform(x_lo, x_hi) if x_hi > x_lo else 0.5 * (x_lo + x_hi)
  by = rng.uniform(y_lo, y_hi) if y_hi > y_lo else 0.5 * (y_lo + y_hi)
  exit_xy = np.array([bx, by]) - catheter.shaft_mm * axis
  return Setup(
      duration_s=float(duration_s), tissue_angle_deg=tissue,
      exit_xy=(float(exit_xy[0]), float(exit_xy[1])), shaft_angle_deg=shaft_angle,
      amplitude_mm=amplitude, frequency_hz=float(rng.choice(FREQUENCIES_HZ)), knob_offset_mm=offset,
      knob_lag_s=rng.uniform(0.05, 0.3), transmission_n_per_mm=transmission,
      slide_mm=rng.uniform(0.0, 0.5), slide_hz=rng.uniform(0.02, 0.1),
      slide_phase=rng.uniform(0.0, 2.0 * math.pi), gap_mm=rng.uniform(0.1, 1.0),
      stage_speed_mm_s=rng.uniform(3.5, 4.5), stage_latency_s=rng.uniform(0.3, 0.55),
      k_n=rng.uniform(0.12, 0.2), hc_damping=rng.uniform(0.4, 1.2), k_t=rng.uniform(1.5, 3.0),
      mu_s=(mu_s := rng.uniform(0.55, 0.85)), mu_k=mu_s * rng.uniform(0.8, 0.95),
      noise_n=rng.uniform(0.003, 0.004), bias_n=tuple(float(b) for b in rng.normal(0.0, 0.001, 2)))
