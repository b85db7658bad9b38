"""Per-pixel cuts against cuts shared between pixels (``cut_spacing``, the paper's per-vertex cuts).

For each scene the indirect-only image (``direct: false``) is rendered with brute force (every
reflector triangle, ``tree_threshold`` = 1e9) and then through the tree with ``cut_spacing`` 1
(every pixel selects its own cut) and each spacing asked for (cuts selected every k pixels and
merged at the pixels between, ``cut_points.py``). Reported per run: the warm frame time (wall
clock, the fastest of repeated renders, compile time apart: the first render is not counted) and
the process's CPU time for that render (all threads; steadier than wall time on a shared
machine), their ratio to ``cut_spacing=1``, and the error against brute force (relative L1
sum|x - brute| / sum|brute|, energy ratio sum x / sum brute).

Scenes: shipped scene names (``scenes/*.xml``, at --res) and ``band<N>``, the tree benchmark's
glossy band of about N triangles (``tree_scaling.py``).

Run from the repository root:
    .venv/bin/python benchmarks/cut_sharing.py --scenes seminar_triangle_sharp,cornell_glossy,band20000 --res 64
"""
import argparse
import logging
import sys
import time
from pathlib import Path

import mitsuba as mi
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tree_scaling  # noqa: E402  (sets the llvm_ad_rgb variant, registers 'sgreflect')

from mitsuba_sgreflect import compare  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def load(name, res):
    """(scene, properties every run shares)."""
    if name.startswith("band"):
        scene = tree_scaling.build_scene(int(name[4:]), res, 1)
        tris = next(s for s in scene.shapes() if s.id() == "reflector").face_count()
        return scene, {"max_triangles": tris + tree_scaling.FLOOR_TRIANGLES}
    return compare.load_scene(SCENES / f"{name}.xml", {"resx": res, "resy": res}), {}


def render(scene, props):
    """(image, warm wall s, CPU s of that render): the fastest of the renders after the first,
    repeated until one is not 10 % faster than the best before it."""
    integ = mi.load_dict({"type": "sgreflect", "direct": False, **props})
    tree_scaling.timed_render(scene, integ, 1)                    # compiles
    runs = []
    for _ in range(tree_scaling.MAX_WARM_RENDERS - 1):
        cpu = time.process_time()
        img, wall = tree_scaling.timed_render(scene, integ, 1)
        runs.append((img, wall, time.process_time() - cpu))
        if len(runs) > 1 and wall > 0.9 * min(r[1] for r in runs[:-1]):
            break
    return min(runs, key=lambda r: r[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="seminar_triangle_sharp,glossy_ring,cornell_glossy,band20000")
    ap.add_argument("--spacings", default="2,4,8")
    ap.add_argument("--res", type=int, default=64)
    args = ap.parse_args()
    logging.getLogger("sgreflect").setLevel(logging.WARNING)
    print(f"cut sharing: {mi.variant()}, {args.res}x{args.res}, indirect only; seconds\n")
    print("| scene | cut_spacing | frame s | CPU s | frame vs 1 | CPU vs 1 | rel L1 vs brute | energy vs brute |")
    print("|---|---|---|---|---|---|---|---|")
    start = time.perf_counter()
    for name in args.scenes.split(","):
        scene, common = load(name, args.res)
        brute, brute_s, brute_cpu = render(scene, dict(common, tree_threshold=tree_scaling.BRUTE_FORCE))
        print(f"| {name} | brute force | {brute_s:.2f} | {brute_cpu:.2f} | | | | |", flush=True)
        base = None
        for spacing in [1] + [int(s) for s in args.spacings.split(",")]:
            img, wall, cpu = render(scene, dict(common, cut_spacing=spacing))
            base = base or (wall, cpu)
            l1 = np.abs(img - brute).sum() / np.abs(brute).sum()
            print(f"| | {spacing} | {wall:.2f} | {cpu:.2f} | {wall / base[0]:.2f} | {cpu / base[1]:.2f} "
                  f"| {l1:.4f} | {img.sum() / brute.sum():.4f} |", flush=True)
    print(f"\nBenchmark wall time: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
