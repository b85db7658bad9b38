"""The indirect part's error of ``sgreflect`` against the path tracer's reference, per variant.

For each variant the scene is rendered with ``sgreflect`` at 1 spp, whole and as its direct pass
alone (``compare.direct_pass``); their difference is sgreflect's indirect part exactly (the
direct pass is the same seeded Monte Carlo in both), rendered as in a normal render (the
cut's threshold counts the direct light). It is compared with the reference's indirect part
(``path`` max_depth 3 minus 2, ``compare.reference``, cached in ``.cache/references``): its rel L1
and energy ratio, and the rel MSE (eps 0.01) of the reference's own direct part plus sgreflect's
indirect part, i.e. the full-image error that sgreflect's indirect pass leaves with a noise-free
direct pass. Also prints the reflector triangles and the warm time of the whole render at 1 spp
(fastest of 2 after the first; compare times within one sitting only). With ``--worst K``
also where that rel MSE sits: the share of it in the worst 1 % of pixels, and the K worst
pixels (row, column, the reference's indirect light and sgreflect's, channel means).

A variant is a comma list of NAME=VALUE: integrator properties (``cut_error=0.05``), or
upper-case constants of ``mitsuba_sgreflect.scene_data`` (``SHADOW_SPLIT_LEVELS_HARD=3``) or
``mitsuba_sgreflect.indirect_pass`` (``SHARP_LIGHT=1e30``), set for that variant only;
``defaults`` is the integrator as it is.

Run from the repository root:
    .venv/bin/python benchmarks/indirect_error.py scenes/glossy_ring.xml defaults PARTLY_LIT=2 SHADOW_SPLIT_LEVELS_HARD=3
"""
import argparse

import mitsuba as mi
import numpy as np

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers the 'sgreflect' integrator)
from mitsuba_sgreflect import compare, indirect_pass, scene_data  # noqa: E402

CONSTANTS = (scene_data, indirect_pass)    # the modules whose upper-case constants a variant may set


def parse_variant(text):
    """'a=1,B=2.5' -> (integrator properties, {name: (module, value)} of CONSTANTS' constants)."""
    props, consts = {}, {}
    for item in filter(None, text.split(",")):
        if item == "defaults":
            continue
        name, value = item.split("=", 1)
        value = {"true": True, "false": False}.get(value, value)
        if isinstance(value, str):
            try:
                value = int(value)
            except ValueError:
                try:
                    value = float(value)
                except ValueError:
                    pass
        if name.isupper():
            module = next((m for m in CONSTANTS if hasattr(m, name)), None)
            if module is None:
                raise SystemExit(f"neither scene_data nor indirect_pass has a constant {name}")
            consts[name] = (module, value)
        else:
            props[name] = value
    return props, consts


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("variants", nargs="+")
    p.add_argument("--ref-spp", type=int, default=65536)
    p.add_argument("--cache", default=".cache/references")
    p.add_argument("--worst", type=int, default=0, metavar="K", help="print the K pixels with the largest rel MSE")
    args = p.parse_args()
    full = np.asarray(compare.reference(args.scene, args.ref_spp, 3, args.cache).image, np.float64)
    direct = np.asarray(compare.reference(args.scene, args.ref_spp, 2, args.cache).image, np.float64)
    truth = full - direct
    for text in args.variants:
        props, consts = parse_variant(text)
        saved = {name: (module, getattr(module, name)) for name, (module, _) in consts.items()}
        for name, (module, value) in consts.items():
            setattr(module, name, value)
        try:
            scene = compare.load_scene(args.scene, {})
            whole = mi.load_dict({"type": "sgreflect", **props})
            renders = [compare.timed_render(scene, whole, spp=1) for _ in range(3)]
            ours = renders[-1][0] - compare.direct_pass(scene, whole.properties(), 1)
            triangles = whole.data.stats["triangles"]
        finally:
            for name, (module, value) in saved.items():
                setattr(module, name, value)
        rel_mse = compare.relative_mse(direct + ours, full)
        print(f"{text:48s} triangles {triangles:6d}  warm {min(t for _, t in renders[1:]):6.2f} s  "
              f"indirect rel L1 {compare.relative_l1(ours, truth):.4f}  energy {ours.sum() / truth.sum():.4f}  "
              f"rel MSE (reference direct + ours) {rel_mse:.3e}", flush=True)
        if args.worst:
            print_worst(direct + ours, full, ours, truth, args.worst)


def print_worst(img, ref, ours, truth, k):
    """Where the rel MSE of img against ref sits: the worst 1 % of pixels' share, the k worst."""
    per_pixel = compare.relative_squared_error(img[..., :3], ref[..., :3]).mean(axis=-1)
    order = np.argsort(per_pixel, axis=None)[::-1]
    top = order[:max(1, per_pixel.size // 100)]
    print(f"    the worst 1 % of pixels hold {per_pixel.flat[top].sum() / per_pixel.sum():.1%} of the rel MSE")
    for i in order[:k]:
        row, col = np.unravel_index(i, per_pixel.shape)
        print(f"    pixel ({row}, {col}): reference indirect {truth[row, col, :3].mean():.4f}, "
              f"sgreflect {ours[row, col, :3].mean():.4f}", flush=True)


if __name__ == "__main__":
    main()
