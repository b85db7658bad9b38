"""Reflector-tree scaling benchmark for ``sgreflect``.

One gold half-cylinder band (roughconductor, GGX alpha 0.15) stands on a diffuse floor, lit by a
point light in front of it, and throws a glossy caustic onto the floor. The band is tessellated as
a regular (u, v) grid of about N triangles, N from 1e2 to 1e5 (1e6 if memory allows), seen from
the same camera every time. For each N the indirect-only image (``direct: false``) is rendered
with the reflector tree (the integrator's defaults) and, up to ``--brute-max`` triangles, with
brute force (``tree_threshold: 10**9``). Both use ``max_triangles`` = the scene's reflector
triangle count, so that the mesh is evaluated as tessellated, not subdivided further.

Reported per N: the first render (pre-render analysis + kernel compilation) and the warm frame
time (the fastest of later renders of the unchanged scene with the same integrator, repeated
until they agree) for tree and brute force, the speed-up, the tree build time and node count,
the mean and max cut size per receiver (pixel centres with a receiver), and the error of the
tree against brute force: relative L1 (sum|tree - brute| / sum|brute|) and energy ratio
(sum tree / sum brute). Then the two targets: the tree at least 5x faster than brute force at
2e4 triangles at the same image quality, and its frame time growing no more than about 3x from
1e3 to 1e5 triangles.

Run from the repository root:
    .venv/bin/python benchmarks/tree_scaling.py            # 1e2 .. 1e5 triangles, 64x64
    .venv/bin/python benchmarks/tree_scaling.py --quick    # 1e2 .. 5e3 triangles, 32x32
    .venv/bin/python benchmarks/tree_scaling.py --sizes 1000,100000,1000000 --csv out/tree.csv
"""
import argparse
import csv
import logging
import math
import sys
import time

import drjit as dr
import mitsuba as mi
import numpy as np
from tqdm import tqdm

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers the 'sgreflect' integrator)

BRUTE_FORCE = 10**9          # tree_threshold above any mesh size: every triangle is evaluated
FLOOR_TRIANGLES = 2          # the floor rectangle, also a (diffuse) reflector
MAX_WARM_RENDERS = 4         # renders after the first, at most, to find the warm frame time
COLUMNS = [  # (key, table header)
    ("n", "N"), ("mesh_tris", "mesh tris"), ("triangles", "reflector tris"),
    ("tree_nodes", "tree nodes"), ("tree_build_s", "tree build s"),
    ("tree_first_s", "tree first s"), ("tree_frame_s", "tree frame s"),
    ("brute_first_s", "brute first s"), ("brute_frame_s", "brute frame s"),
    ("speedup", "speed-up"), ("cut_mean", "mean cut"), ("cut_max", "max cut"),
    ("rel_l1", "rel L1 vs brute"), ("energy_ratio", "energy ratio"),
]


def band_mesh(n_triangles, radius=1.0, height=0.5):
    """The reflector: a half-cylinder band around +y (z <= 0) of about n_triangles, facing the axis.

    A regular grid of nu segments around by nv rows up, with nearly square cells.
    """
    quads = n_triangles / 2
    nu = max(1, round(math.sqrt(quads * math.pi * radius / height)))
    nv = max(1, round(quads / nu))
    phi, y = np.meshgrid(np.linspace(0.0, np.pi, nu + 1), np.linspace(0.0, height, nv + 1), indexing="ij")
    pos = np.stack([radius * np.cos(phi), y, -radius * np.sin(phi)], -1).reshape(-1, 3)
    nrm = np.stack([-np.cos(phi), np.zeros_like(phi), np.sin(phi)], -1).reshape(-1, 3)
    idx = np.arange(pos.shape[0]).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    # Winding chosen so that the geometric normal points inwards, towards the light.
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])

    mesh = mi.Mesh("reflector", len(pos), len(faces), has_vertex_normals=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(pos.ravel().astype(np.float32))
    p["vertex_normals"] = mi.Float(nrm.ravel().astype(np.float32))
    p["faces"] = mi.UInt32(faces.ravel().astype(np.uint32))
    p.update()
    mesh.set_bsdf(mi.load_dict({"type": "roughconductor", "material": "Au",
                                "distribution": "ggx", "alpha": 0.15}))
    return mesh


def build_scene(n_triangles, res, spp):
    """Floor, band reflector, point light and camera (the same view for every N)."""
    return mi.load_dict({
        "type": "scene",
        "camera": {
            "type": "perspective", "fov": 40, "fov_axis": "smaller",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 3.0, 2.0], target=[0, 0, -0.35], up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": spp},
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
        },
        "floor": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(3),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
        },
        "reflector": band_mesh(n_triangles),
        "light": {"type": "point", "position": [0, 1.6, 5.0], "intensity": {"type": "rgb", "value": 80.0}},
    })


