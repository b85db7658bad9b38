"""Imperfect shadow maps (reflector -> receiver visibility): maps against exact ray tests, the
blending weights, pull-push, the probe decision, and the ISM-lit image against ``raytrace``."""
import logging

import numpy as np
import mitsuba as mi

from conftest import diffuse, energy_ratio, plane_and_panel, relative_l1, render, rough_conductor, T
from mitsuba_sgreflect import geometry
from mitsuba_sgreflect.visibility import ism, raytrace


def _card_scene(res=24, card=True):
    """Floor, glossy panel, point light; a black card just above the floor in front of the panel."""
    d = plane_and_panel(rough_conductor(0.2), res=res)
    if card:
        d["blocker"] = {"type": "rectangle", "bsdf": diffuse(0.0),
                        "to_world": T().translate([0, 0.25, 0.2]).rotate([1, 0, 0], 90).scale([0.6, 0.4, 1])}
    return mi.load_dict(d)


def _panel_maps(scene, count=40, resolution=64, seed=0):
    """VPLs on the panel and their maps, as kernel buffers."""
    rng = np.random.default_rng(seed)
    panel = next(s for s in scene.shapes() if s.id() == "panel")
    tris = geometry.subdivide(geometry.shape_triangles(panel), lambda cur, src: np.full(len(cur), 0.05), 10 ** 5)[0]
    vpls = ism.place_vpls(tris, tris.areas, count, 1e-4, rng)
    depth = ism.depth_maps(ism.SurfaceSampler(scene, 8.6), vpls, resolution, rng)
    return vpls, ism.map_buffers(vpls, depth)


def _against_ray_tests(scene, count=20000, seed=1):
    """(map visibility, exact visibility, receiver cosine) for random (VPL, floor point) pairs
    with the point in front of the VPL and facing it."""
    vpls, b = _panel_maps(scene)
    rng = np.random.default_rng(seed)
    x = np.stack([rng.uniform(-2.5, 2.5, count), np.zeros(count), rng.uniform(-0.7, 2.5, count)], 1)
    n = np.tile([0.0, 1.0, 0.0], (count, 1))
    k = rng.integers(0, len(vpls.position), count)
    y = vpls.position[k] + vpls.frame[k, 2] * 1e-3
    front = np.einsum('ij,ij->i', x - y, vpls.frame[k, 2]) > 1e-2
    x, n, k, y = x[front], n[front], k[front], y[front]
    cos = np.einsum('ij,ij->i', y - x, n) / np.linalg.norm(y - x, axis=1)
    vis = np.array(ism.vpl_visibility(b, mi.UInt32(k), mi.Point3f(*x.T.astype(np.float32)),
                                      mi.Vector3f(*n.T.astype(np.float32)), mi.Bool(True)))
    return vis, raytrace.unblocked(scene, x, n, y).astype(float), cos


def test_maps_see_no_occluder_where_there_is_none():
    vis, truth, cos = _against_ray_tests(_card_scene(card=False))
    assert truth.min() == 1.0                                    # nothing blocks here
    assert (vis * cos).sum() / cos.sum() > 0.95                  # cosine-weighted, as light arrives
    assert np.mean(vis > 0.5) > 0.95


def test_maps_against_ray_tests_behind_a_card():
    vis, truth, cos = _against_ray_tests(_card_scene())
    blocked, free = truth == 0, truth == 1
    assert blocked.sum() > 500
    leak = (vis * cos)[blocked].sum() / cos[blocked].sum()       # measured 0.03
    acne = ((1 - vis) * cos)[free].sum() / cos[free].sum()       # measured 0.07
    print(f"leak {leak:.3f} acne {acne:.3f}")
    assert leak < 0.1 and acne < 0.12


