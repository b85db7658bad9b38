"""Shared test set-up: the llvm variant, the plugin, small scenes, and reference renders."""
import numpy as np
import mitsuba as mi

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers 'sgreflect')

T = mi.ScalarTransform4f


def sensor(res=32, origin=(0, 3.0, 4.0), target=(0, 0, 0.3), fov=45, near_clip=1e-2):
    return {"type": "perspective", "fov": fov, "near_clip": near_clip,
            "to_world": T().look_at(origin=list(origin), target=list(target), up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": 16}}


def diffuse(r):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": r}}


def rough_conductor(alpha, distribution="beckmann", material="Ag"):
    return {"type": "roughconductor", "alpha": alpha, "distribution": distribution, "material": material}


def plane_and_panel(panel_bsdf, light=None, res=32, floor=None, panel="rectangle"):
    """A floor (y = 0) and an upright panel behind the origin that reflects a light onto it.

    The panel faces +z (toward the camera side); the light sits in front of it, above the floor.
    """
    floor = floor or diffuse([0.6, 0.6, 0.6])
    scene = {
        "type": "scene",
        "sensor": sensor(res),
        "floor": {"type": "rectangle", "bsdf": floor,
                  "to_world": T().rotate([1, 0, 0], -90).scale([3, 3, 1])},
        "light": light or {"type": "point", "position": [0.0, 1.2, 1.6], "intensity": {"type": "rgb", "value": 6.0}},
    }
    if panel == "rectangle":
        scene["panel"] = {"type": "rectangle", "bsdf": panel_bsdf,
                          "to_world": T().translate([0, 0.6, -0.8]).scale([0.9, 0.6, 1])}
    else:   # the seminar's single triangle standing on the floor
        mesh = mi.Mesh("panel", 3, 1)
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float(np.array([-0.8, 0.0, -0.8, 0.8, 0.0, -0.8, 0.0, 1.2, -0.8], np.float32))
        p["faces"] = mi.UInt32(np.array([0, 1, 2], np.uint32))
        p.update()
        mesh.set_bsdf(mi.load_dict(panel_bsdf))
        scene["panel"] = mesh
    return scene


def render(scene_dict_or_scene, integrator, spp, seed=0):
    scene = scene_dict_or_scene if isinstance(scene_dict_or_scene, mi.Scene) else mi.load_dict(scene_dict_or_scene)
    if isinstance(integrator, dict):
        integrator = mi.load_dict(integrator)
    img = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    return np.array(img, dtype=np.float64)


def path_reference(scene, max_depth, spp, passes=4):
    """Mitsuba's path tracer, averaged over seeded passes."""
    integ = mi.load_dict({"type": "path", "max_depth": max_depth})
    return np.mean([render(scene, integ, spp, seed=1000 + k) for k in range(passes)], axis=0)


def indirect_reference(scene, spp, passes=4):
    """One-bounce indirect light: path max_depth=3 minus max_depth=2 (same seeds)."""
    return path_reference(scene, 3, spp, passes) - path_reference(scene, 2, spp, passes)


def relative_l1(img, ref):
    return float(np.abs(img - ref).sum() / np.abs(ref).sum())


def energy_ratio(img, ref):
    return float(img.sum() / ref.sum())
