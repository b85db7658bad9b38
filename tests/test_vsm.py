"""Variance shadow maps (visibility.vsm) against exact ray tests from the same points.

Scenes: a 6 x 6 floor (y = 0) lit from about 3 above it by a point, spot (one perspective map;
and a wide one that falls back to a cube map), directional or small rectangular area light;
horizontal square blockers in between. Every expected value is a Mitsuba ray test
(``scene.ray_test``) from the point toward the light sample the map was built for.
"""
import logging

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from conftest import T, diffuse, energy_ratio, plane_and_panel, relative_l1, render, rough_conductor

from mitsuba_sgreflect.visibility import vsm

LIGHT = [0.3, 3.0, 0.2]
DIRECTION = np.array([-0.3, -1.0, -0.2]) / np.linalg.norm([-0.3, -1.0, -0.2])
KINDS = ["point", "spot", "spot_wide", "directional", "area"]
RES = 128
GRID = np.linspace(-2.5, 2.5, 201)       # floor grid for shadow interiors, 0.025 apart


def texel(res):
    """Upper bound of a texel's footprint on the floor where the shadows fall (within 2 of the
    light's foot): a cube or spot texel spans at most 2 tan(50 deg) / R radians, seen from at
    most 3.6 at 34 degrees incidence; the directional map is 6.5 wide."""
    return 2 * 1.2 * 3.6 / np.cos(np.radians(34)) / res


def light(kind):
    look = T().look_at(origin=LIGHT, target=[0, 0, 0], up=[0, 0, 1])
    return {"point": {"type": "point", "position": LIGHT},
            "spot": {"type": "spot", "cutoff_angle": 50.0, "to_world": look},
            "spot_wide": {"type": "spot", "cutoff_angle": 80.0, "to_world": look},
            "directional": {"type": "directional", "direction": DIRECTION.tolist()},
            "area": {"type": "rectangle", "emitter": {"type": "area"},
                     "to_world": T().translate(LIGHT).rotate([1, 0, 0], 90).scale(0.15)}}[kind]


def square(transform):
    return {"type": "rectangle", "to_world": transform}


def blocker(height, half, x=0.0, z=0.0):
    return square(T().translate([x, height, z]).rotate([1, 0, 0], -90).scale(half))


FLOOR = T().rotate([1, 0, 0], -90).scale([3, 3, 1])
PANEL = T().translate([-1.2, 0.6, 0.3]).rotate([0, 0, 1], -50).rotate([1, 0, 0], -90).scale(0.4)
WALL = T().translate([0, 1.5, -1.0]).scale([3, 1.5, 1])            # faces +z, stands on the floor


def scene(kind, **shapes):
    return mi.load_dict({"type": "scene", "floor": square(FLOOR), "light": light(kind), **shapes})


def maps_and_targets(sc, kind, res=RES):
    """The maps of the scene's light, each with the light sample the ray tests aim at: samples
    from Emitter.sample_direction (4 on the area light), as the caller gets them."""
    emitter = sc.emitters()[0]
    k = 4 if kind == "area" else 1
    it = dr.zeros(mi.Interaction3f, k)
    it.p, it.n = mi.Point3f(0, 0, 0), mi.Normal3f(0, 1, 0)
    u = ((np.arange(k) + 0.5) / k).astype(np.float32)
    ds, _ = emitter.sample_direction(it, mi.Point2f(u, u[::-1]))
    positions, normals = (np.array(a.numpy(), np.float64).T for a in (ds.p, ds.n))
    maps = vsm.light_maps(sc, emitter, positions, normals, res)
    assert len(maps) == k
    return list(zip(maps, [None] * k if kind == "directional" else positions))


def surface(transform, n, rng, v_range=(-1, 1)):
    """n random points on a transformed rectangle, with its normal."""
    m = np.array(transform.matrix, np.float64)
    uv = np.c_[rng.uniform(-1, 1, n), rng.uniform(*v_range, n)]
    points = (np.c_[uv, np.zeros(n), np.ones(n)] @ m.T)[:, :3]
    normal = m[:3, 2] / np.linalg.norm(m[:3, 2])
    return points, np.tile(normal, (n, 1))


def floor_points(n, rng):
    return surface(FLOOR, n, rng)


def floor_grid():
    x, z = np.meshgrid(GRID, GRID, indexing="ij")
    points = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    return points, np.tile([0.0, 1.0, 0.0], (len(points), 1))


def ray_lit(sc, points, normals, target):
    """Exact visibility (bool) of the light sample `target` (None: the directional light) from
    points leaving their surface on the side that faces it."""
    toward = -DIRECTION if target is None else np.asarray(target) - points
    normals = normals * np.sign(np.sum(toward * normals, axis=1))[:, None]
    it = dr.zeros(mi.Interaction3f, len(points))
    it.p = mi.Point3f(*points.T.astype(np.float32))
    it.n = mi.Normal3f(*normals.T.astype(np.float32))
    if target is None:
        ray = it.spawn_ray(mi.Vector3f(*np.broadcast_to(toward, points.shape).T.astype(np.float32)))
    else:
        ray = it.spawn_ray_to(mi.Point3f(*np.broadcast_to(target, points.shape).T.astype(np.float32)))
    return ~np.asarray(sc.ray_test(ray).numpy(), bool)