def timed_render(scene, integ, spp):
    """(image as numpy, wall-clock seconds), the work finished before the clock stops."""
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integ, spp=spp)
    dr.eval(img)
    arr = np.array(img)
    return arr, time.perf_counter() - t0


def run_integrator(scene, props, spp):
    """Indirect-only renders: (integrator, image, first-render s, warm frame s)."""
    integ = mi.load_dict({"type": "sgreflect", "direct": False, **props})
    _, first_s = timed_render(scene, integ, spp)
    img, frame_s = warm_frame(scene, integ, spp)
    return integ, img, first_s, frame_s


def warm_frame(scene, integ, spp):
    """(image, seconds): the fastest of repeated renders, stopped once one is not >10% faster.

    A render after the first can still compile: the JIT meets a few variants of the same kernel
    (e.g. for the edge supersampling pass), so the second render alone is not always warm.
    """
    img, best = timed_render(scene, integ, spp)
    for _ in range(MAX_WARM_RENDERS - 1):
        img, seconds = timed_render(scene, integ, spp)
        settled = seconds > 0.9 * best
        best = min(best, seconds)
        if settled:
            break
    return img, best


def cut_sizes(integ, scene):
    """(mean, max) cut size over the pixels with a receiver, or (None, None) without the tree."""
    if not hasattr(integ, "cut_size_image"):
        return None, None
    cuts = np.asarray(integ.cut_size_image(scene))
    cuts = cuts[cuts > 0]
    return (float(cuts.mean()), int(cuts.max())) if cuts.size else (None, None)


def measure(n, args):
    """One table row for a reflector of about n triangles."""
    scene = build_scene(n, args.res, args.spp)
    mesh_tris = next(s for s in scene.shapes() if s.id() == "reflector").face_count()
    common = {"max_triangles": mesh_tris + FLOOR_TRIANGLES}
    tree_props = dict(common)
    for name in ("cut_error", "max_cut"):          # unset: the integrator's defaults
        if getattr(args, name) is not None:
            tree_props[name] = getattr(args, name)
    integ, tree_img, tree_first_s, tree_frame_s = run_integrator(scene, tree_props, args.spp)
    stats = integ.data.stats
    cut_mean, cut_max = cut_sizes(integ, scene)
    row = dict(n=n, mesh_tris=mesh_tris, triangles=stats.get("triangles"), tree_nodes=stats.get("tree_nodes"),
               tree_build_s=stats.get("tree_build_s"), tree_first_s=tree_first_s, tree_frame_s=tree_frame_s,
               cut_mean=cut_mean, cut_max=cut_max)
    if n <= args.brute_max:
        _, brute_img, brute_first_s, brute_frame_s = run_integrator(
            scene, dict(common, tree_threshold=BRUTE_FORCE), args.spp)
        total = np.abs(brute_img).sum()
        row.update(brute_first_s=brute_first_s, brute_frame_s=brute_frame_s,
                   speedup=brute_frame_s / tree_frame_s,
                   rel_l1=float(np.abs(tree_img - brute_img).sum() / total),
                   energy_ratio=float(tree_img.sum() / brute_img.sum()))
    return row


