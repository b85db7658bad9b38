"""The sgreflect plugin against Mitsuba's own integrators, and its handling of bad input."""
import contextlib
import logging

import drjit as dr
import numpy as np
import pytest
import mitsuba as mi

from mitsuba_sgreflect import geometry, indirect_pass, lobe_energy, reflected_light, scene_data, scene_order
from conftest import (T, diffuse, energy_ratio, indirect_reference, path_reference, plane_and_panel,
                      relative_l1, render, rough_conductor, sensor)

LIGHTS = {
    "point": {"type": "point", "position": [0.3, 1.5, 1.2], "intensity": {"type": "rgb", "value": 5.0}},
    "spot": {"type": "spot", "cutoff_angle": 35, "intensity": {"type": "rgb", "value": 8.0},
             "to_world": T().look_at(origin=[0.5, 2.0, 1.5], target=[0, 0, -0.3], up=[0, 1, 0])},
    "directional": {"type": "directional", "direction": [-0.3, -1.0, -0.6],
                    "irradiance": {"type": "rgb", "value": 1.5}},
    "area": {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 4.0}},
             "to_world": T().translate([0, 1.8, 0.8]).rotate([1, 0, 0], 90).scale(0.3)},
    "envmap": {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}},
}


@pytest.mark.parametrize("light", list(LIGHTS))
@pytest.mark.parametrize("hide", [False, True])
def test_direct_equals_mitsuba_direct(light, hide):
    scene = mi.load_dict(plane_and_panel(rough_conductor(0.3), light=LIGHTS[light]))
    ours = render(scene, {"type": "sgreflect", "indirect": False, "hide_emitters": hide}, spp=8)
    ref = render(scene, {"type": "direct", "hide_emitters": hide}, spp=8)
    assert np.all(np.isfinite(ours))
    assert np.abs(ours - ref).max() <= 1e-5 * max(1.0, ref.max())


def test_direct_agrees_with_path_depth_2():
    scene = mi.load_dict(plane_and_panel(rough_conductor(0.3), light=LIGHTS["area"]))
    ours = render(scene, {"type": "sgreflect", "indirect": False}, spp=256)
    ref = render(scene, {"type": "path", "max_depth": 2}, spp=256)
    assert abs(ours.mean() / ref.mean() - 1) < 0.02


def test_full_image_is_direct_plus_indirect(monkeypatch):
    # brute force: with a tree, the cut's threshold counts the direct light where the image holds
    # it (test_tree.py), so the indirect light alone would be another image; so does the choice
    # of the pixels where the light is sharp (indirect_pass.sharp_light_pixels), switched off
    monkeypatch.setattr(indirect_pass, "SHARP_LIGHT", 1e30)
    scene = mi.load_dict(plane_and_panel(rough_conductor(0.2)))
    brute = {"type": "sgreflect", "tree_threshold": 10 ** 9}
    full = render(scene, brute, spp=8)      # Mitsuba's direct pass + the indirect pass
    d = render(scene, {**brute, "indirect": False}, spp=8)
    i = render(scene, {**brute, "direct": False}, spp=8, seed=17)   # deterministic
    assert np.allclose(full, d + i, atol=1e-5)