def erode(mask, cells):
    """Grid mask (over GRID x GRID) shrunk by `cells` grid cells (4-neighbourhood)."""
    m = mask.reshape(len(GRID), len(GRID))
    for _ in range(cells):
        e = m.copy()
        e[1:] &= m[:-1]
        e[:-1] &= m[1:]
        e[:, 1:] &= m[:, :-1]
        e[:, :-1] &= m[:, 1:]
        m = e
    return m.ravel()


def shadow_interior(sc, target, res=RES, texels=4):
    """Floor grid points that the ray test shadows, more than `texels` texels from any lit one."""
    points, normals = floor_grid()
    cells = int(np.ceil(texels * texel(res) / (GRID[1] - GRID[0])))
    return points[erode(~ray_lit(sc, points, normals, target), cells)]


@pytest.mark.parametrize("kind", KINDS)
def test_lit_surfaces_have_no_acne(kind):
    """Bound: every ray-lit point has visibility >= 0.98 (measured: 1.0 everywhere) on the
    floor alone and on a tilted panel above it; next to a wall-floor crease (where the filter
    pulls the depth toward the nearer surface) at most 2 % of the lit points fall below 0.98
    and none below 0.5 (measured 0 %, and 0.5 % with min 0.97 for the directional map, whose
    wall is lit at 79 degrees incidence; 40-74 % without the depth bias)."""
    rng = np.random.default_rng(1)
    for sc, (points, normals) in [(scene(kind), floor_points(20000, rng)),
                                  (scene(kind, panel=square(PANEL)), surface(PANEL, 10000, rng))]:
        for m, target in maps_and_targets(sc, kind):
            lit = ray_lit(sc, points, normals, target)
            assert lit.mean() > 0.9
            assert m.visibility(points[lit]).min() >= 0.98
    sc = scene(kind, wall=square(WALL))
    floor = surface(FLOOR, 20000, rng, v_range=(0.8 / 3, 1 / 3))    # z in [-1, -0.8]
    wall = surface(WALL, 20000, rng, v_range=(-1, -0.87))            # y in [0, 0.2]
    for points, normals in (floor, wall):
        for m, target in maps_and_targets(sc, kind):
            v = m.visibility(points[ray_lit(sc, points, normals, target)])
            assert (v < 0.98).mean() <= 0.02 and v.min() >= 0.5


@pytest.mark.parametrize("kind", KINDS)
def test_shadow_interior_is_dark(kind):
    """Floor points more than 4 texels inside a blocker's ray-traced shadow: visibility <= 0.02
    (measured 0)."""
    sc = scene(kind, blocker=blocker(1.0, 0.8, x=0.1, z=0.1))
    for m, target in maps_and_targets(sc, kind):
        inside = shadow_interior(sc, target)
        assert len(inside) > 200
        assert m.visibility(inside).max() <= 0.02


@pytest.mark.parametrize("kind", KINDS)
def test_agrees_with_ray_tests(kind):
    """Random floor points behind a blocker (7-16 % of them shadowed): |vsm - ray test| > 0.5
    on at most 1 % of them (measured 0.14-0.42 %: penumbra edges only; a map whose texels are
    misplaced by 3 % of a face, 2 texels at its edges, gives 0.5-1.4 %)."""
    sc = scene(kind, blocker=blocker(1.0, 0.8, x=0.1, z=0.1))
    points, normals = floor_points(40000, np.random.default_rng(2))
    for m, target in maps_and_targets(sc, kind):
        lit = ray_lit(sc, points, normals, target)
        assert 0.05 < 1 - lit.mean() < 0.9        # the blocker does shadow part of the floor
        assert (np.abs(m.visibility(points) - lit) > 0.5).mean() <= 0.01


@pytest.mark.parametrize("kind", KINDS)
def test_light_bleeding_is_reduced(kind, monkeypatch):
    """A small high blocker over a large low one, the floor at half their separation below the
    low one: where the filter mixes the two blockers' depths the raw Chebyshev bound lets light
    through (up to 1 / (1 + 2 * 0.5)^2 = 0.25 in theory; measured 0.27-0.28 here, the depth
    bias shortening the gap). Bound with LIGHT_BLEEDING_KAPPA: visibility <= 0.05 inside the low
    blocker's ray-traced shadow (measured 0 at 256^2)."""
    high, low = blocker(1.5, 0.25, x=0.1, z=0.1), blocker(0.5, 0.6, x=0.3, z=0.2)
    sc, low_only = scene(kind, high=high, low=low), scene(kind, low=low)
    maps, umbra = [], []
    for m, target in maps_and_targets(sc, kind, 256):
        maps.append(m)
        umbra.append(shadow_interior(low_only, target, res=256))
        assert len(umbra[-1]) > 200
        assert m.visibility(umbra[-1]).max() <= 0.05
    monkeypatch.setattr(vsm, "LIGHT_BLEEDING_KAPPA", 0.0)       # the scene does bleed without it
    assert max(m.visibility(inside).max() for m, inside in zip(maps, umbra)) >= 0.15


