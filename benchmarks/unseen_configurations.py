"""sgreflect's indirect light on configurations that are not among the shipped scenes.

Each case is a small scene built here (materials, shapes and lights the shipped scenes do not
use, and a glossy floor lit at grazing incidence swept over its roughness), rendered indirect
only (``direct: false``) and compared with Mitsuba's path tracer at ``max_depth`` 3 minus 2 over
the whole image: the energy ratio and the relative L1 error, and the reference's own noise (the
relative L1 between its two halves, divided by 2). The "grazing floor" rows also give the two
numbers over the wall alone, whose indirect light is the floor's glossy -> diffuse term only.

Run from the repository root:
    .venv/bin/python benchmarks/unseen_configurations.py --res 24 --spp 1024 [--cases sphere "GGX 0.25"]
"""
import argparse
import logging
import time

import numpy as np
import mitsuba as mi

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers 'sgreflect')
from mitsuba_sgreflect import compare, indirect_pass  # noqa: E402

T = mi.ScalarTransform4f
LIGHT = {"type": "point", "position": [0.0, 1.2, 1.6], "intensity": {"type": "rgb", "value": 6.0}}
SPOT = {"type": "spot", "cutoff_angle": 35, "intensity": {"type": "rgb", "value": 8.0},
        "to_world": T().look_at(origin=[0.5, 2.0, 1.5], target=[0, 0, -0.3], up=[0, 1, 0])}
AREA = {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 4.0}},
        "to_world": T().translate([0, 1.8, 0.8]).rotate([1, 0, 0], 90).scale(0.3)}
PANEL = T().translate([0, 0.6, -0.8]).scale([0.9, 0.6, 1])


def rgb(v):
    return {"type": "rgb", "value": v}


def diffuse(v):
    return {"type": "diffuse", "reflectance": rgb(v)}


def metal(alpha, distribution="beckmann", material="Ag"):
    return {"type": "roughconductor", "alpha": alpha, "distribution": distribution, "material": material}


def sensor(res, origin=(0, 3.0, 4.0), target=(0, 0, 0.3)):
    return {"type": "perspective", "fov": 45, "to_world": T().look_at(origin=list(origin), target=list(target), up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 1}}


def floor_and(res, shape, floor=None, light=None):
    """A 6 x 6 floor (y = 0, diffuse unless given), `shape` behind the origin, a light in front."""
    return {"type": "scene", "sensor": sensor(res),
            "floor": {"type": "rectangle", "bsdf": floor or diffuse([0.6, 0.6, 0.6]),
                      "to_world": T().rotate([1, 0, 0], -90).scale([3, 3, 1])},
            "reflector": shape, "light": light or LIGHT}


def panel(bsdf):
    return {"type": "rectangle", "bsdf": bsdf, "to_world": PANEL}


def grazing_floor(res, alpha):
    """A GGX aluminium floor lit at 73 degrees from its normal before a diffuse wall (the wall's
    indirect light is the floor's glossy -> diffuse term alone)."""
    return {"type": "scene", "sensor": sensor(res, origin=(0, 1.2, 3.0), target=(0, 0, 0)),
            "floor": {"type": "rectangle", "bsdf": metal(alpha, "ggx", "Al"),
                      "to_world": T().rotate([1, 0, 0], -90).scale([3, 3, 1])},
            "wall": {"type": "rectangle", "bsdf": diffuse([0.7, 0.7, 0.7]),
                     "to_world": T().translate([0, 1, -1.2]).scale([1.5, 1, 1])},
            "light": {"type": "directional", "direction": [0, -0.3, -1], "irradiance": rgb(1.0)}}


CASES = {
    "principled metallic, roughness 0.3": lambda r: floor_and(r, panel(
        {"type": "principled", "base_color": rgb([0.9, 0.6, 0.3]), "metallic": 1.0, "roughness": 0.3})),
    "principled dielectric, roughness 0.5": lambda r: floor_and(r, panel(
        {"type": "principled", "base_color": rgb([0.2, 0.5, 0.8]), "metallic": 0.0, "roughness": 0.5})),
    "roughplastic GGX 0.1": lambda r: floor_and(r, panel(
        {"type": "roughplastic", "alpha": 0.1, "distribution": "ggx", "diffuse_reflectance": rgb([0.6, 0.2, 0.2])})),
    "blendbsdf diffuse + Beckmann 0.2": lambda r: floor_and(r, panel(
        {"type": "blendbsdf", "weight": 0.5, "bsdf_0": diffuse([0.5, 0.5, 0.5]), "bsdf_1": metal(0.2)})),
    "twosided GGX 0.3 copper, spot light": lambda r: floor_and(r, panel(
        {"type": "twosided", "bsdf": metal(0.3, "ggx", "Cu")}), light=SPOT),
    "smooth gold conductor, area light": lambda r: floor_and(r, panel({"type": "conductor", "material": "Au"}),
                                                             light=AREA),
    "Beckmann 0.15 floor, diffuse panel": lambda r: floor_and(r, panel(diffuse([0.7, 0.7, 0.7])), floor=metal(0.15)),
    "GGX 0.2 floor, GGX 0.25 gold panel": lambda r: floor_and(r, panel(metal(0.25, "ggx", "Au")),
                                                              floor=metal(0.2, "ggx", "Al")),
    "GGX 0.2 silver sphere": lambda r: floor_and(r, {"type": "sphere", "bsdf": metal(0.2, "ggx"),
                                                     "to_world": T().translate([0, 0.4, -0.4]).scale(0.4)}),
    "Beckmann 0.15 cylinder": lambda r: floor_and(r, {"type": "cylinder", "bsdf": metal(0.15),
                                                      "to_world": T().translate([0, 0, -0.6]).rotate([1, 0, 0], -90)
                                                      .scale([0.4, 0.4, 0.8])}),
}