def test_pull_push_fills_holes_from_their_neighbourhood_only():
    rng = np.random.default_rng(0)
    full = rng.uniform(1.0, 2.0, (2, 16, 16))
    assert np.array_equal(ism.pull_push(full.copy()), full)      # nothing to fill
    holes = full.copy()
    holes[0, 4:8, 4:8] = np.inf
    holes[1] = np.inf                                            # a map that saw nothing
    out = ism.pull_push(holes)
    assert np.isfinite(out[0]).all() and np.isinf(out[1]).all()
    around = full[0, 2:10, 2:10]
    assert around.min() <= out[0, 4:8, 4:8].min() and out[0, 4:8, 4:8].max() <= around.max()
    # a near occluder's samples are not averaged away by farther ones in the same block
    near = np.full((1, 4, 4), 10.0)
    near[0, 0, 0] = 1.0
    near[0, 1, 1] = np.inf
    assert ism.pull_push(near)[0, 1, 1] < 10.0


def test_nearest_vpls_weights_are_barycentric_and_fall_back_when_collinear():
    frame = np.tile(np.eye(3), (3, 1, 1))
    tri = ism.VPLs(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), frame, np.zeros(3))
    c = np.array([[0.2, 0.3, 0.5]])                              # above the plane z = 0
    idx, w = ism.nearest_vpls(c, np.array([[0.0, 0, 1]]), tri, 0.0)
    projected = (w[0][:, None] * tri.position[idx[0]]).sum(0)
    assert np.allclose(projected, [0.2, 0.3, 0.0]) and np.isclose(w.sum(), 1)
    line = ism.VPLs(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), frame, np.zeros(3))
    idx, w = ism.nearest_vpls(c, np.array([[0.0, 0, 1]]), line, 0.0)
    assert np.isfinite(w).all() and np.isclose(w.sum(), 1) and (w >= 0).all()
    assert idx[0, np.argmax(w)] == 0                             # the nearest counts most
    one = ism.VPLs(np.zeros((1, 3)), frame[:1], np.zeros(1))
    idx, w = ism.nearest_vpls(c, np.array([[0.0, 0, 1]]), one, 0.0)
    assert np.allclose(w, [[1, 0, 0]])


def test_probe_rays_decide_whether_maps_are_needed(caplog):
    base = {"type": "sgreflect", "direct": False, "receiver_visibility": "ism"}
    with caplog.at_level(logging.INFO, logger="sgreflect"):
        open_ = mi.load_dict(base)
        open_.prepare(_card_scene(res=8, card=False))
        carded = mi.load_dict(base)
        carded.prepare(_card_scene(res=8))
    assert open_.data.receiver_visibility == "none"
    assert carded.data.receiver_visibility == "ism"
    assert "no imperfect shadow maps needed" in caplog.text and "imperfect shadow maps built" in caplog.text


def test_ism_image_agrees_with_raytrace_and_does_not_leak_behind_the_card():
    scene = _card_scene(res=32)
    base = {"type": "sgreflect", "direct": False}
    exact = render(scene, base, spp=1)
    none = render(scene, {**base, "receiver_visibility": "none"}, spp=1)
    maps = render(scene, {**base, "receiver_visibility": "ism"}, spp=1)
    l1, e = relative_l1(maps, exact), energy_ratio(maps, exact)
    shadow = exact < 0.5 * none                                  # what the card takes away
    blocked = (none - exact)[shadow].sum()
    leak = (maps - exact)[shadow].sum() / blocked
    print(f"ism vs raytrace: rel L1 {l1:.3f}, energy {e:.3f}, leak {leak:.3f}; "
          f"without visibility: rel L1 {relative_l1(none, exact):.3f}")
    # measured at 32^2: rel L1 0.103 / 0.105, energy 0.901 / 0.900 with isotropic / stretched lobes
    # (0.085, 0.93 at 48^2): the maps are a little darker than the shadow rays
    assert l1 < 0.15 and abs(e - 1) < 0.12
    assert relative_l1(none, exact) > 2.5 * l1                   # the maps see the card
    assert leak < 0.1
