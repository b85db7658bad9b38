"""What Mitsuba's sampler does to each method's error at equal spp: why ``compare`` and ``bench``
render with ``multijitter`` (``compare.DEFAULT_SAMPLER``).

For each scene and sampler (``compare.load_scene`` puts the sampler in place of the scene's):
the path tracer (``path`` max_depth 3) at ``--spp`` in one render, its relative MSE (eps 0.01)
against the scene's cached reference (``compare.measured_reference``, 65536 spp by default,
its own noise floor printed beside it); and the relative MSE that the noise of sgreflect's
direct pass adds at that spp (``compare.direct_noise``: two seeds). Warm times in seconds
(compile apart); compare them within one sitting only. Stratified samplers round the spp
(``compare.rendered_spp``), which the table gives.

Run from the repository root:
    .venv/bin/python benchmarks/sampler_noise.py scenes/seminar_triangle_glossy.xml scenes/glossy_ring.xml --spp 1024
"""
import argparse

import mitsuba as mi

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers the 'sgreflect' integrator)
from mitsuba_sgreflect import compare  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--spp", type=int, default=1024)
    ap.add_argument("--samplers", default="independent,multijitter",
                    help=f"comma list of {', '.join(compare.SAMPLERS)}")
    ap.add_argument("--ref-spp", type=int, default=65536)
    ap.add_argument("--cache", default=".cache/references")
    args = ap.parse_args()
    print("| scene | sampler | spp | path md3: time [s], rel MSE | sgreflect's direct pass: time [s], "
          "noise rel MSE | the reference's noise floor |")
    print("|---|---|---|---|---|---|")
    path3 = mi.load_dict({"type": "path", "max_depth": 3})
    for scene_path in args.scenes:
        ref = compare.measured_reference(scene_path, args.ref_spp, args.cache, progress=False)
        for sampler in args.samplers.split(","):
            scene = compare.load_scene(scene_path, None, sampler)
            if not hasattr(scene.integrator(), "properties"):
                raise SystemExit(f"{scene_path}: its integrator is not sgreflect")
            spp = compare.rendered_spp(scene, args.spp)
            compare.timed_render(scene, path3, spp=spp)                  # compile
            img, path_s = compare.timed_render(scene, path3, spp=spp, seed=1)
            direct_s, noise = compare.direct_noise(scene, scene.integrator(), spp, ref.image)
            print(f"| {scene_path} | {sampler} | {spp} | {path_s:.2f}, {compare.relative_mse(img, ref.image):.3e} "
                  f"| {direct_s:.2f}, {noise:.3e} | {ref.noise_rel_mse:.2e} |", flush=True)


if __name__ == "__main__":
    main()