def checker(c0, c1, cells):
    """Mitsuba's checkerboard with `cells` x `cells` squares over the shape's uv square."""
    return {"type": "checkerboard", "color0": rgb(c0), "color1": rgb(c1), "to_uv": T().scale([cells / 2, cells / 2, 1])}


def instanced(res):
    """A GGX 0.2 silver panel and a GGX 0.1 gold ball as a shapegroup, placed by an instance
    that turns, shifts and mirrors them."""
    d = floor_and(res, None)
    del d["reflector"]
    d["group"] = {"type": "shapegroup", "panel": panel(metal(0.2, "ggx")),
                  "ball": {"type": "sphere", "bsdf": metal(0.1, "ggx", "Au"),
                           "to_world": T().translate([0.5, 0.3, 0.2]).scale(0.25)}}
    d["placed"] = {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
                   "to_world": T().translate([0.1, 0.0, 0.05]).rotate([0, 1, 0], 20).scale([-1, 1, 1])}
    return d


CASES["checkered floor, checkered Beckmann 0.15 silver panel"] = lambda r: floor_and(r, panel(
    dict(metal(0.15), specular_reflectance=checker([0.9, 0.5, 0.2], [0.2, 0.4, 0.9], 4))),
    floor={"type": "diffuse", "reflectance": checker([0.8, 0.2, 0.1], [0.1, 0.2, 0.8], 4)})
CASES["instance: a turned, mirrored panel and ball"] = instanced
CASES["22-degree spot, its cone inside a floor triangle"] = lambda r: floor_and(r, panel(metal(0.2)), light={
    "type": "spot", "cutoff_angle": 22, "beam_width": 20, "intensity": rgb(8.0),
    "to_world": T().look_at(origin=[0.5, 2.0, 1.5], target=[0, 0.3, -0.5], up=[0, 1, 0])})


def two_balls(res, alpha):
    """A GGX silver ball 0.2 above a diffuse ball, lit from behind: seen from the front, the light
    they exchange sits at their rims, where the metal ball is seen and lit at grazing angles."""
    return {"type": "scene", "sensor": sensor(res, origin=(0, 3.0, 4.0), target=(0, -0.3, 0)) | {"fov": 14},
            "ball": {"type": "sphere", "radius": 0.3, "bsdf": metal(alpha, "ggx")},
            "under": {"type": "sphere", "center": [0, -1, 0], "radius": 0.5, "bsdf": diffuse([0.5, 0.5, 0.5])},
            "light": {"type": "point", "position": [0, 3, -3], "intensity": rgb(10.0)}}


for _alpha in (0.2, 0.5):
    CASES[f"GGX {_alpha} ball over a diffuse ball, lit from behind"] = lambda r, a=_alpha: two_balls(r, a)
GRAZING_ALPHAS = (0.1, 0.25, 0.5)


def indirect_reference(scene, spp, seed=1000):
    """(md3 - md2 averaged over two halves, the halves' rel L1 / 2) with Mitsuba's path tracer."""
    halves = []
    for h in range(2):
        counts = [min(256, spp // 2)] * max(1, spp // 2 // 256)
        md3, _ = compare.render_passes(scene, mi.load_dict({"type": "path", "max_depth": 3}), counts, seed + 100 * h)
        md2, _ = compare.render_passes(scene, mi.load_dict({"type": "path", "max_depth": 2}), counts, seed + 100 * h)
        halves.append(md3.astype(np.float64) - md2)
    return 0.5 * (halves[0] + halves[1]), 0.5 * compare.relative_l1(halves[0], halves[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--res", type=int, default=24)
    ap.add_argument("--spp", type=int, default=1024, help="reference samples per pixel (md3 and md2 each)")
    ap.add_argument("--cases", nargs="+", metavar="TEXT", help="only the cases whose name contains one of these")
    args = ap.parse_args()
    logging.getLogger("sgreflect").setLevel(logging.WARNING)
    print(f"indirect light against path md3 - md2 at {args.spp} spp, {args.res}x{args.res}\n")
    print("| case | energy | rel L1 | reference noise (rel L1) | wall energy | wall rel L1 |")
    print("|---|---|---|---|---|---|")
    start = time.perf_counter()
    runs = [(name, build(args.res), None) for name, build in CASES.items()]
    runs += [(f"grazing floor, GGX {a}", grazing_floor(args.res, a), "wall") for a in GRAZING_ALPHAS]
    runs = [run for run in runs if not args.cases or any(text in run[0] for text in args.cases)]
    for name, scene_dict, part in runs:
        scene = mi.load_dict(scene_dict)
        ours, _ = compare.timed_render(scene, mi.load_dict({"type": "sgreflect", "direct": False}), spp=1)
        ours = ours.astype(np.float64)
        ref, noise = indirect_reference(scene, args.spp)
        assert np.all(np.isfinite(ours)) and ours.min() >= 0, f"{name}: non-finite or negative pixels"
        row = f"| {name} | {compare.energy_ratio(ours, ref):.3f} | {compare.relative_l1(ours, ref):.3f} | {noise:.3f} |"
        if part:
            m = indirect_pass.shape_mask(scene, part)
            row += f" {compare.energy_ratio(ours[m], ref[m]):.3f} | {compare.relative_l1(ours[m], ref[m]):.3f} |"
        else:
            row += " | |"
        print(row, flush=True)
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