# Indirect light against Mitsuba's path tracer (max_depth 3 minus 2) on small scenes: the
# bounds are the targets (energy within ~15 %, relative L1 below ~0.35).
CASES = {
    "diffuse_panel": (diffuse([0.8, 0.5, 0.3]), None, "rectangle"),
    "glossy_panel": (rough_conductor(0.2), None, "rectangle"),
    "ggx_triangle": (rough_conductor(0.15, "ggx"), None, "triangle"),
    "rough_ggx_panel_spot": (rough_conductor(0.4, "ggx", "Au"), LIGHTS["spot"], "rectangle"),
    "diffuse_panel_directional": (diffuse([0.3, 0.7, 0.4]), LIGHTS["directional"], "rectangle"),
    "plastic_panel_area_light": ({"type": "roughplastic", "alpha": 0.2,
                                  "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.4, 0.7]}},
                                 LIGHTS["area"], "rectangle"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_indirect_matches_path_tracer(case):
    bsdf, light, panel = CASES[case]
    scene = mi.load_dict(plane_and_panel(bsdf, light=light, panel=panel, res=24))
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    ref = indirect_reference(scene, spp=1024, passes=2)
    assert np.all(np.isfinite(ours)) and ours.min() >= 0
    e, l1 = energy_ratio(ours, ref), relative_l1(ours, ref)
    print(f"{case}: energy ratio {e:.3f}, relative L1 {l1:.3f}")
    assert abs(e - 1) < 0.15
    assert l1 < 0.35


def _floor_before_wall(alpha):
    """A GGX aluminium floor of roughness alpha before a diffuse wall, seen at ~65 degrees from
    its normal and lit at 73 degrees by a directional light (24 x 24)."""
    return mi.load_dict({
        "type": "scene",
        "sensor": sensor(24, origin=(0, 1.2, 3.0), target=(0, 0, 0)),
        "floor": {"type": "rectangle", "bsdf": rough_conductor(alpha, "ggx", "Al"),
                  "to_world": T().rotate([1, 0, 0], -90).scale([3, 3, 1])},
        "wall": {"type": "rectangle", "bsdf": diffuse([0.7, 0.7, 0.7]),
                 "to_world": T().translate([0, 1, -1.2]).scale([1.5, 1, 1])},
        "light": {"type": "directional", "direction": [0, -0.3, -1], "irradiance": {"type": "rgb", "value": 1.0}},
    })


@pytest.mark.parametrize("alpha", [0.3, 0.5])
def test_rough_metal_floor_seen_low_and_lit_at_grazing(alpha):
    """A rough GGX floor seen at ~65 degrees from its normal reflects a diffuse wall (diffuse ->
    glossy), and lit at 73 degrees reflects a directional light onto it (glossy -> diffuse): the
    warped lobes' anisotropy matters there (sg.WarpStretch), in the leaves and in the tree's node
    estimates. Measured at alpha 0.5 (whole image, energy / relative L1): 1.30 / 0.30 with
    isotropic lobes, 1.09 / 0.11 with isotropic node estimates, 1.02 / 0.05 with both stretched,
    1.00 / 0.06 with the reflector lobes' shape factor (reflected_light.lobe_shape_factor).
    The floor's own pixels get the diffuse -> glossy term alone, the wall seen up to 75 degrees
    of half vector off the floor lobes' axis, where the warped lobes were 2-4x too dark; without
    the receiver lobes' shape factor (one_bounce.Receiver.lobe_shape) the floor was 1.019 / 0.059
    at alpha 0.5 and 1.101 / 0.115 at alpha 0.3, with it 0.994 / 0.037 and 0.999 / 0.032."""
    scene = _floor_before_wall(alpha)
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    ref = indirect_reference(scene, spp=1024, passes=2)
    e, l1 = energy_ratio(ours, ref), relative_l1(ours, ref)
    floor = indirect_pass.shape_mask(scene, "floor") & (ref.mean(axis=-1) > 0)
    e_floor, l1_floor = energy_ratio(ours[floor], ref[floor]), relative_l1(ours[floor], ref[floor])
    print(f"energy ratio {e:.3f}, relative L1 {l1:.3f}; floor {e_floor:.3f}, {l1_floor:.3f}")
    assert abs(e - 1) < 0.06 and l1 < 0.09
    assert floor.sum() > 200
    assert abs(e_floor - 1) < 0.04 and l1_floor < 0.05


@pytest.mark.parametrize("alpha", [0.3, 0.5])
def test_receivers_at_a_glossy_floors_foot_get_the_path_tracers_light(monkeypatch, alpha):
    """Along the line where the wall stands on the GGX floor, the wall's receivers see the floor's
    triangles, and the floor's the wall's, up to 90 degrees wide, where one direction per triangle
    for the smooth factors is far off. The triangles there are subdivided toward the nearby
    glossy surface (scene_data._subdivide_near_glossy_partners). Measured in the band of pixels
    within two rows of the foot (energy / rel L1 against the path tracer): alpha 0.3 0.946 / 0.054
    without, 0.970 / 0.035 with (brute force 0.970 / 0.036: the 0.980 / 0.027 the shared cuts gave
    before they were refined where too coarse was luck); alpha 0.5 0.943 / 0.058 and 0.985 /
    0.017 (brute force 0.984 / 0.018)."""
    scene = _floor_before_wall(alpha)
    ref = indirect_reference(scene, spp=4096, passes=2)
    wall, floor = indirect_pass.shape_mask(scene, "wall"), indirect_pass.shape_mask(scene, "floor")
    foot = np.zeros_like(wall)
    for k in (1, 2):
        foot[:-k] |= wall[:-k] & floor[k:]
        foot[k:] |= floor[k:] & wall[:-k]
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    monkeypatch.setattr(scene_data, "EXTENT_RATIO_NEAR", 1e9)
    coarse = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    e, l1 = energy_ratio(ours[foot], ref[foot]), relative_l1(ours[foot], ref[foot])
    l1_coarse = relative_l1(coarse[foot], ref[foot])
    print(f"the foot's {foot.sum()} pixels: energy {e:.3f}, rel L1 {l1:.3f}; not subdivided toward the "
          f"floor: energy {energy_ratio(coarse[foot], ref[foot]):.3f}, rel L1 {l1_coarse:.3f}")
    assert foot.sum() > 40
    assert abs(e - 1) < 0.04 and l1 < 0.04
    assert l1 < 0.7 * l1_coarse


def test_glossy_floor_lit_at_grazing_lights_the_wall_right():
    """A GGX 0.25 floor lit at 73 degrees before a diffuse wall: the wall's indirect light is the
    floor's glossy -> diffuse term alone. The warped lobe is symmetric about the mirror direction,
    the true reflection is not (reflected_light.lobe_shape_factor). Measured (wall energy / rel L1):
    1.18 / 0.18 with the symmetric lobe alone, 0.98 / 0.07 with the shape factor."""
    scene = _floor_before_wall(0.25)
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    ref = indirect_reference(scene, spp=1024, passes=2)
    on_wall = indirect_pass.shape_mask(scene, "wall")
    e, l1 = energy_ratio(ours[on_wall], ref[on_wall]), relative_l1(ours[on_wall], ref[on_wall])
    print(f"wall: energy ratio {e:.3f}, relative L1 {l1:.3f}")
    assert on_wall.sum() > 100
    assert abs(e - 1) < 0.06 and l1 < 0.12


def _floor_light_at(scene, si, grid=2000):
    """Quadrature (Float64 sums over a grid of floor points) of the light the receivers `si` (one
    per lane, glossy) get from the diffuse floor (y = 0, |x|, |z| <= 3, reflectance 0.6) lit by
    the scene's point light: Mitsuba's BSDF times the floor's radiance, shadow rays both ways."""
    light = mi.traverse(scene.emitters()[0])
    lp = mi.Point3f(*map(float, np.array(light["position"]).ravel()))
    intensity = float(np.array(light["intensity.value"]).ravel()[0])
    g = ((np.arange(grid) + 0.5) / grid * 6.0 - 3.0).astype(np.float32)
    X, Z = (mi.Float(a.ravel()) for a in np.meshgrid(g, g))
    y = mi.Point3f(X, 0.0, Z)
    to_light = lp - y
    d_l = dr.norm(to_light)
    lit = ~scene.ray_test(mi.Ray3f(mi.Ray3f(y + mi.Vector3f(0, 1e-4, 0), to_light / d_l), d_l * (1 - 1e-4)))
    radiance = dr.select(lit, 0.6 / np.pi * intensity * dr.maximum(to_light.y / d_l, 0.0) / d_l ** 2, 0.0)
    out = []
    for i in range(dr.width(si)):
        rec = dr.gather(mi.SurfaceInteraction3f, si, dr.full(mi.UInt32, i, dr.width(y)))
        d = y - rec.p
        dist = dr.norm(d)
        w = d / dist
        seen = ~scene.ray_test(mi.Ray3f(mi.Ray3f(rec.p + rec.n * 1e-4, w), dist * (1 - 1e-3)))
        f = rec.bsdf().eval(mi.BSDFContext(), rec, rec.to_local(w))
        weight = dr.select(seen, radiance * dr.maximum(-w.y, 0.0) / dist ** 2 * (6.0 / grid) ** 2, 0.0)
        out.append([float(dr.sum(mi.Float64(c * weight))[0]) for c in (f.x, f.y, f.z)])
    return np.array(out)


def test_a_sharp_mirror_shows_the_floor_it_reflects_as_quadrature_does():
    """A GGX 0.05 panel standing on a point-lit diffuse floor, from 0.1 to 1.0 above its foot:
    the diffuse -> glossy light at each receiver against quadrature over the floor (Mitsuba's
    BSDF, the floor's radiance at each point, shadow rays). The receiver's lobe sees a patch of
    the floor smaller than one of its triangles, whose radiance the model takes at its centroid,
    and three SG lobes stand for GGX's long-tailed NDF. Measured: -0.5 % to +1.1 %, +0.6 % on
    average (the fit's core holds a little more than GGX's, whose tail reaches past the floor)."""
    scene = mi.load_dict(plane_and_panel(rough_conductor(0.05, "ggx")))
    integ = mi.load_dict({"type": "sgreflect", "direct": False, "effects": "diffuse_glossy"})
    camera = np.array([0.0, 3.0, 4.0])
    targets = np.array([[0.1, h, -0.8] for h in np.linspace(0.1, 1.0, 16)])
    d = targets - camera
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = mi.Ray3f(mi.Point3f(*(mi.Float(np.full(len(d), c, np.float32)) for c in camera)),
                    mi.Vector3f(*(mi.Float(c.astype(np.float32)) for c in d.T)))
    integ.prepare(scene)
    model = np.array(integ._shade_indirect(scene, rays)[0]).reshape(3, -1).T
    truth = _floor_light_at(scene, scene.ray_intersect(rays))
    ratio = model.mean(axis=1) / truth.mean(axis=1)
    print("model / quadrature:", np.round(ratio, 4))
    assert np.all(truth > 0)
    assert np.all(np.abs(ratio - 1) < 0.015) and abs(ratio.mean() - 1) < 0.01


def test_registration_follows_variant():
    """Registered again on every variant change; scalar variants and those whose colours are not
    RGB (spectral, mono, polarised: they crashed deep in the pre-render step) are refused by name."""
    assert "SGReflectIntegrator" in str(mi.load_dict({"type": "sgreflect"}))
    for variant, message in (("scalar_rgb", "scalar variant 'scalar_rgb'"),
                             ("llvm_ad_spectral", "'llvm_ad_spectral': its one-bounce model works in RGB"),
                             ("llvm_ad_mono", "'llvm_ad_mono'")):
        if variant not in mi.variants():
            continue
        mi.set_variant(variant)
        try:
            with pytest.raises(Exception, match=message):
                mi.load_dict({"type": "sgreflect"})
        finally:
            mi.set_variant("llvm_ad_rgb")
    assert "SGReflectIntegrator" in str(mi.load_dict({"type": "sgreflect"}))


@pytest.mark.parametrize("props, message", [
    ({"pieces": 7}, "pieces"),
    ({"light_visibility": "shadowmap"}, "light_visibility"),
    ({"receiver_visibility": "vsm"}, "receiver_visibility"),
    ({"ism_resolution": 48}, "power of two"),
    ({"effects": "diffuse_diffuse,caustics"}, "caustics"),
    ({"edge_spp": 0}, "edge_spp"),
    ({"cut_error": -0.5}, "cut_error"),
])
def test_bad_property_values_are_named(props, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict({"type": "sgreflect", **props})


def _messages(exc):
    """The error's message and those of the errors it was raised from (mi.render wraps them)."""
    out = []
    while exc is not None:
        out.append(str(exc))
        exc = exc.__cause__ or exc.__context__
    return " | ".join(out)


def test_scene_without_emitter_or_reflector_is_an_error():
    no_light = plane_and_panel(diffuse(0.5))
    del no_light["light"]
    no_light["env"] = {"type": "constant"}       # lights directly, reflects nothing we simulate
    with pytest.raises(Exception) as e:
        render(no_light, {"type": "sgreflect"}, spp=1)
    assert "no light that can be reflected" in _messages(e.value)
    black = plane_and_panel(diffuse(0.0), floor=diffuse(0.0))
    with pytest.raises(Exception) as e:
        render(black, {"type": "sgreflect"}, spp=1)
    assert "no surface that reflects light" in _messages(e.value)


def test_a_scene_whose_reflectors_are_all_in_shadow_renders_its_direct_light():
    """A box under a ceiling that a directional light from above cannot get past: nothing the light
    reaches reflects. The pre-render step said so with an error from deep inside (an empty
    array met a scalar); now it warns and the image is Mitsuba's direct light."""
    d = {"type": "scene", "sensor": sensor(16, origin=(0, 0.2, 2.0), target=(0, 0.5, 0)),
         "box": {"type": "cube", "bsdf": diffuse([0.8, 0.8, 0.8]), "to_world": T().scale(0.1)},
         "ceiling": {"type": "rectangle", "bsdf": diffuse([0.5, 0.5, 0.5]),
                     "to_world": T().translate([0, 1.5, 0]).rotate([1, 0, 0], 90).scale(4.0)},
         "light": {"type": "directional", "direction": [0.3, -1.0, 0.2], "irradiance": {"type": "rgb", "value": 3.0}}}
    with _sgreflect_log() as records:
        img = render(d, {"type": "sgreflect", "direct": False}, spp=1)
    assert any("no reflector is lit" in r.getMessage() and r.levelno == logging.WARNING for r in records)
    assert np.all(img == 0)
    full = render(d, {"type": "sgreflect"}, spp=16)
    direct = render(d, {"type": "direct"}, spp=16)
    assert np.allclose(full, direct, atol=1e-6)


def test_a_reflector_wholly_behind_the_receivers_tangent_plane_sends_it_nothing():
    """A GGX 0.2 floor seen at grazing and a lit diffuse card standing wholly below its plane,
    where the floor's lobes point: the floor's BRDF is 0 below its horizon, and the floor is
    unlit, so there is no one-bounce light at all. Brute force took light from the card (the SG
    integral over it counts the lobes' tails below the horizon, and the one direction its smooth
    factors are taken in lay above it), the tree did not (its nodes' boxes lay behind the plane):
    the same triangles in both now."""
    d = {"type": "scene", "sensor": sensor(24, origin=(0, 0.35, 3.0), target=(0, 0, -1.0), fov=30),
         "floor": {"type": "rectangle", "bsdf": rough_conductor(0.2, "ggx"),
                   "to_world": T().rotate([1, 0, 0], -90)},
         "card": {"type": "rectangle", "bsdf": diffuse([0.8, 0.8, 0.8]),
                  "to_world": T().translate([0, -0.35, -1.3]).scale([1.0, 0.3, 1])},
         "light": {"type": "point", "position": [0.0, -0.3, 0.2], "intensity": {"type": "rgb", "value": 3.0}}}
    for tree_threshold in (10 ** 9, 1):
        img = render(d, {"type": "sgreflect", "direct": False, "receiver_visibility": "none",
                         "tree_threshold": tree_threshold}, spp=1)
        assert np.all(img == 0), tree_threshold


def test_scene_change_is_picked_up():
    scene = mi.load_dict(plane_and_panel(diffuse([0.8, 0.8, 0.8])))
    integ = mi.load_dict({"type": "sgreflect", "direct": False, "edge_spp": 1})
    a = render(scene, integ, spp=1)
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("reflectance.value")][0]
    params[key] = mi.Color3f(0.2, 0.2, 0.2)
    params.update()
    b = render(scene, integ, spp=1)
    assert b.sum() < 0.9 * a.sum()


def _with_blocker(scene_dict, z, y, size):
    """A black horizontal card in the scene (blocks, reflects nothing)."""
    scene_dict["blocker"] = {"type": "rectangle", "bsdf": diffuse(0.0),
                             "to_world": T().translate([0, y, z]).rotate([1, 0, 0], 90).scale(size)}
    return scene_dict


def test_receiver_visibility_raytrace_matches_path_tracer_behind_a_blocker():
    # A card just above the floor in front of the glossy panel shadows part of its caustic.
    d = _with_blocker(plane_and_panel(rough_conductor(0.2), res=24), z=0.2, y=0.25, size=[0.6, 0.4, 1])
    scene = mi.load_dict(d)
    traced = render(scene, {"type": "sgreflect", "direct": False}, spp=4)
    unblocked = render(scene, {"type": "sgreflect", "direct": False, "receiver_visibility": "none",
                               "light_visibility": "none"}, spp=4)
    ref = indirect_reference(scene, spp=1024, passes=2)
    e, l1 = energy_ratio(traced, ref), relative_l1(traced, ref)
    print(f"blocked: energy ratio {e:.3f}, relative L1 {l1:.3f}; without visibility {energy_ratio(unblocked, ref):.3f}")
    assert abs(e - 1) < 0.15 and l1 < 0.35
    assert energy_ratio(unblocked, ref) > 1.15      # the blocker matters, and raytrace sees it


def test_light_visibility_raytrace_shadows_the_reflector():
    # A card between the light and the panel: the panel gets (almost) no light, so little to reflect.
    d = _with_blocker(plane_and_panel(rough_conductor(0.2), res=16), z=0.4, y=1.0, size=[1.2, 1.2, 1])
    d["light"] = {"type": "point", "position": [0.0, 1.1, 1.6], "intensity": {"type": "rgb", "value": 6.0}}
    lit = dict(plane_and_panel(rough_conductor(0.2), res=16), light=d["light"])
    shadowed = render(d, {"type": "sgreflect", "direct": False}, spp=1)
    open_ = render(lit, {"type": "sgreflect", "direct": False}, spp=1)
    ref = indirect_reference(mi.load_dict(d), spp=512, passes=1)
    assert shadowed.sum() < 0.5 * open_.sum()
    assert abs(shadowed.sum() - ref.sum()) < 0.05 * open_.sum()


def _sees_the_light(scene, data, light_position, points):
    """The reflector triangles' vertices in `data` (N, 3, 3) and whether each of `points`
    stratified points on them sees the point light (N, points): Mitsuba's own shadow rays,
    independent of sgreflect's."""
    V = np.stack([np.array(data.buffers[f'v{k}']).reshape(-1, 3) for k in range(3)], 1)
    P = np.einsum('sk,nkj->nsj', geometry.stratified_barycentrics(points), V).reshape(-1, 3)
    d = np.asarray(light_position) - P
    ray = mi.Ray3f(mi.Point3f(*(P + 1e-4 * d).T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    ray.maxt = 0.999
    return V, ~np.array(scene.ray_test(ray)).reshape(len(V), -1)


def _partly_lit_area(scene, data, light_position, points=64):
    """Area of the reflector triangles in `data` on which some of `points` stratified points see the
    point light and others do not."""
    V, lit = _sees_the_light(scene, data, light_position, points)
    area = 0.5 * np.linalg.norm(np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]), axis=1)
    return area[lit.any(axis=1) & ~lit.all(axis=1)].sum()


def test_triangles_that_a_shadow_crosses_are_split(monkeypatch):
    # The panel stands on the floor and shadows it from the light in front: a floor triangle across
    # the shadow's edge would shine with its mean light from all of its area, also into the shadow.
    d = plane_and_panel(rough_conductor(0.2), res=8)
    scene = mi.load_dict(d)
    light = d["light"]["position"]
    # the midpoint splits alone: no subdivision toward the panel, no cut along the edge
    monkeypatch.setattr(scene_data, "EXTENT_RATIO_NEAR", 1e9)
    monkeypatch.setattr(scene_data, "_cut_along_shadow_lines", _uncut)
    def partly_lit_area(levels, hard_levels):
        monkeypatch.setattr(scene_data, "SHADOW_SPLIT_LEVELS", levels)
        monkeypatch.setattr(scene_data, "SHADOW_SPLIT_LEVELS_HARD", hard_levels)
        return _partly_lit_area(scene, scene_data.prepare(scene, scene_data.Settings()), light)
    unsplit, three, six = partly_lit_area(0, 0), partly_lit_area(3, 3), partly_lit_area(3, 6)
    print(f"area of partly lit triangles: {unsplit:.3f} unsplit, {three:.3f} split 3 times, {six:.4f} 6 times")
    assert unsplit > 0.5                  # the shadow's edge crosses the floor's triangles
    assert three < 0.25 * unsplit         # each split halves the strip the edge leaves partly lit
    # a point light's edge, three levels more: measured with 64 points, part of the strip lies in
    # triangles whose 16 points all agree and which are not split (0.54 of `three` here)
    assert six < 0.7 * three
    none = scene_data.prepare(scene, scene_data.Settings(light_visibility="none"))
    assert none.stats["triangles"] < scene_data.prepare(scene, scene_data.Settings()).stats["triangles"]


def _uncut(scene, tris, settings, warned, budget):
    """scene_data._cut_along_shadow_lines cutting nothing."""
    return tris, np.arange(len(tris))


def _misplaced_light(scene, data, light_position, points=256):
    """The share of a point light's irradiance on the reflector triangles (times area) that the
    model's one light per triangle puts into their shadowed parts or takes from their lit ones:
    over the triangles, the mean of |v - mean v| for the visibility v at `points` ray-traced
    points each, weighted by the unshadowed irradiance at the centroid, against its mean."""
    V, lit = _sees_the_light(scene, data, light_position, points)
    face = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
    to_light = np.asarray(light_position) - V.mean(axis=1)
    E = np.abs(np.einsum('nj,nj->n', face, to_light)) / np.linalg.norm(to_light, axis=1) ** 3   # x 2 area
    return (E * np.abs(lit - lit.mean(axis=1, keepdims=True)).mean(axis=1)).sum() / (E * lit.mean(axis=1)).sum()


@pytest.mark.parametrize("levels", [0, 3])
def test_triangles_a_hard_shadow_still_crosses_are_cut_along_it(monkeypatch, levels):
    # After the splits (none, or 3 levels here), the triangles along a point light's shadow edge
    # are still partly lit and the model gives each its mean light: the floor behind the panel,
    # along the edges of the shadow it casts. Cut along the edge, fitted as a line, each side
    # gets its own.
    d = plane_and_panel(rough_conductor(0.2), res=8)
    scene = mi.load_dict(d)
    monkeypatch.setattr(scene_data, "SHADOW_SPLIT_LEVELS", min(levels, 3))
    monkeypatch.setattr(scene_data, "SHADOW_SPLIT_LEVELS_HARD", levels)
    cut = _misplaced_light(scene, scene_data.prepare(scene, scene_data.Settings()), d["light"]["position"])
    monkeypatch.setattr(scene_data, "_cut_along_shadow_lines", _uncut)
    uncut = _misplaced_light(scene, scene_data.prepare(scene, scene_data.Settings()), d["light"]["position"])
    print(f"misplaced share of the light: {uncut:.5f} split {levels} times, {cut:.5f} split and cut")
    assert cut < 0.3 * uncut


def _floor_behind_a_wall():
    """One big floor triangle across the foot of a black wall (x = 0), a point light and a
    diffuse receiver panel on the +x side: the wall shadows the floor's -x part and hides it from
    the receiver, so the receiver sees only the lit part of the one triangle that is half dark."""
    floor = mi.Mesh("floor", 3, 1)
    p = mi.traverse(floor)
    p["vertex_positions"] = mi.Float(np.array([-1.0, 0, -1.5, 0.0, 0, 1.5, 1.2, 0, -1.5], np.float32))
    p["faces"] = mi.UInt32(np.array([0, 1, 2], np.uint32))
    p.update()
    floor.set_bsdf(mi.load_dict(diffuse([0.8, 0.8, 0.8])))
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 40, "near_clip": 1e-3,
                   "to_world": T().look_at(origin=[0.25, 0.3, 0.0], target=[0.8, 0.3, 0.0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "floor": floor,
        "wall": {"type": "cube", "bsdf": diffuse([0.0, 0.0, 0.0]),
                 "to_world": T().translate([0, 0.75, 0]).scale([0.02, 0.75, 2.0])},
        "receiver": {"type": "rectangle", "bsdf": diffuse([0.8, 0.8, 0.8]),
                     "to_world": T().translate([0.8, 0.3, 0]).rotate([0, 1, 0], -90).scale([0.3, 0.2, 1])},
        "light": {"type": "point", "position": [1.5, 1.0, 0.0], "intensity": {"type": "rgb", "value": 5.0}}})


def test_a_receiver_that_sees_only_the_lit_part_of_a_triangle_gets_its_light(monkeypatch):
    # The model gives the half-dark floor triangle its mean light over all of it. Shadow rays
    # toward its centroid and corners found half of it hidden behind the wall too, and counted
    # the dark half twice (0.75 of the path tracer's light on the receiver); aimed at the lit
    # part (scene_data._visibility_targets) they see all of it. Unsplit (max_triangles 6 keeps the
    # floor one triangle) and split twice along the shadow's edge, both within 3 %.
    scene = _floor_behind_a_wall()
    ref = indirect_reference(scene, spp=4096, passes=2)
    for levels, max_triangles in ((0, 6), (2, 10000)):
        monkeypatch.setattr(scene_data, "SHADOW_SPLIT_LEVELS", 0)
        monkeypatch.setattr(scene_data, "SHADOW_SPLIT_LEVELS_HARD", levels)
        img = render(scene, {"type": "sgreflect", "direct": False, "max_triangles": max_triangles}, spp=1)
        print(f"split {levels} times: energy {energy_ratio(img, ref):.3f}")
        assert abs(energy_ratio(img, ref) - 1.0) < 0.03


def test_effects_are_additive():
    scene = mi.load_dict(plane_and_panel({"type": "roughplastic", "alpha": 0.15,
                                          "diffuse_reflectance": {"type": "rgb", "value": 0.4}},
                                         floor={"type": "roughplastic", "alpha": 0.3}, res=16))
    # brute force: with the reflector tree the cuts depend on the total, so the parts differ
    # from the whole by up to the cut's error (test_tree checks that error)
    base = {"type": "sgreflect", "direct": False, "edge_spp": 1, "tree_threshold": 10 ** 9}
    total = render(scene, {**base, "effects": "all"}, spp=1)
    parts = [render(scene, {**base, "effects": name}, spp=1)
             for name in ("diffuse_diffuse", "diffuse_glossy", "glossy_diffuse", "glossy_glossy")]
    assert all(p.sum() > 0 for p in parts)
    assert np.allclose(sum(parts), total, rtol=1e-4, atol=1e-6)
    auto = render(scene, {**base, "effects": "auto"}, spp=1)
    assert np.allclose(auto, total, rtol=1e-4, atol=1e-6)


def test_sphere_reflector_matches_path_tracer():
    d = plane_and_panel(diffuse(0.5), res=24)
    del d["panel"]
    d["ball"] = {"type": "sphere", "center": [0, 0.45, -0.3], "radius": 0.45, "bsdf": rough_conductor(0.25, "ggx", "Cu")}
    scene = mi.load_dict(d)
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=4)
    ref = indirect_reference(scene, spp=1024, passes=2)
    e, l1 = energy_ratio(ours, ref), relative_l1(ours, ref)
    print(f"sphere: energy ratio {e:.3f}, relative L1 {l1:.3f}")
    assert np.all(np.isfinite(ours)) and ours.min() >= 0
    assert abs(e - 1) < 0.15 and l1 < 0.35


#: A turn, a shift and a mirror (x -> -x), and the panel and ball they move (rough silver, GGX gold).
MIRROR = T().translate([0.1, 0.0, 0.05]).rotate([0, 1, 0], 20).scale([-1, 1, 1])
TURN = T().translate([0.1, 0.0, 0.05]).rotate([0, 1, 0], 20)
PANEL_AT = T().translate([0, 0.6, -0.8]).scale([0.9, 0.6, 1])
BALL_AT = T().translate([0.5, 0.3, 0.2]).scale(0.25)


def _against_path_tracer(scene, label, spp, integrator=None):
    """(energy ratio, rel L1) of sgreflect's indirect light against path max_depth 3 minus 2, printed."""
    ours = render(scene, integrator or {"type": "sgreflect", "direct": False}, 1)
    ref = indirect_reference(scene, spp, passes=2)
    e, l1 = energy_ratio(ours, ref), relative_l1(ours, ref)
    print(f"{label}: energy ratio {e:.3f}, relative L1 {l1:.3f}")
    return e, l1


@pytest.mark.parametrize("side", ["reflector", "receiver"])
def test_rough_beckmann_metal_gets_the_path_tracers_light(side):
    """Mitsuba's default microfacet distribution at alpha 0.5, as the glossy panel that reflects
    the light onto the floor, or as the floor that reflects the lit diffuse panel (32 x 32). Its
    SG lobe exp(2 / alpha^2 (h.n - 1)) / (pi alpha^2) holds 0.875 of the NDF's projected area
    at alpha 0.5 (0.98 at 0.2): the energy correction (``lobe_energy``) makes that up, and the
    lobes' shape factor (``reflected_light.lobe_shape_factor``) undid it while it took that SG
    for the exact NDF (measured, energy / rel L1 against the path tracer: reflector 0.868 /
    0.133, receiver 0.859 / 0.143; with the Beckmann NDF itself 0.998 / 0.027 and 0.994 / 0.025)."""
    metal = rough_conductor(0.5)
    d = plane_and_panel(metal, res=32) if side == "reflector" else \
        plane_and_panel(diffuse([0.7, 0.7, 0.7]), res=32, floor=metal)
    e, l1 = _against_path_tracer(mi.load_dict(d), f"Beckmann 0.5 {side}", 4096)
    assert abs(e - 1) < 0.03 and l1 < 0.05


def _panel_and_ball(placement, instanced):
    """The floor with the panel and the ball moved by `placement`: as shapes of their own, or
    as a shapegroup placed by an instance."""
    d = plane_and_panel(rough_conductor(0.2), res=32)
    panel = d.pop("panel")
    ball = {"type": "sphere", "bsdf": rough_conductor(0.1, "ggx", "Au")}
    if instanced:
        d["group"] = {"type": "shapegroup", "panel": dict(panel, to_world=PANEL_AT), "ball": dict(ball, to_world=BALL_AT)}
        d["placed"] = {"type": "instance", "shapegroup": {"type": "ref", "id": "group"}, "to_world": placement}
    else:
        d["panel"], d["ball"] = dict(panel, to_world=placement @ PANEL_AT), dict(ball, to_world=placement @ BALL_AT)
    return d


def test_instances_reflect_as_the_shapes_they_place():
    """A shapegroup (a one-sided mesh and an analytic sphere) placed by an instance: turned, the
    same image as the two shapes placed there themselves; mirrored too (Mitsuba moves an
    instance's normals with its transform, not its winding), the path tracer's light."""
    own = render(_panel_and_ball(TURN, False), {"type": "sgreflect", "direct": False}, 1)
    placed = render(_panel_and_ball(TURN, True), {"type": "sgreflect", "direct": False}, 1)
    assert own.sum() > 0 and relative_l1(placed, own) < 2e-3
    e, l1 = _against_path_tracer(_panel_and_ball(MIRROR, True), "mirrored instance", 1024)
    assert abs(e - 1) < 0.05 and l1 < 0.12


def test_a_mirrored_one_sided_mesh_reflects_from_its_shading_side():
    """Under a mirroring to_world Mitsuba moves a mesh's vertices and vertex normals but keeps its
    winding, so the face normal points away from the normals, and its one-sided BSDF reflects on
    the normals' side (the shading frame's). Taken by the winding, the panel reflected on the
    wrong side: energy 0.66, rel L1 0.35 against the path tracer."""
    e, l1 = _against_path_tracer(_panel_and_ball(MIRROR, False), "mirrored shapes", 1024)
    assert abs(e - 1) < 0.05 and l1 < 0.12


@pytest.mark.parametrize("light", [
    {"type": "spot", "cutoff_angle": 22, "beam_width": 20, "intensity": {"type": "rgb", "value": 8.0},
     "to_world": T().look_at(origin=[0.5, 2.0, 1.5], target=[0, 0.3, -0.5], up=[0, 1, 0])},
    {"type": "projector", "fov": 40, "scale": 4.0,
     "to_world": T().look_at(origin=[0.5, 2.0, 1.5], target=[0, 0.3, -0.5], up=[0, 1, 0])}],
    ids=["spot", "projector"])
def test_a_light_cone_inside_a_big_triangle_is_reflected(light):
    """A narrow spot's cone (a projector's frustum) falls inside one of the floor's two triangles,
    between the four points at which the pre-render step tests whether light reaches it: the
    floor must still be subdivided and reflect it. (It was dropped as unlit: the glossy panel that
    mirrors it got 0.61 of the path tracer's light; energy 0.84 / 0.83, rel L1 0.195 / 0.226.)"""
    e, l1 = _against_path_tracer(plane_and_panel(rough_conductor(0.2), res=32, light=light), light["type"], 4096)
    assert abs(e - 1) < 0.05 and l1 < 0.1


def test_a_scene_of_small_triangles_only_renders():
    """Every reflector triangle already smaller than the subdivision wants (two tessellated balls,
    a point light): the test for big triangles that a light's cone could fall inside finds none
    (an empty batch once stopped the pre-render step with "operands have incompatible sizes").
    The light is the path tracer's within what a glossy ball over a diffuse one allows (measured
    0.928 / 0.165, 0.909 / 0.175 before Beckmann's shape factor took its NDF: the rest is not
    looked into yet, README "configurations outside the shipped scenes")."""
    d = {"type": "scene", "sensor": sensor(32),
         "ball": {"type": "sphere", "radius": 0.3, "bsdf": rough_conductor(0.2)},
         "under": {"type": "sphere", "center": [0, -1, 0], "radius": 0.5, "bsdf": diffuse(0.5)},
         "light": {"type": "point", "position": [0, 3, 3], "intensity": {"type": "rgb", "value": 10.0}}}
    e, l1 = _against_path_tracer(mi.load_dict(d), "small triangles only", 4096)
    assert abs(e - 1) < 0.15 and l1 < 0.25


def _sphere_mesh(n, centre, radius):
    """A UV sphere as a mesh of 4 n^2 triangles with vertex normals."""
    theta, phi = np.meshgrid(np.linspace(0, np.pi, n + 1), np.linspace(0, 2 * np.pi, 2 * n + 1), indexing="ij")
    N = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)], -1).reshape(-1, 3)
    idx = np.arange(N.shape[0]).reshape(n + 1, 2 * n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    mesh = mi.Mesh("ball", len(N), len(F), has_vertex_normals=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float((N * radius + centre).astype(np.float32).ravel())
    p["vertex_normals"] = mi.Float(N.astype(np.float32).ravel())
    p["faces"] = mi.UInt32(F.astype(np.uint32).ravel())
    p.update()
    return mesh


def test_a_dense_mesh_leaves_room_to_subdivide_the_floor():
    """max_triangles caps what subdivision adds: a glossy sphere mesh with more lit triangles than
    the subdivision's share of it still leaves the floor under it split toward the light and
    along the sphere's shadow. (With the cap on the total, the sphere's 1150 lit triangles left
    no room: 138 diffusely lit triangles, rel L1 0.357 and energy 0.913 against the path tracer.)"""
    d = plane_and_panel(diffuse(0.5), res=24)
    del d["panel"]
    ball = _sphere_mesh(24, np.array([0.0, 0.45, -0.3]), 0.4)
    ball.set_bsdf(mi.load_dict(rough_conductor(0.2, "ggx", "Cu")))
    d["ball"] = ball
    scene = mi.load_dict(d)
    integ = mi.load_dict({"type": "sgreflect", "direct": False, "max_triangles": 2000})
    e, l1 = _against_path_tracer(scene, "dense sphere mesh", 1024, integ)
    print(f"{integ.data.stats['diffuse_triangles']} diffusely lit triangles")
    assert integ.data.stats["input_triangles"] > 1000 and integ.data.stats["diffuse_triangles"] > 500
    assert abs(e - 1) < 0.1 and l1 < 0.25


@pytest.mark.parametrize("shape", [
    {"type": "sphere", "to_world": T().translate([0, 0.4, -0.4]).scale(0.4), "bsdf": rough_conductor(0.2, "ggx")},
    {"type": "cylinder", "to_world": T().translate([0, 0, -0.6]).rotate([1, 0, 0], -90).scale([0.4, 0.4, 0.8]),
     "bsdf": rough_conductor(0.15)}], ids=["sphere", "cylinder"])
def test_a_curved_reflector_lights_the_floor_it_stands_on(shape):
    """A tessellated sphere (cylinder) touching the floor: its facets near the floor are split
    toward it, and the pieces must keep their facet's lift off the tessellation, or the true
    surface shadows them (the floor's light 0.83 / 0.82 of the path tracer's, the caustic next to
    the contact missing; the same with the lift: 0.96 / 0.94)."""
    d = plane_and_panel(diffuse(0.6), res=24)
    del d["panel"]
    d["reflector"] = shape
    scene = mi.load_dict(d)
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    ref = indirect_reference(scene, spp=4096, passes=2)
    floor = ~indirect_pass.shape_mask(scene, "reflector")
    e, e_floor = energy_ratio(ours, ref), energy_ratio(ours[floor], ref[floor])
    print(f"{shape['type']}: energy ratio {e:.3f}, on the floor {e_floor:.3f}, relative L1 {relative_l1(ours, ref):.3f}")
    assert abs(e - 1) < 0.06 and abs(e_floor - 1) < 0.09


def _two_balls(res):
    """A GGX 0.5 silver ball 0.2 above a diffuse ball, lit from behind and seen from the front:
    the light they exchange is at their rims, where the metal ball is seen (diffuse -> glossy)
    and lit (glossy -> diffuse) at grazing angles."""
    return mi.load_dict({
        "type": "scene", "sensor": sensor(res, origin=(0, 3.0, 4.0), target=(0, -0.3, 0), fov=14),
        "ball": {"type": "sphere", "radius": 0.3, "bsdf": rough_conductor(0.5, "ggx")},
        "under": {"type": "sphere", "center": [0, -1, 0], "radius": 0.5, "bsdf": diffuse(0.5)},
        "light": {"type": "point", "position": [0, 3, -3], "intensity": {"type": "rgb", "value": 10.0}}})


def test_rims_seen_and_lit_at_grazing_get_the_path_tracers_light(monkeypatch):
    """At grazing angles the GGX lobes' tails are far heavier than their warped SGs': the lobes'
    shape factor (``reflected_light.lobe_shape_factor``) goes past its old bound of 10 there,
    and the energy correction (``lobe_energy``) past its old 1.5; and lit at grazing, the metal
    ball's facets near its terminator are split until their normals' spread is small against
    the light's incidence (``scene_data.GRAZING_SPREAD``). Each is checked against the path
    tracer by turning it off, on the metal ball's pixels seen within 73 degrees of grazing
    (cos < 0.3; the diffuse ball's light) and on the diffuse ball's (the metal ball's light).
    Measured (energy against the path tracer, rim / diffuse ball): 0.948 / 0.949; old bounds
    0.916 / 0.916; no grazing split 0.947 / 0.911."""
    def variant(*patches):
        """The image with each (module, name, value) of `patches` set for its render."""
        with monkeypatch.context() as m:
            for module, name, value in patches:
                m.setattr(module, name, value)
            lobe_energy.table.cache_clear(), lobe_energy.device_table.cache_clear()
            img = render(_two_balls(48), {"type": "sgreflect", "direct": False}, spp=1)
        lobe_energy.table.cache_clear(), lobe_energy.device_table.cache_clear()
        return img

    scene = _two_balls(48)
    # (at 2 x 4096 spp the caustic's fireflies put the diffuse ball's energy ratio 5 % off)
    ref = indirect_reference(scene, spp=16384, passes=4)
    cos_o = indirect_pass.pixel_centres(lambda ray: dr.abs(dr.dot(scene.ray_intersect(ray).n, ray.d)),
                                        scene.sensors()[0])
    rim = indirect_pass.shape_mask(scene, "ball") & (cos_o < 0.3)
    under = indirect_pass.shape_mask(scene, "under")
    ours = render(scene, {"type": "sgreflect", "direct": False}, spp=1)
    old_bounds = variant((reflected_light, "SHAPE_MAX", 10.0), (lobe_energy, "C_MAX", 1.5))
    unsplit = variant((scene_data, "GRAZING_SPREAD", np.inf))
    e = {name: (energy_ratio(img[rim], ref[rim]), energy_ratio(img[under], ref[under]))
         for name, img in (("ours", ours), ("old bounds", old_bounds), ("no grazing split", unsplit))}
    print(f"{rim.sum()} rim pixels; " + ", ".join(f"{k} {r:.3f} / {u:.3f}" for k, (r, u) in e.items()))
    assert rim.sum() > 30
    assert e["ours"][0] > 0.93 and e["ours"][1] > 0.93
    assert 1 - e["ours"][0] < 0.8 * (1 - e["old bounds"][0]) and 1 - e["ours"][1] < 0.8 * (1 - e["old bounds"][1])
    assert 1 - e["ours"][1] < 0.8 * (1 - e["no grazing split"][1])


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_scene_scale_does_not_matter(scale):
    def scaled(s):
        d = plane_and_panel(rough_conductor(0.1), res=16)
        for k in ("floor", "panel"):
            d[k]["to_world"] = T().scale(s) @ d[k]["to_world"]
        d["light"] = {"type": "point", "position": [0.0, 1.2 * s, 1.6 * s],
                      "intensity": {"type": "rgb", "value": 6.0 * s * s}}
        d["sensor"] = sensor(16, origin=(0, 3.0 * s, 4.0 * s), target=(0, 0, 0.3 * s), near_clip=1e-2 * s)
        return d
    base = render(scaled(1.0), {"type": "sgreflect", "direct": False, "edge_spp": 1}, spp=1)
    other = render(scaled(scale), {"type": "sgreflect", "direct": False, "edge_spp": 1}, spp=1)
    assert np.all(np.isfinite(other)) and base.sum() > 0
    assert relative_l1(other, base) < 0.02


def test_image_does_not_depend_on_the_order_shapes_and_lights_are_declared_in():
    """Mitsuba loads a scene's objects in parallel, so their order changes between processes;
    the pre-render step sorts them (``scene_order``). Declared in opposite orders, a scene with
    three reflectors in trees and two lights gives the same order and the same image, bit for bit."""
    d = plane_and_panel(rough_conductor(0.2), res=16)
    d["ball"] = {"type": "sphere", "center": [0.7, 0.3, 0.0], "radius": 0.3, "bsdf": diffuse([0.3, 0.5, 0.7])}
    d["light_2"] = {"type": "point", "position": [-1.0, 1.5, 1.0], "intensity": {"type": "rgb", "value": 3.0}}
    reverse = {"type": "scene", **{k: v for k, v in reversed(list(d.items())) if k != "type"}}
    scenes = [mi.load_dict(d), mi.load_dict(reverse)]
    orders = [[p.shape.id() for p in scene_order.shapes(sc)] for sc in scenes]
    assert orders[0] == orders[1]
    lights = [[e.id() for e in scene_order.emitters(sc)] for sc in scenes]
    assert lights[0] == lights[1]
    integ = {"type": "sgreflect", "direct": False, "tree_threshold": 2, "edge_spp": 4}
    images = [render(sc, integ, spp=1) for sc in scenes]
    assert images[0].max() > 0 and np.array_equal(images[0], images[1])


def test_repeated_renders_keep_the_scene_spp():
    d = plane_and_panel(rough_conductor(0.2), res=16)
    d["sensor"]["sampler"]["sample_count"] = 32
    scene = mi.load_dict(d)
    integ = mi.load_dict({"type": "sgreflect", "edge_spp": 1})
    first = render(scene, integ, spp=0)
    second = render(scene, integ, spp=0)
    assert scene.sensors()[0].sampler().sample_count() == 32
    assert np.array_equal(first, second)     # same seed, same spp: the same image


def test_edge_supersampling_reduces_silhouette_error():
    scene = mi.load_dict(plane_and_panel(rough_conductor(0.15, "ggx"), res=24))
    ref = indirect_reference(scene, spp=1024, passes=2)
    err = {k: relative_l1(render(scene, {"type": "sgreflect", "direct": False, "edge_spp": k}, spp=1), ref)
           for k in (1, 16)}
    print(f"indirect relative L1: edge_spp=1 {err[1]:.3f}, edge_spp=16 {err[16]:.3f}")
    assert err[16] < 0.9 * err[1]


def _strip_film():
    """An 8 x 4 orthographic film with a box filter, looking down at the plane z = 0."""
    return mi.load_dict({"type": "orthographic",
                         "film": {"type": "hdrfilm", "width": 8, "height": 4, "rfilter": {"type": "box"}}})


def _film_x(ray):
    """The film x (pixels) of a ray of ``_strip_film``, which spans world x from 1 to -1."""
    return (1.0 - ray.o.x) * 4.0


def _plane_surface(ray):
    """``indirect_pass.render``'s surface_fn for one shape, the plane z = 0, under ``_strip_film``."""
    width = dr.width(ray.o.x)
    return dr.zeros(mi.UInt32, width), dr.zeros(mi.Vector3f, width) + mi.Vector3f(0, 0, 1), \
        mi.Point3f(ray.o.x, ray.o.y, 0.0)


@pytest.mark.parametrize("tilt, spp", [(0.0, 16), (10.0, 16), (0.0, 64)])
def test_edge_pixels_take_each_surfaces_share_shading_only_what_no_centre_sees(tilt, spp):
    """The indirect pass over made-up surfaces on an 8x4 orthographic film, by film x (pixels):
    A (x < 2.3, light 1 + x), B (light 5) with a strip C (2.56 <= x < 2.7, light 20) that no
    pixel centre sees, and the background from x = 6. Each edge pixel must be its k x k
    sub-samples' mean light (k^2 = spp), A's taken from the centres around them (off by at most
    one pixel's slope where only one A centre is near), C's shaded. Only C's sub-samples are
    shaded besides the centres, at most 4 x 4 per pixel (with 8 x 8, C's two columns of
    sub-samples lie in one column of the 4 x 4 cells: 4 shaded per pixel row, the others copy
    them), the background's centres are not shaded, and background pixels next to background are
    no edges. With B tilted away (z = 10 x, seen at a grazing angle: a pixel spans 10 footprints
    of it), B's sub-samples far from its centres are shaded too."""
    sensor = _strip_film()
    rays = {"shaded": 0, "surfaces": 0}
    U = mi.UInt32

    def surface(ray):
        x, width = _film_x(ray), dr.width(ray.o.x)
        rays["surfaces"] += width
        on_c = (x >= 2.56) & (x < 2.7)
        sid = dr.select(x < 2.3, U(1), dr.select(on_c, U(3), dr.select(x < 6.0, U(2), U(0xFFFFFFFF))))
        tilted = sid == 2
        n = dr.select(tilted, dr.normalize(mi.Vector3f(-tilt, 0, 1)), mi.Vector3f(0, 0, 1))
        p = mi.Point3f(ray.o.x, ray.o.y, dr.select(tilted, tilt * ray.o.x, 0.0))
        hit = sid != 0xFFFFFFFF
        return sid, dr.select(hit, n, 0.0), dr.select(hit, p, 0.0)

    def light(x):
        return dr.select(x < 2.3, 1.0 + x, dr.select((x >= 2.56) & (x < 2.7), 20.0, dr.select(x < 6.0, 5.0, 0.0)))

    def shade(ray, cuts, texture):
        rays["shaded"] += dr.width(ray.o.x)
        return mi.Color3f(light(_film_x(ray)))
    img = indirect_pass.render(shade, surface, sensor, edge_spp=spp)[..., 0]
    k = int(round(spp ** 0.5))
    sub = np.array([i + (np.arange(k) + 0.5) / k for i in range(8)])          # sub-sample x per pixel
    truth = np.asarray(light(mi.Float(sub.ravel())).numpy()).reshape(8, k).mean(axis=1)
    assert np.allclose(img, img[0])                                        # nothing depends on y
    assert np.allclose(img[0, [0, 3, 4, 5, 6, 7]], [1.5, 5, 5, 5, 0, 0], atol=1e-6)
    assert np.all(np.abs(img[0, [1, 2]] - truth[[1, 2]]) <= 0.25)        # one column of k, one pixel's slope
    assert abs(img[0, 2] - 5.0) > 2.5                                      # the strip's light is in
    # C's column of cells; tilted, also B's sub-samples more than 1.5 footprints (0.375 px of x
    # at this slope) from both B centres around them: x = 2.875, 5.125, 5.875
    shaded_per_row = 4 if tilt == 0 else 4 + 3 * 4
    assert rays["shaded"] == 24 + 4 * shaded_per_row      # the 6 x 4 centres on a surface, not the background's
    # the centres, the sub-samples of edge pixels 1, 2, 5, 6 per row, and the centres of the cells shaded
    assert rays["surfaces"] == 32 + 4 * 4 * spp + 4 * shaded_per_row


@pytest.mark.parametrize("direct", [0.0, 1000.0])
def test_a_sharp_edge_of_the_light_is_box_filtered_by_shaded_sub_samples(direct):
    """One plane over an 8 x 4 orthographic film whose light steps from 1 to 10 at film x = 3.3
    (a caustic's edge) and rises linearly from x = 5: the pixels where the light at the centres
    bends by more than a tenth of their total light (pixels 2 and 3, |1 - 2 + 10| = 9) are
    supersampled, their sub-samples shaded at the centres of a SHARP_PER_AXIS^2 grid of cells,
    so pixel 3 gets its box-filtered light (7.3; its centre alone 10) to within the grid's
    resolution (half the step over SHARP_PER_AXIS). The
    ramp's pixels keep their centres (exact there), and under a bright direct light (1000, the
    total the bend is measured against) nothing is supersampled."""
    sensor = _strip_film()
    light = lambda x: dr.select(x < 3.3, 1.0, 10.0) + dr.maximum(x - 5.0, 0.0)
    shaded = []

    def shade(ray, cuts, texture):
        shaded.append(dr.width(ray.o.x))
        return mi.Color3f(light(_film_x(ray)))
    img = indirect_pass.render(shade, _plane_surface, sensor, edge_spp=64, direct=np.full((4, 8, 3), direct))[..., 0]
    assert np.allclose(img, img[0])
    centres = [1, 1, 1, 10, 10, 10.5, 11.5, 12.5]
    if direct:
        assert np.allclose(img[0], centres) and sum(shaded) == 32
        return
    c = indirect_pass.SHARP_PER_AXIS
    cells = 3 + (np.arange(c) + 0.5) / c
    assert np.allclose(img[0], [1, 1, 1, np.asarray(light(mi.Float(cells))).mean(), 10, 10.5, 11.5, 12.5])
    box = 0.3 * 1 + 0.7 * 10
    assert abs(img[0, 3] - box) <= 9 / (2 * c) and abs(img[0, 3] - box) < abs(10 - box)
    assert sum(shaded) == 32 + 2 * 4 * c * c               # pixels 2 and 3 of each row: c x c cells each


@pytest.mark.parametrize("case", ["texture_edge", "fine_texture_under_a_sharp_light"])
def test_a_textures_detail_is_not_taken_for_the_lights(case):
    """The film of the test above over a textured plane (its colour factor f(x) at film x):
    where f steps from 1 to 10 at x = 3.3 under a uniform light, the centres' light bends only
    with the pixels' mean colours (``pixel_textures``), which they already hold: nothing is
    supersampled. Where the light steps so and f is a checker finer than the sub-samples (0.1 /
    1.9 in strips an eighth of a pixel wide), the shaded sub-samples of pixels 2 and 3 take the
    pixel's mean colour (1 here), not f at their points (0.1 at each cell's centre)."""
    sensor = _strip_film()
    if case == "texture_edge":
        light, factor = (lambda x: 1.0 + 0.0 * x), (lambda x: dr.select(x < 3.3, 1.0, 10.0))
    else:
        light = lambda x: dr.select(x < 3.3, 1.0, 10.0)
        factor = lambda x: 0.1 + 1.8 * (dr.floor(x * 8.0) - 2.0 * dr.floor(x * 4.0))   # 0 / 1 per strip
    shaded = []

    def texture_fn(ray):
        f = mi.Color3f(factor(_film_x(ray)))
        return (*_plane_surface(ray), f, f)

    def shade(ray, cuts, texture):
        shaded.append(dr.width(ray.o.x))
        f = mi.Color3f(factor(_film_x(ray))) if texture is None else texture[0]
        return mi.Color3f(light(_film_x(ray))) * f
    img = indirect_pass.render(shade, _plane_surface, sensor, edge_spp=64, texture_fn=texture_fn)[..., 0]
    g = (np.arange(indirect_pass.TEXTURE_PER_AXIS) + 0.5) / indirect_pass.TEXTURE_PER_AXIS
    points = lambda i: np.concatenate([[i + 0.5], i + g])          # the centre and the grid along x
    mean_factor = np.array([np.asarray(factor(mi.Float(np.repeat(points(i), [1] + [len(g)] * len(g)))))
                            .mean() for i in range(8)])             # the pixel mean of pixel_textures
    if case == "texture_edge":
        assert np.allclose(img, mean_factor, rtol=1e-5) and sum(shaded) == 32
        return
    c = indirect_pass.SHARP_PER_AXIS
    cells = 3 + (np.arange(c) + 0.5) / c
    assert sum(shaded) == 32 + 2 * 4 * c * c
    assert np.allclose(img[:, 3], np.asarray(light(mi.Float(cells))).mean() * mean_factor[3], rtol=1e-5)


def test_pixels_where_the_light_is_sharp_get_the_path_tracers_light(monkeypatch):
    """The seminar's sharp (GGX 0.05) triangle standing on the floor: its caustic's edges and
    the light next to the contact line change within a pixel. Where the pixel centres' light
    bends sharply (``indirect_pass.sharp_light_pixels``), the shaded sub-samples bring those
    pixels closer to the path tracer than their centres alone (measured: rel L1 0.028 -> 0.019
    over 64 pixels)."""
    scene = mi.load_dict(plane_and_panel(rough_conductor(0.05, "ggx"), res=32, panel="triangle"))
    ref = path_reference(scene, 3, spp=2048, passes=2)
    on = render(scene, {"type": "sgreflect"}, spp=16)
    monkeypatch.setattr(indirect_pass, "SHARP_LIGHT", 1e30)
    off = render(scene, {"type": "sgreflect"}, spp=16)
    sharp = np.abs(on - off).max(axis=2) > 1e-6
    err_on, err_off = relative_l1(on[sharp], ref[sharp]), relative_l1(off[sharp], ref[sharp])
    print(f"{sharp.sum()} pixels supersampled: rel L1 {err_off:.3f} -> {err_on:.3f}")
    assert sharp.sum() >= 20
    assert err_on < 0.85 * err_off


@contextlib.contextmanager
def _sgreflect_log():
    """The records the 'sgreflect' logger emits inside the block (it does not propagate)."""
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("sgreflect").addHandler(handler)
    try:
        yield records
    finally:
        logging.getLogger("sgreflect").removeHandler(handler)


def test_environment_light_is_direct_only_and_reported():
    d = plane_and_panel(rough_conductor(0.2), res=16)
    d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}}
    with _sgreflect_log() as records:
        with_env = render(d, {"type": "sgreflect", "direct": False}, spp=1)
    assert any("environment light" in r.getMessage() and r.levelno == logging.WARNING for r in records)
    del d["env"]
    without = render(d, {"type": "sgreflect", "direct": False}, spp=1)
    assert np.all(np.isfinite(with_env)) and np.allclose(with_env, without, atol=1e-6)


