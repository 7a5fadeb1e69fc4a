"""Tests of the Mitsuba renderer of the rod world (cforce.data.rod.render), on tiny scenes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

mi = pytest.importorskip('mitsuba')

from cforce.data.rod import render  # noqa: E402

W, H = 128, 96
S = 0.5  # mm/px: a 64 × 48 mm field at this size


def _straight(exit_xy, angle_deg: float, free_mm: float, inside_mm: float = 6.0, n: int = 30) -> np.ndarray:
  d = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
  s = np.linspace(-inside_mm, free_mm, n)
  return np.asarray(exit_xy)[None, :] + s[:, None] * d[None, :]


def _bent(exit_xy, angle_deg: float, free_mm: float, turn_deg: float, inside_mm: float = 6.0, n: int = 50):
  s = np.linspace(-inside_mm, free_mm, n)
  th = np.radians(angle_deg + turn_deg * np.clip(s / free_mm, 0.0, None) ** 1.5)
  p = [np.asarray(exit_xy, np.float64) + s[0] * np.array([math.cos(th[0]), math.sin(th[0])])]
  for i in range(n - 1):
    tm = 0.5 * (th[i] + th[i + 1])
    p.append(p[-1] + (s[i + 1] - s[i]) * np.array([math.cos(tm), math.sin(tm)]))
  return np.array(p)


SHAFT = 195.0
EXIT = (56.0, -14.0)
CL = _straight(EXIT, SHAFT, 30.0)
GEO = render.Geometry(diameter_mm=2.4, tip_mm=4.0, rings_mm=(6.0, 9.0), exit_xy=EXIT, shaft_angle_deg=SHAFT,
                      tissue_angle_deg=-20.0, surface_origin=(20.0, -32.0))


def _look(seed: int, randomize: bool, **kw) -> render.Look:
  look = render.draw_look(np.random.default_rng(seed), randomize)
  return dataclasses.replace(look, mm_per_px=S, **kw)


def _renderer(seed: int = 0, randomize: bool = False, geo=GEO, w=W, h=H, **kw) -> render.Renderer:
  return render.Renderer(_look(seed, randomize, **kw), geo, np.random.default_rng(seed), w, h)


@pytest.fixture(scope='module')
def nominal():
  r = _renderer(0)
  rgb, mask, elec = r.frame(CL, 0.0, np.random.default_rng(1))
  return r, rgb, mask, elec


def test_shapes_and_dtypes(nominal):
  r, rgb, mask, elec = nominal
  assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
  assert mask.shape == (H, W) and mask.dtype == bool
  assert elec.shape == (H, W) and elec.dtype == bool
  bg = r.background(0.0, np.random.default_rng(2))
  assert bg.shape == (H, W, 3) and bg.dtype == np.uint8
  assert r.project(np.zeros((4, 5, 2))).shape == (4, 5, 2)
  assert r.project(np.zeros((7, 3))).shape == (7, 2)
  small = _renderer(0, w=64, h=48)
  rgb, mask, elec = small.frame(CL, 0.0, np.random.default_rng(0))
  assert rgb.shape == (48, 64, 3) and mask.shape == (48, 64)


def test_nominal_projection_is_to_px():
  r = _renderer(3)
  xy = np.random.default_rng(0).uniform([-5, -60], [70, 5], (50, 2))
  np.testing.assert_allclose(r.project(xy), np.stack([xy[:, 0], -xy[:, 1]], -1) / S, atol=1e-9)
  # Points off the bending plane see perspective: nearer the camera, further from the axis.
  far = r.project(np.array([[0.0, 0.0, 0.0]]))
  near = r.project(np.array([[0.0, 0.0, 20.0]]))
  assert np.linalg.norm(near - [r.cx, r.cy]) > np.linalg.norm(far - [r.cx, r.cy]) + 1.0


def _electrode_centroid_mm(cl: np.ndarray, geo: render.Geometry) -> np.ndarray:
  """Centroid of the tip electrode's outline in the plane (rectangle + semicircle), straight tip."""
  r = geo.diameter_mm / 2
  t = cl[-1] - cl[-2]
  t /= np.linalg.norm(t)
  start = cl[-1] - geo.tip_mm * t
  a1, c1 = (geo.tip_mm - r) * 2 * r, (geo.tip_mm - r) / 2
  a2, c2 = math.pi * r * r / 2, geo.tip_mm - r + 4 * r / (3 * math.pi)
  return start + (a1 * c1 + a2 * c2) / (a1 + a2) * t


