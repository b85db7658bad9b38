"""Do the cut's knobs mean what they say? ``cut_error`` and ``max_cut`` swept against brute force.

For each scene the indirect-only image (``direct: false``, ``edge_spp`` 1) is rendered with brute
force (every reflector triangle, ``tree_threshold`` = 1e9) and through the tree with the defaults,
then with one knob changed at a time: ``cut_error`` lowered (0.05 -> 0.0005, where ``max_cut``
binds on the scenes with many triangles) and ``max_cut`` raised (30 -> 1000, at ``cut_error``
0.002). Lowering ``cut_error`` or raising ``max_cut`` must never make the image worse against
brute force (relative L1 sum|x - brute| / sum|brute|); the last column flags a row that is worse
than the one before it by more than 5 %. Times as in ``cut_sharing.py`` (warm, compile apart).

Run from the repository root:
    .venv/bin/python benchmarks/cut_knobs.py --scenes cornell_glossy,band20000 --res 32
"""
import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cut_sharing  # noqa: E402  (sets the llvm_ad_rgb variant, registers 'sgreflect')
import tree_scaling  # noqa: E402

SWEEPS = [("cut_error", [0.05, 0.01, 0.002, 0.0005], {}),
          ("max_cut", [30, 100, 300, 1000], {"cut_error": 0.002})]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="cornell_glossy,glossy_ring,band20000")
    ap.add_argument("--res", type=int, default=32)
    args = ap.parse_args()
    logging.getLogger("sgreflect").setLevel(logging.WARNING)
    print(f"cut knobs: {args.res}x{args.res}, indirect only, edge_spp 1; seconds\n")
    print("| scene | knob | value | frame s | CPU s | rel L1 vs brute | energy vs brute | worse than the row before |")
    print("|---|---|---|---|---|---|---|---|")
    start = time.perf_counter()
    for name in args.scenes.split(","):
        scene, common = cut_sharing.load(name, args.res)
        common["edge_spp"] = 1
        brute, brute_s, brute_cpu = cut_sharing.render(scene, dict(common, tree_threshold=tree_scaling.BRUTE_FORCE))
        print(f"| {name} | brute force | | {brute_s:.2f} | {brute_cpu:.2f} | | | |", flush=True)
        for knob, values, fixed in SWEEPS:
            before = None
            for value in values:
                img, wall, cpu = cut_sharing.render(scene, dict(common, **fixed, **{knob: value}))
                l1 = np.abs(img - brute).sum() / np.abs(brute).sum()
                worse = "**yes**" if before is not None and l1 > 1.05 * before + 1e-4 else ""
                label = knob + "".join(f" ({k} {v})" for k, v in fixed.items())
                print(f"| | {label} | {value} | {wall:.2f} | {cpu:.2f} | {l1:.4f} | {img.sum() / brute.sum():.4f} "
                      f"| {worse} |", flush=True)
                before = l1
    print(f"\nBenchmark wall time: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
