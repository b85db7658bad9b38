"""Warm time of ``sgreflect``'s indirect pass alone on one scene, and the size of its cuts.

Renders the scene with ``direct: false`` at 1 spp (the indirect pass shades each pixel once,
plus its silhouette supersampling, ``edge_spp``) ``--repeats`` times: the first render includes
the pre-render analysis and kernel compilation, the later ones are warm. Prints every time, the
fastest warm one, and the receivers' cut size at the pixel centres (elements evaluated per
receiver: tree nodes and triangles; mean, 90th percentile, max). Compare times only within one
sitting: on the 2-core machines here they spread by about 10 % between processes.

Run from the repository root:
    .venv/bin/python benchmarks/indirect_pass_time.py scenes/glossy_ring.xml
    .venv/bin/python benchmarks/indirect_pass_time.py scenes/cornell_glossy.xml -D resx=64 -D resy=64
"""
import argparse

import mitsuba as mi
import numpy as np

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers the 'sgreflect' integrator)
from mitsuba_sgreflect import compare  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--repeats", type=int, default=3, help="renders in all, the first one cold (default: 3)")
    p.add_argument("-D", dest="define", action="append", default=[], metavar="NAME=VALUE",
                   help="XML substitution, e.g. -D resx=64")
    args = p.parse_args()
    if args.repeats < 2:
        p.error("--repeats must be at least 2 (the first render is not warm)")
    scene = compare.load_scene(args.scene, dict(d.split("=", 1) for d in args.define))
    integrator = mi.load_dict({"type": "sgreflect", "direct": False})
    times = [compare.timed_render(scene, integrator, spp=1)[1] for _ in range(args.repeats)]
    cut = integrator.cut_size_image(scene)
    cut = cut[cut > 0]
    w, h = compare.film_size(scene)
    print(f"{args.scene} ({w}x{h}, indirect pass, 1 spp): renders {', '.join(f'{t:.2f}' for t in times)} s; "
          f"warm {min(times[1:]):.2f} s (first {times[0] - min(times[1:]):.2f} s longer)")
    if cut.size:
        print(f"cut per receiver: mean {cut.mean():.1f}, p90 {np.percentile(cut, 90):.0f}, max {cut.max():.0f} elements")


if __name__ == "__main__":
    main()