def test_map_extent():
    """A blocker over the whole floor: every floor point in the spot cone (within 2.5 of the
    light's foot, < 47 deg off its axis) and every floor point at all under the directional
    light is dark (<= 0.02), out to the directional map's edges; outside the spot's frustum
    (where the blocker hides the light too) and outside the directional map: visibility 1."""
    points, _ = floor_points(20000, np.random.default_rng(4))
    cone = points[np.hypot(points[:, 0] - LIGHT[0], points[:, 2] - LIGHT[2]) < 2.5]
    sc = scene("spot", blocker=blocker(2.5, 5.0))
    (m, _), = maps_and_targets(sc, "spot")
    assert m.visibility(cone).max() <= 0.02
    outside = np.array([[8.0, 1.0, 0.0], [-8.0, 1.0, 0.0]])           # 81 and 71 deg off axis
    assert not ray_lit(sc, outside, np.tile([0.0, 1.0, 0.0], (2, 1)), LIGHT).any()
    assert np.all(m.visibility(outside) == 1.0)
    sc = scene("directional", blocker=blocker(2.5, 5.0))
    (m, _), = maps_and_targets(sc, "directional")
    corners = np.array([[x, 0.0, z] for x in (-2.99, 2.99) for z in (-2.99, 2.99)])
    assert m.visibility(np.concatenate([points, corners])).max() <= 0.02
    assert np.all(m.visibility(np.array([[20.0, 0.0, 0.0], [0.0, 0.0, -20.0]])) == 1.0)


@pytest.mark.parametrize("emitter", [
    {"type": "constant"},
    {"type": "envmap", "bitmap": mi.Bitmap(np.ones((4, 8, 3), np.float32))},
])
def test_environment_emitters_are_refused(emitter):
    sc = mi.load_dict({"type": "scene", "floor": square(FLOOR), "env": emitter})
    e = sc.emitters()[0]
    with pytest.raises(ValueError, match=f"emitter type '{e.class_name()}'"):
        vsm.light_maps(sc, e, np.zeros((1, 3)), np.zeros((1, 3)), 64)


def test_resolution_is_checked():
    sc = scene("point")
    with pytest.raises(ValueError, match="resolution"):
        vsm.light_maps(sc, sc.emitters()[0], np.zeros((1, 3)), np.zeros((1, 3)), 4)


# --- the integrator with light_visibility="vsm" -------------------------------------------------

def _panel_behind_card(card=True, floor=None):
    """Floor, glossy panel, point light; a black card between the light and the panel's top."""
    d = plane_and_panel(rough_conductor(0.2), res=24, floor=floor)
    if card:
        d["blocker"] = {"type": "rectangle", "bsdf": diffuse(0.0),
                        "to_world": T().translate([0, 1.0, 0.4]).rotate([1, 0, 0], 90).scale([0.6, 0.4, 1])}
    return mi.load_dict(d)


def test_vsm_image_agrees_with_raytrace():
    scene = _panel_behind_card()
    base = {"type": "sgreflect", "direct": False, "receiver_visibility": "none"}
    exact = render(scene, {**base, "light_visibility": "raytrace"}, spp=1)
    maps = render(scene, {**base, "light_visibility": "vsm"}, spp=1)
    none = render(scene, {**base, "light_visibility": "none"}, spp=1)
    print(f"vsm vs raytrace: rel L1 {relative_l1(maps, exact):.4f}, energy {energy_ratio(maps, exact):.4f}; "
          f"none: {energy_ratio(none, exact):.3f}")
    assert energy_ratio(none, exact) > 1.05                      # the card matters
    assert relative_l1(maps, exact) < 0.02 and abs(energy_ratio(maps, exact) - 1) < 0.01   # measured 0.003


def test_a_light_nothing_blocks_gets_no_shadow_map(caplog):
    base = {"type": "sgreflect", "direct": False, "light_visibility": "vsm"}
    with caplog.at_level(logging.INFO, logger="sgreflect"):
        mi.load_dict(base).prepare(_panel_behind_card(card=False, floor=diffuse(0.0)))
        assert "no shadow map needed" in caplog.text and "shadow map built" not in caplog.text
        caplog.clear()
        mi.load_dict(base).prepare(_panel_behind_card(floor=diffuse(0.0)))
        assert "variance shadow map built" in caplog.text