def fmt(value):
    if value is None:
        return "n/a"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def markdown_table(rows):
    lines = ["| " + " | ".join(h for _, h in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k, _ in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)


def write_csv(rows, path):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([k for k, _ in COLUMNS])
        w.writerows([["" if r.get(k) is None else r.get(k) for k, _ in COLUMNS] for r in rows])


def nearest(rows, target, key):
    """The row whose N is nearest target (on a log scale) among those with a value for key."""
    rows = [r for r in rows if r.get(key) is not None]
    return min(rows, key=lambda r: abs(math.log(r["n"] / target)), default=None)


def target_checks(rows):
    """The issue's two targets, as sentences with the measured numbers."""
    out = []
    r = nearest(rows, 2e4, "speedup")
    if r is None:
        out.append("Speed-up target (>= 5x at 2e4 triangles): n/a (brute force was not run).")
    else:
        verdict = "met" if r["speedup"] >= 5 else "NOT met"
        out.append(f"Speed-up target (>= 5x at 2e4 triangles): at N={r['n']} the tree frame takes "
                   f"{r['tree_frame_s']:.3g} s against {r['brute_frame_s']:.3g} s brute force, "
                   f"{r['speedup']:.2f}x, with rel L1 {r['rel_l1']:.3g} and energy ratio "
                   f"{r['energy_ratio']:.4f} -> {verdict}.")
    lo, hi = nearest(rows, 1e3, "tree_frame_s"), nearest(rows, 1e5, "tree_frame_s")
    if lo is None or lo is hi:
        out.append("Growth target (tree frame time <= ~3x from 1e3 to 1e5 triangles): n/a (needs two sizes).")
    else:
        growth = hi["tree_frame_s"] / lo["tree_frame_s"]
        verdict = "met" if growth <= 3 else "NOT met"
        out.append(f"Growth target (tree frame time <= ~3x from 1e3 to 1e5 triangles): from N={lo['n']} "
                   f"({lo['tree_frame_s']:.3g} s) to N={hi['n']} ({hi['tree_frame_s']:.3g} s) the tree "
                   f"frame time grows {growth:.2f}x -> {verdict}.")
    return out


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="100,1000,5000,20000,100000",
                    help="comma-separated reflector triangle counts (1000000 works if memory allows)")
    ap.add_argument("--res", type=int, default=64, help="image width = height in pixels")
    ap.add_argument("--spp", type=int, default=4,
                    help="samples per pixel of the direct pass (the indirect-only renders shade pixel "
                         "centres and supersample edges)")
    ap.add_argument("--brute-max", type=int, default=20000, help="largest N rendered with brute force")
    ap.add_argument("--quick", action="store_true", help="sizes 100,1000,5000 at 32x32")
    ap.add_argument("--csv", metavar="PATH", help="also write the table as CSV")
    ap.add_argument("--cut-error", type=float, help="integrator cut_error (default: the integrator's)")
    ap.add_argument("--max-cut", type=int, help="integrator max_cut (default: the integrator's)")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.res = "100,1000,5000", 32
    args.sizes = [int(s) for s in args.sizes.split(",")]
    return args


def main():
    args = parse_args()
    logging.getLogger("sgreflect").setLevel(logging.WARNING)   # no per-render INFO lines
    start = time.perf_counter()
    rows = []
    for n in tqdm(args.sizes, desc="sizes", file=sys.stderr):
        rows.append(measure(n, args))
    print(f"sgreflect tree scaling: {mi.variant()}, {args.res}x{args.res}, indirect only, "
          f"brute force up to N={args.brute_max}; times are wall-clock seconds\n")
    print(markdown_table(rows))
    print()
    print("\n".join(target_checks(rows)))
    print(f"\nBenchmark wall time: {time.perf_counter() - start:.1f} s")
    if args.csv:
        write_csv(rows, args.csv)


if __name__ == "__main__":
    main()