def test_a_lens_aperture_is_reported_once():
    """A thin-lens sensor's depth of field is not in the one-bounce light (it is rendered through
    the lens centre): said once per sensor, however many renders; a pinhole says nothing."""
    d = plane_and_panel(rough_conductor(0.2), res=8)
    pinhole = mi.load_dict(d)
    d["sensor"] = dict(d["sensor"], type="thinlens", aperture_radius=0.05, focus_distance=4.5)
    lens = mi.load_dict(d)
    integ = mi.load_dict({"type": "sgreflect", "direct": False})
    with _sgreflect_log() as records:
        for _ in range(2):
            img = render(lens, integ, spp=1)
    said = [r for r in records if "aperture" in r.getMessage() and r.levelno == logging.WARNING]
    assert len(said) == 1 and np.isfinite(img).all() and img.sum() > 0
    with _sgreflect_log() as records:
        render(pinhole, {"type": "sgreflect", "direct": False}, spp=1)
    assert not any("aperture" in r.getMessage() for r in records)


def test_non_finite_indirect_light_is_reported_and_set_to_zero():
    """The indirect pass's last guard: a NaN or inf from the model is named in a warning, never
    written into the image (and the finite pixels are left alone)."""
    sensor = mi.load_dict({"type": "perspective", "film": {"type": "hdrfilm", "width": 6, "height": 4,
                                                           "rfilter": {"type": "box"}}})

    def shade(ray, cuts, texture):
        return dr.select(ray.d.x > 0, mi.Color3f(dr.nan, 1.0, dr.inf), mi.Color3f(2.0))

    def surface(ray):
        width = dr.width(ray.d.x)
        return dr.zeros(mi.UInt32, width), dr.zeros(mi.Vector3f, width) + mi.Vector3f(0, 0, 1), ray.o + ray.d
    with _sgreflect_log() as records:
        img = indirect_pass.render(shade, surface, sensor, edge_spp=1)
    bad = (img == 0).all(axis=2)
    assert np.isfinite(img).all() and bad.sum() == 12
    assert np.allclose(img[~bad], 2.0, rtol=1e-5)
    assert any("12 of 24 pixels is not finite" in r.getMessage() and r.levelno == logging.WARNING for r in records)