@pytest.mark.parametrize('seed,randomize', [(0, False), (5, True), (6, True)])
def test_project_agrees_with_image(seed, randomize):
  """The tip electrode's mask centroid and the tube's mask sit where project() puts them."""
  r = _renderer(seed, randomize, w=160, h=120)
  _, mask, elec = r.frame(CL, 0.0, np.random.default_rng(0))
  assert elec.sum() > 30
  yy, xx = np.nonzero(elec)
  want = r.project(_electrode_centroid_mm(CL, GEO))
  assert np.hypot(xx.mean() - want[0], yy.mean() - want[1]) < 0.5
  # Every mask pixel lies within a tube radius (+ half a pixel diagonal and the perspective's
  # growth) of the projected centreline, and the projected centreline of the free part is in the mask.
  dense = _straight(EXIT, SHAFT, 30.0, inside_mm=0.0, n=400)
  px = r.project(dense)
  pts = np.stack(np.nonzero(mask)[::-1], -1)
  dist = np.min(np.linalg.norm(pts[:, None, :] - px[None, ::4, :], axis=-1), axis=1)
  scale = np.linalg.norm(r.project(dense[1]) - r.project(dense[0])) / np.linalg.norm(dense[1] - dense[0])
  assert dist.max() < GEO.diameter_mm / 2 * scale * 1.03 + 0.75
  free = px[(np.arange(len(px)) > 20) & (np.arange(len(px)) < len(px) - 20)]
  ij = np.rint(free).astype(int)
  ok = (ij[:, 0] >= 0) & (ij[:, 0] < 160) & (ij[:, 1] >= 0) & (ij[:, 1] < 120)
  assert mask[ij[ok, 1], ij[ok, 0]].all()


def test_project_matches_a_sphere_rendered_by_mitsuba():
  """Independently of the catheter meshes: a small sphere's pixel-centre coverage centroid."""
  r = _renderer(7, True, w=96, h=72)
  c = np.array([20.0, -15.0, 3.0])
  sc = mi.load_dict({'type': 'scene', 'integrator': {'type': 'aov', 'aovs': 'si:shape_index'},
                     'sensor': r._label_scene.sensors()[0], 'ball': {'type': 'sphere', 'center': c.tolist(), 'radius': 2.0}})
  img = np.array(mi.render(sc))[..., 0]
  yy, xx = np.nonzero(img > 0)
  want = r.project(c)
  assert len(xx) > 20
  assert np.hypot(xx.mean() - want[0], yy.mean() - want[1]) < 0.3


def test_masks(nominal):
  r, rgb, mask, elec = nominal
  assert elec.sum() > 10 and mask.sum() > 5 * elec.sum()
  assert not (elec & ~mask).any()
  r.frame(CL, 0.0, np.random.default_rng(1))  # labels() reports the last frame rendered
  lab = r.labels()
  assert (lab == render.LABEL_SHEATH).sum() > 50
  assert not (mask & (lab == render.LABEL_SHEATH)).any()
  # The nodes inside the sheath are hidden by it.
  inside = r.project(CL[CL[:, 0] > EXIT[0] + 1.5])
  ij = np.rint(inside).astype(int)
  assert not mask[ij[:, 1], ij[:, 0]].any()
  # The catheter is visible against the empty plate.
  bg = r.background(0.0, np.random.default_rng(1))
  assert (r.labels() != render.LABEL_TUBE).all()
  diff = np.abs(rgb.astype(int) - bg.astype(int)).sum(-1)
  assert np.median(diff[mask]) > 30
  far = ~mask & (lab != render.LABEL_NONE)
  assert np.median(diff[far]) < 15


def test_mask_is_occlusion_aware():
  """A catheter pushed into the phantom: its part inside the tissue is not in the mask."""
  geo = dataclasses.replace(GEO, surface_origin=(CL[-1][0], CL[-1][1] + 3.0), tissue_angle_deg=-10.0)
  r = _renderer(0, geo=geo)
  _, mask, elec = r.frame(CL, 0.0, np.random.default_rng(0))
  t = (CL[-1] - CL[-2]) / np.linalg.norm(CL[-1] - CL[-2])
  tip = np.rint(r.project(CL[-1] - 1.0 * t)).astype(int)  # inside the electrode's outline
  assert not elec[tip[1], tip[0]]
  assert (r.labels()[tip[1], tip[0]]) == render.LABEL_PHANTOM
  # Lowering the stage uncovers it.
  _, mask2, elec2 = r.frame(CL, -6.0, np.random.default_rng(0))
  assert elec2[tip[1], tip[0]] and elec2.sum() > elec.sum()


def test_stage_moves_the_phantom():
  r = _renderer(0)
  r.frame(CL, 0.0, np.random.default_rng(0))
  lab0 = r.labels()
  r.frame(CL, 2.0, np.random.default_rng(0))
  lab1 = r.labels()
  rows0 = np.argmax(lab0[:, 10] == render.LABEL_PHANTOM)
  rows1 = np.argmax(lab1[:, 10] == render.LABEL_PHANTOM)
  assert abs((rows0 - rows1) - 2.0 / S) <= 1


