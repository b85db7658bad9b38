"""Textured reflectances: receivers take their texture's colour at each pixel (averaged over the
pixel), reflector triangles theirs averaged over each triangle (``materials.texture_scale``)."""
import mitsuba as mi
import numpy as np

from conftest import diffuse, energy_ratio, indirect_reference, plane_and_panel, relative_l1, render, rough_conductor
from mitsuba_sgreflect import materials


def checker(c0, c1, cells):
    """Mitsuba's checkerboard with `cells` x `cells` squares over the shape's uv square."""
    return {"type": "checkerboard", "color0": {"type": "rgb", "value": c0}, "color1": {"type": "rgb", "value": c1},
            "to_uv": mi.ScalarTransform4f().scale([cells / 2, cells / 2, 1])}


def test_a_textured_receiver_takes_its_pixels_mean_colour():
    """A Lambertian floor's one-bounce light is linear in its albedo: the floor as a 0.1 / 0.9
    checkerboard gets, per pixel, the light of the same floor at a uniform 0.5 times the pixel's
    mean albedo over 0.5. Mitsuba's albedo AOV at 1024 spp gives that mean (box filter); the
    floor's light comes from a glossy panel (caustic) and a diffuse one (colour bleeding)."""
    floor_t = {"type": "diffuse", "reflectance": checker([0.1] * 3, [0.9] * 3, 8)}
    for panel in (rough_conductor(0.2), diffuse([0.8, 0.5, 0.3])):
        textured = plane_and_panel(panel, res=32, floor=floor_t)
        uniform = plane_and_panel(panel, res=32, floor=diffuse([0.5] * 3))
        ind_t = render(textured, {"type": "sgreflect", "direct": False}, 1)[..., 0]
        ind_u = render(uniform, {"type": "sgreflect", "direct": False}, 1)[..., 0]
        albedo = render(textured, {"type": "aov", "aovs": "a:albedo"}, 1024)[..., 0]
        on_floor = np.abs(render(uniform, {"type": "aov", "aovs": "a:albedo"}, 16)[..., 0] - 0.5) < 1e-4
        lit = on_floor & (ind_u > 1e-3 * ind_u.max())
        err = np.abs(ind_t / np.where(lit, ind_u, 1.0) - albedo / 0.5)[lit]
        straddling = lit & (np.abs(albedo - 0.1) > 0.02) & (np.abs(albedo - 0.9) > 0.02)
        print(f"{lit.sum()} floor pixels ({straddling.sum()} on a square's edge): error of the light's ratio "
              f"median {np.median(err):.2e}, max {err.max():.3f}")
        assert lit.sum() > 400 and straddling.sum() > 50
        assert np.median(err) < 1e-3           # a pixel inside one square: exact
        assert err.max() < 0.15                # across an edge: 65 sub-samples' mean (their colour alone: up to 0.8)


def test_textured_reflectors_and_receivers_match_the_path_tracer(monkeypatch):
    """A checkered rough-metal panel (specular_reflectance) over a checkered floor: the panel's
    caustic on the floor, the floor's light on the panel, each textured as reflector and as
    receiver, against path max_depth 3 minus 2. The same with every texture replaced by its mean
    (the fallback before textures were followed) is checked to be several times worse, so that
    the comparison can tell."""
    panel = {"type": "roughconductor", "alpha": 0.15, "material": "Ag",
             "specular_reflectance": checker([0.9, 0.5, 0.2], [0.2, 0.4, 0.9], 4)}
    floor = {"type": "diffuse", "reflectance": checker([0.8, 0.2, 0.1], [0.1, 0.2, 0.8], 4)}
    scene = plane_and_panel(panel, res=24, floor=floor)
    ref = indirect_reference(scene, 16384, passes=2)
    ours = render(scene, {"type": "sgreflect", "direct": False}, 1)
    monkeypatch.setattr(materials, "_texture_inverse_mean", lambda evaluate: np.zeros(3))
    means = render(scene, {"type": "sgreflect", "direct": False}, 1)
    l1, l1_means = relative_l1(ours, ref), relative_l1(means, ref)
    print(f"rel L1 {l1:.4f} (textures as their means {l1_means:.4f}), energy {energy_ratio(ours, ref):.4f}")
    assert l1 < 0.1 and abs(energy_ratio(ours, ref) - 1.0) < 0.04
    assert l1_means > 2.5 * l1
