"""sgreflect's one-bounce light term by term against a Monte Carlo reference split the same way.

The reference traces camera -> receiver x1 -> reflector x2 -> light (Mitsuba's path tracer at
max_depth 3 minus 2, for delta and area lights alike: BSDF sampling at x1, light sampling at x2)
and splits every path's weight by the BSDF components it used: the receiver's sample weight
into its diffuse and glossy parts (each part's f cos / the full pdf), the reflector's light
sample by evaluating only its diffuse or only its glossy lobes (``BSDFContext.type_mask``).
That gives the four terms of ALGORITHM.md §3.4 (reflector_receiver, as sgreflect's ``effects``)
without assuming anything about the scene. sgreflect renders each term with ``effects`` set to
it alone. Directly visible emitters and smooth (delta) lobes are outside both.

    .venv/bin/python benchmarks/error_by_term.py scenes/glossy_ring.xml --res 128 --spp 4096

prints, per term, the reference's share of the indirect light, sgreflect's energy ratio and its
relative L1 error, and the reference's own noise (the rel L1 between two halves of its samples,
divided by 2: what the error of the full reference adds at most), and writes a figure of the
signed error per term to --out.
"""
import argparse
import time
from pathlib import Path

import numpy as np
import mitsuba as mi
import drjit as dr

TERMS = ("diffuse_diffuse", "diffuse_glossy", "glossy_diffuse", "glossy_glossy")
DIFFUSE, GLOSSY = mi.BSDFFlags.DiffuseReflection, mi.BSDFFlags.GlossyReflection


def component_context(mask):
    """A BSDF context that evaluates and samples only the lobes in `mask` (e.g. DIFFUSE)."""
    ctx = mi.BSDFContext()
    ctx.type_mask = mask
    return ctx


def reference_by_term(scene, spp, seed, batch=64):
    """(4, H, W, 3) one-bounce radiance per term (TERMS order), Monte Carlo with `spp` samples."""
    sensor = scene.sensors()[0]
    W, H = sensor.film().size()
    n = W * H
    out = np.zeros((4, H * W, 3))
    passes = max(1, spp // batch)
    for k in range(passes):
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed * 100003 + k, n * batch)
        idx = dr.arange(mi.UInt32, n * batch) // batch
        pixel = mi.Vector2f(mi.Float(idx % W), mi.Float(idx // W))
        ray, weight = sensor.sample_ray(0.0, 0.0, (pixel + sampler.next_2d()) / mi.Vector2f(W, H),
                                        mi.Point2f(0.5))
        si1 = scene.ray_intersect(ray)
        bsdf1 = si1.bsdf(ray)
        bs, _ = bsdf1.sample(mi.BSDFContext(), si1, sampler.next_1d(), sampler.next_2d(), si1.is_valid())
        ok = si1.is_valid() & (bs.pdf > 0) & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        receiver = [bsdf1.eval(component_context(m), si1, bs.wo, ok) / dr.maximum(bs.pdf, 1e-30) for m in (DIFFUSE, GLOSSY)]
        ray2 = si1.spawn_ray(si1.to_world(bs.wo))
        si2 = scene.ray_intersect(ray2, ok)
        ok &= si2.is_valid()
        ds, light = scene.sample_emitter_direction(si2, sampler.next_2d(), True, ok)
        bsdf2 = si2.bsdf(ray2)
        wo2 = si2.to_local(ds.d)
        reflector = [bsdf2.eval(component_context(m), si2, wo2, ok) for m in (DIFFUSE, GLOSSY)]
        pixels = np.asarray(idx.numpy())
        for t, name in enumerate(TERMS):
            src, dst = name.split("_")
            c = weight * receiver[dst == "glossy"] * reflector[src == "glossy"] * light
            c = np.asarray(dr.select(ok, c, 0.0).numpy(), np.float64).reshape(3, -1)
            for ch in range(3):
                out[t, :, ch] += np.bincount(pixels, weights=c[ch], minlength=n)
    return (out / (passes * batch)).reshape(4, H, W, 3)


def sgreflect_by_term(scene, props):
    """(4, H, W, 3) sgreflect's indirect light with each term alone, and the warm time of each (s)."""
    images, times = [], []
    for name in TERMS:
        integrator = mi.load_dict({"type": "sgreflect", **props, "direct": False, "effects": name})
        mi.render(scene, integrator=integrator, spp=1)
        start = time.perf_counter()
        images.append(np.asarray(mi.render(scene, integrator=integrator, spp=1), np.float64)[..., :3])
        times.append(time.perf_counter() - start)
    return np.stack(images), times


def _property(text):
    """'name=value' -> (name, value typed as the integrator's property table declares it)."""
    from mitsuba_sgreflect.integrator import PROPERTIES
    name, _, value = text.partition("=")
    if name not in PROPERTIES:
        raise SystemExit(f"unknown sgreflect property '{name}'; known: {', '.join(PROPERTIES)}")
    typ = PROPERTIES[name][0]
    return name, (value.lower() in ("1", "true") if typ is bool else typ(value))


def _plot(ours, ref, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 4, figsize=(16, 8))
    for t, name in enumerate(TERMS):
        r, o = ref[t].mean(-1), ours[t].mean(-1)
        axes[0, t].imshow(r, cmap="magma", vmin=0, vmax=max(np.percentile(r, 99.5), 1e-9))
        axes[0, t].set_title(f"reference {name}")
        m = max(np.percentile(np.abs(o - r), 99.5), 1e-9)
        im = axes[1, t].imshow(o - r, cmap="RdBu_r", vmin=-m, vmax=m)
        axes[1, t].set_title("sgreflect - reference")
        fig.colorbar(im, ax=axes[1, t], fraction=0.046)
    for a in axes.ravel():
        a.set_xticks([]), a.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--spp", type=int, default=4096, help="reference samples per pixel")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="an sgreflect property (repeatable), e.g. --set cut_error=0")
    ap.add_argument("--out", default="out/error_by_term.png")
    args = ap.parse_args()
    mi.set_variant("llvm_ad_rgb")
    import mitsuba_sgreflect  # noqa: F401  (registers 'sgreflect')
    from mitsuba_sgreflect import compare
    scene = compare.load_scene(args.scene, {'resx': args.res, 'resy': args.res})
    props = dict(_property(text) for text in args.set)
    halves = [reference_by_term(scene, args.spp // 2, seed) for seed in (1, 2)]
    ref = 0.5 * (halves[0] + halves[1])
    ours, times = sgreflect_by_term(scene, props)
    total = ref.sum()
    print(f"{args.scene} {args.res}x{args.res}, reference {args.spp} spp; indirect energy ratio "
          f"{ours.sum() / total:.3f}, rel L1 {np.abs(ours.sum(0) - ref.sum(0)).sum() / total:.4f}")
    print("| term | share of the reference | energy ratio | rel L1 (of the term) | of the whole "
          "| reference noise | warm time [s] |")
    print("|---|---|---|---|---|---|---|")
    for t, name in enumerate(TERMS):
        r = ref[t].sum()
        if r <= 0 and ours[t].sum() <= 0:
            continue
        err = np.abs(ours[t] - ref[t]).sum()
        noise = 0.5 * np.abs(halves[0][t] - halves[1][t]).sum()
        div = max(r, 1e-30)
        print(f"| {name} | {r / total:.3f} | {ours[t].sum() / div:.3f} | {err / div:.3f} | {err / total:.4f} "
              f"| {noise / div:.3f} | {times[t]:.2f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    _plot(ours, ref, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
