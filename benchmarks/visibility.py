"""Visibility benchmark for ``sgreflect``: what each visibility mode costs and buys.

For each shipped scene the indirect-only image (``direct: false``) is rendered with

- ``light_visibility`` none / vsm (``vsm_resolution`` 128 .. 1024) / raytrace, receivers traced;
- ``receiver_visibility`` none / ism (``vpl_count`` 25 .. 400 at ``ism_resolution`` 64, and
  ``ism_resolution`` 16 .. 128 at 200 VPLs) / raytrace, light traced;

and compared with the exact-visibility image (both ``raytrace``: the same model, so the
difference is the visibility's own error) and with Mitsuba's path tracer (indirect part =
``path`` max_depth 3 minus max_depth 2, cached in ``--cache``). Reported per run: the pre-render
time (the whole analysis) with the light-visibility and ISM parts apart, the warm frame time
(compile time apart: the first render is not counted), and relative L1 and energy ratio of the
indirect part against both references. A scene in which probe rays find nothing to block gets no
maps (the table says "skipped"), which is itself a result: the mode then costs nothing.

Run from the repository root:
    .venv/bin/python benchmarks/visibility.py                 # every scene, 64 x 64
    .venv/bin/python benchmarks/visibility.py --quick         # two scenes, 32 x 32, short sweeps
    .venv/bin/python benchmarks/visibility.py --scenes glossy_ring_blocked --csv out/vis.csv
"""
import argparse
import csv
import logging
import sys
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
from tqdm import tqdm

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers the 'sgreflect' integrator)
from mitsuba_sgreflect import compare  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"
FULL = dict(res=64, ref_spp=16384, vsm=(128, 256, 512, 1024), vpls=(25, 50, 100, 200, 400),
            ism=(16, 32, 64, 128), scenes=None)
QUICK = dict(res=32, ref_spp=2048, vsm=(256, 512), vpls=(50, 200), ism=(32, 64),
             scenes=("glossy_ring_blocked", "cornell_glossy"))
COLUMNS = ["scene", "light_visibility", "receiver_visibility", "vsm_resolution", "vpl_count",
           "ism_resolution", "used", "prepare_s", "light_s", "ism_s", "frame_s", "l1_vs_exact",
           "energy_vs_exact", "l1_vs_path", "energy_vs_path"]


def runs(cfg):
    """The property sets to measure: one knob at a time, the other visibility traced."""
    out = [{"light_visibility": "raytrace", "receiver_visibility": "raytrace"}]
    out += [{"light_visibility": "none", "receiver_visibility": "raytrace"}]
    out += [{"light_visibility": "vsm", "receiver_visibility": "raytrace", "vsm_resolution": r} for r in cfg["vsm"]]
    out += [{"light_visibility": "raytrace", "receiver_visibility": "none"}]
    out += [{"light_visibility": "raytrace", "receiver_visibility": "ism", "vpl_count": v} for v in cfg["vpls"]]
    out += [{"light_visibility": "raytrace", "receiver_visibility": "ism", "ism_resolution": r}
            for r in cfg["ism"] if r != 64]
    return out


def measure(scene, props):
    """(indirect image, prepare s, warm frame s, stats, the receiver mode the kernel used)."""
    integ = mi.load_dict({"type": "sgreflect", "direct": False, **props})
    t0 = time.perf_counter()
    integ.prepare(scene)
    prepare_s = time.perf_counter() - t0
    compare.timed_render(scene, integ, spp=1)                  # compiles (if this kernel is new)
    img, frame_s = compare.timed_render(scene, integ, spp=1)
    _, again = compare.timed_render(scene, integ, spp=1)
    return img, prepare_s, min(frame_s, again), integ.data.stats, integ.data.receiver_visibility


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="two scenes, 32 x 32, short sweeps")
    ap.add_argument("--scenes", help="comma-separated scene names (default: every shipped scene)")
    ap.add_argument("--res", type=int, help="image size (default 64, quick 32)")
    ap.add_argument("--cache", default=".cache/references", help="path-tracer reference cache")
    ap.add_argument("--csv", type=Path, help="write every run here")
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    if args.res:
        cfg["res"] = args.res
    names = args.scenes.split(",") if args.scenes else cfg["scenes"] or sorted(p.stem for p in SCENES.glob("*.xml"))
    logging.basicConfig(level=logging.WARNING)
    params = {"resx": cfg["res"], "resy": cfg["res"]}
    rows = []
    for name in names:
        path = SCENES / f"{name}.xml"
        scene = compare.load_scene(path, params)
        ref = compare.reference(path, cfg["ref_spp"], 3, args.cache, params).image.astype(np.float64) - \
            compare.reference(path, cfg["ref_spp"], 2, args.cache, params).image.astype(np.float64)
        exact = None
        for props in tqdm(runs(cfg), desc=name, unit="run"):
            img, prepare_s, frame_s, stats, used = measure(scene, props)
            img = img.astype(np.float64)
            exact = img if exact is None else exact
            rows.append(dict({"scene": name, "vsm_resolution": "", "vpl_count": "", "ism_resolution": ""}, **props,
                             used=used, prepare_s=prepare_s, light_s=stats["light_s"], ism_s=stats["ism_s"],
                             frame_s=frame_s, l1_vs_exact=compare.relative_l1(img, exact),
                             energy_vs_exact=compare.energy_ratio(img, exact),
                             l1_vs_path=compare.relative_l1(img, ref), energy_vs_path=compare.energy_ratio(img, ref)))
            dr.flush_malloc_cache()
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
    print(table(rows, cfg))


def table(rows, cfg):
    """Markdown table of every run."""
    head = ("| scene | light | receiver | knob | kernel mode | prepare s (light / ism) | frame s | "
            "rel L1 vs exact | energy vs exact | rel L1 vs path | energy vs path |")
    lines = [f"{cfg['res']}x{cfg['res']}, indirect only, llvm_ad_rgb; path reference {cfg['ref_spp']} spp", "",
             head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        knob = ", ".join(f"{k}={r[k]}" for k in ("vsm_resolution", "vpl_count", "ism_resolution") if r[k] != "")
        mode = r["used"] if r["used"] == r["receiver_visibility"] else f"{r['used']} (skipped: nothing blocks)"
        lines.append(f"| {r['scene']} | {r['light_visibility']} | {r['receiver_visibility']} | {knob or '-'} | "
                     f"{mode} | {r['prepare_s']:.2f} ({r['light_s']:.2f} / {r['ism_s']:.2f}) | {r['frame_s']:.2f} | "
                     f"{r['l1_vs_exact']:.4f} | {r['energy_vs_exact']:.3f} | {r['l1_vs_path']:.3f} | "
                     f"{r['energy_vs_path']:.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