def test_deterministic():
  a = _renderer(11, True, w=96, h=72).frame(CL, 0.5, np.random.default_rng(4))
  b = _renderer(11, True, w=96, h=72).frame(CL, 0.5, np.random.default_rng(4))
  for x, y in zip(a, b):
    assert x.tobytes() == y.tobytes()
  # Re-rendering in the same renderer after another frame gives the same bytes too.
  r = _renderer(11, True, w=96, h=72)
  r.frame(_bent(EXIT, SHAFT, 30.0, 40.0), 0.0, np.random.default_rng(9))
  c = r.frame(CL, 0.5, np.random.default_rng(4))
  assert c[0].tobytes() == a[0].tobytes()
  # A different seed changes the noise but not the masks.
  d = r.frame(CL, 0.5, np.random.default_rng(5))
  assert d[0].tobytes() != a[0].tobytes()
  assert (d[1] == a[1]).all() and (d[2] == a[2]).all()
  assert np.abs(d[0].astype(int) - a[0].astype(int)).mean() < 8


def test_bent_catheter_renders_smoothly():
  cl = _bent(EXIT, SHAFT, 35.0, 60.0, n=12)  # coarse nodes: the spline must round them off
  r = _renderer(0)
  _, mask, elec = r.frame(cl, -5.0, np.random.default_rng(0))
  assert elec.sum() > 10
  # The mask's width across the tube stays ~constant along it (no kinks or gaps).
  d = np.linalg.norm(np.diff(cl, axis=0), axis=1)
  assert mask.sum() == pytest.approx((d.sum() - 6.0) / S * GEO.diameter_mm / S, rel=0.15)


def test_tube_faces_wind_outwards():
  cl = _bent(EXIT, SHAFT, 30.0, 50.0)
  r = _renderer(0)
  tv, tn, iv, inn, rv, rn = r._catheter_mesh(cl)
  for v, n, f in [(tv, tn, r._tube_faces), (iv, inn, r._tip_faces)]:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = np.cross(b - a, c - a)
    good = np.linalg.norm(fn, axis=1) > 1e-12
    assert (np.einsum('ij,ij->i', fn[good], n[f[good, 0]]) > 0).all()


def test_randomized_looks_vary():
  looks = [render.draw_look(np.random.default_rng(i), True) for i in range(300)]
  assert {lk.catheter_colour for lk in looks} == set(render._CATHETER_COLOURS)
  walls = np.array([np.mean(lk.backdrop_top_rgb) for lk in looks])
  assert walls.min() < 0.05 and walls.max() > 0.4
  assert np.ptp([lk.cam_distance_mm for lk in looks]) > 150
  assert np.std([lk.cam_roll_deg for lk in looks]) > 0.5
  assert any(lk.key_area for lk in looks) and not all(lk.key_area for lk in looks)
  mpp = [lk.mm_per_px for lk in looks]
  assert 0.075 <= min(mpp) and max(mpp) <= 0.11
  nominal = [render.draw_look(np.random.default_rng(i), False) for i in range(50)]
  assert all(lk.cam_roll_deg == 0 and lk.cam_offset_mm == (0.0, 0.0) for lk in nominal)
  assert np.std([lk.exposure for lk in nominal]) < 0.2 * np.std([lk.exposure for lk in looks])


def _means(r: render.Renderer, rgb: np.ndarray) -> dict[int, float]:
  lab = r.labels()
  grey = rgb.astype(float).mean(-1)
  return {k: float(grey[lab == k].mean()) for k in np.unique(lab)}


def test_rendered_brightness_spans_rigs():
  """Nominal: the tip electrode outshines the phantom; among randomized rigs some phantom outshines
  the electrode and some catheter is dark on a dark wall."""
  cl = _straight(EXIT, SHAFT, 30.0)
  r = _renderer(1, w=96, h=72)
  m = _means(r, r.frame(cl, 0.0, np.random.default_rng(0))[0])
  assert m[render.LABEL_TIP] > m[render.LABEL_PHANTOM]
  brighter, dark = False, False
  for seed in range(12):
    r = _renderer(100 + seed, True, w=96, h=72)
    m = _means(r, r.frame(cl, 0.0, np.random.default_rng(seed))[0])
    assert render.LABEL_NONE not in m  # the wall fills the view behind everything
    brighter |= m[render.LABEL_PHANTOM] > m[render.LABEL_TIP] + 10
    dark |= m[render.LABEL_TUBE] < 50 and m[render.LABEL_BACKDROP] < 40
  assert brighter and dark
