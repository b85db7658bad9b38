"""Command line: ``sgreflect render | compare | demo | bench`` (also ``python -m mitsuba_sgreflect``).

  sgreflect render SCENE.xml -o out.exr [--spp N] [--variant V] [-D name=value ...]
  sgreflect compare SCENE.xml [--ref-spp N] [--sampler S] [--out DIR] [--cache DIR] [--variant V] [-D ...]
  sgreflect demo [--quick] [--sampler S] [--out DIR] [--cache DIR] [--variant V]
  sgreflect bench [--quick] [--scenes NAME ...] [--ref-spp N] [--sampler S] [--knobs [KNOB ...]]
                  [--out DIR] [--cache DIR] [--variant V] [--no-balance]

``-D name=value`` are XML substitutions (``<default name=...>``), e.g. ``-D resx=64``. The
variant is the one importing the package chose (cuda_ad_rgb if it works, else llvm_ad_rgb)
unless ``--variant`` names another; ``sgreflect`` is registered again for it. ``--sampler``
(compare, demo, bench): the Mitsuba sampler that replaces the scene's for sgreflect and the path
tracer (``compare.load_scene``), ``multijitter`` unless named; ``scene`` keeps the scene's own.
"""
import argparse
import sys
from pathlib import Path

SCENES = Path(__file__).resolve().parent.parent / "scenes"
DEMO_SCENE = SCENES / "seminar_triangle_sharp.xml"
# The sharpest point-light caustic (roughconductor alpha 0.05): what path tracing is worst at.
# (resolution, reference spp): full demo about a minute on 2 CPU cores, --quick seconds.
DEMO_SETTINGS = {False: (128, 16384), True: (64, 4096)}


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _defines(pairs):
    out = {}
    for p in pairs or []:
        name, sep, value = p.partition("=")
        if not sep or not name:
            raise CliError(f"-D expects name=value, got '{p}'")
        out[name] = value
    return out


def _positive_int(text):
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    return value


def _scene_file(path):
    path = Path(path)
    if not path.is_file():
        raise CliError(f"scene file not found: {path}")
    return path


def _set_variant(variant):
    """Switch Mitsuba to ``variant`` (None: keep the package's choice) and return mitsuba."""
    import mitsuba as mi
    import mitsuba_sgreflect  # noqa: F401  (chooses a JIT variant, registers sgreflect)
    if variant and variant != mi.variant():
        if variant not in mi.variants():
            raise CliError(f"unknown variant '{variant}'; this Mitsuba offers {mi.variants()}")
        try:
            mi.set_variant(variant)
        except Exception as e:  # e.g. cuda_ad_rgb without a GPU
            raise CliError(f"cannot use variant '{variant}': {e}") from None
    return mi


def cmd_render(args):
    from . import compare, image_io
    mi = _set_variant(args.variant)
    scene = compare.load_scene(_scene_file(args.scene), _defines(args.define))
    print(f"[sgreflect] rendering {args.scene} ({mi.variant()})")
    img, seconds = compare.timed_render(scene, spp=args.spp or 0)
    out = Path(args.output)
    image_io.write_exr(out, img)
    image_io.write_png(out.with_suffix(".png"), img, args.exposure)
    print(f"[sgreflect] {seconds:.3f} s (compilation included); wrote {out} and {out.with_suffix('.png')}")


def _sampler(name):
    """--sampler's value as ``compare.load_scene`` takes it (None: the scene's own)."""
    return None if name == "scene" else name


def _run_compare(scene, ref_spp, out, cache, defines, variant, exposure, balance, sampler):
    from . import compare
    mi = _set_variant(variant)
    print(f"[sgreflect] comparing {scene} against Mitsuba path ({mi.variant()}, reference "
          f"{ref_spp} spp, cache {cache}, sampler {sampler})")
    res = compare.compare(scene, ref_spp=ref_spp, params=defines, cache_dir=cache, balance=balance,
                          sampler=_sampler(sampler))
    print(res.table())
    res.save(out, exposure)
    print(f"[sgreflect] wrote {Path(out) / 'comparison.png'}, the EXRs and table.txt into {out}")
    return res


def cmd_compare(args):
    scene = _scene_file(args.scene)
    out = args.out or Path("out") / scene.stem
    _run_compare(scene, args.ref_spp, out, args.cache, _defines(args.define), args.variant,
                 args.exposure, not args.no_balance, args.sampler)


def cmd_demo(args):
    res, ref_spp = DEMO_SETTINGS[args.quick]
    out = args.out or Path("out") / ("demo_quick" if args.quick else "demo")
    _run_compare(_scene_file(DEMO_SCENE), ref_spp, out, args.cache,
                 {"resx": res, "resy": res}, args.variant, 0.0, not args.no_balance, args.sampler)


def cmd_bench(args):
    from . import accuracy_benchmark
    mi = _set_variant(args.variant)
    print(f"[sgreflect] accuracy against time ({mi.variant()}, reference cache {args.cache}, "
          f"sampler {args.sampler})")
    command = " ".join(["sgreflect bench", *(["--quick"] if args.quick else []),
                        *(["--scenes", *args.scenes] if args.scenes else []),
                        *(["--ref-spp", str(args.ref_spp)] if args.ref_spp is not None else []),
                        "--sampler", args.sampler,
                        *(["--knobs", *args.knobs] if args.knobs is not None else [])])
    accuracy_benchmark.bench(args.quick, args.scenes, args.out, args.cache, not args.no_balance,
                             command, args.ref_spp, _sampler(args.sampler), args.knobs)


def parser():
    p = argparse.ArgumentParser(prog="sgreflect", description="Render with the SG one-bounce "
                                "integrator and compare it with Mitsuba's path tracer.")
    sub = p.add_subparsers(dest="command", metavar="{render,compare,demo,bench}", required=True)

    def common(q):
        q.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if it works, "
                       "else llvm_ad_rgb)")
        q.add_argument("--cache", default=".cache/references",
                       help="folder for cached reference renders (default: %(default)s)")
        q.add_argument("--out", type=Path, help="output folder (default: out/<scene name>)")
        q.add_argument("--no-balance", action="store_true",
                       help="render sgreflect at the scene's spp instead of the direct-pass spp "
                            "at which its time x error is lowest (compare.balanced_spp)")
        sampler_option(q)

    def sampler_option(q):
        from .compare import DEFAULT_SAMPLER, SAMPLERS
        q.add_argument("--sampler", default=DEFAULT_SAMPLER, choices=("scene", *SAMPLERS),
                       help="Mitsuba sampler for sgreflect and the path tracer in place of the "
                            "scene's ('scene': keep it; the reference always does; default: "
                            "%(default)s, which cut the path tracer's error 3-10x against "
                            "'independent' on the shipped scenes)")

    r = sub.add_parser("render", help="render a scene with its own integrator")
    r.add_argument("scene")
    r.add_argument("-o", "--output", required=True, help="output EXR (a PNG is written beside it)")
    r.add_argument("--spp", type=int, help="samples per pixel (default: the scene's)")
    r.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if it works, "
                   "else llvm_ad_rgb)")
    r.add_argument("-D", dest="define", action="append", metavar="NAME=VALUE",
                   help="XML substitution, e.g. -D resx=64 (repeatable)")
    r.add_argument("--exposure", type=float, default=0.0, help="PNG exposure in stops")
    r.set_defaults(func=cmd_render)

    c = sub.add_parser("compare", help="side by side with Mitsuba's path tracer (max_depth=3)")
    c.add_argument("scene")
    c.add_argument("--ref-spp", type=_positive_int, default=8192, help="reference spp (default: %(default)s)")
    common(c)
    c.add_argument("-D", dest="define", action="append", metavar="NAME=VALUE",
                   help="XML substitution, e.g. -D resx=64 (repeatable)")
    c.add_argument("--exposure", type=float, default=0.0, help="PNG exposure in stops")
    c.set_defaults(func=cmd_compare)

    d = sub.add_parser("demo", help=f"compare on the shipped scene {DEMO_SCENE.name}")
    d.add_argument("--quick", action="store_true", help="smaller image and reference (< 1 min)")
    common(d)
    d.set_defaults(func=cmd_demo)

    b = sub.add_parser("bench", help="accuracy against time: sgreflect's knobs, the path tracer "
                       "and a VPL baseline on every shipped scene")
    b.add_argument("--quick", action="store_true", help="32x32 images and a reduced sweep (minutes)")
    b.add_argument("--scenes", nargs="+", metavar="SCENE",
                   help="scene files or names of shipped scenes (default: every scenes/*.xml)")
    b.add_argument("--ref-spp", type=_positive_int, help="reference spp (default: the mode's, "
                   "accuracy_benchmark.FULL or QUICK)")
    b.add_argument("--out", type=Path, help="output folder (default: out/bench, with --quick "
                   "out/bench_quick)")
    b.add_argument("--cache", default=".cache/references",
                   help="folder for cached reference renders (default: %(default)s)")
    b.add_argument("--variant", help="Mitsuba variant (default: cuda_ad_rgb if it works, "
                   "else llvm_ad_rgb)")
    b.add_argument("--no-balance", action="store_true",
                   help="render sgreflect's direct pass at the scene's spp")
    b.add_argument("--knobs", nargs="*", metavar="KNOB",
                   help="sweep only these of sgreflect's knobs (accuracy_benchmark.SWEEP); with "
                        "none, the defaults alone (the ratios need no more)")
    sampler_option(b)
    b.set_defaults(func=cmd_bench)
    return p


def main(argv=None):
    """Entry point of the ``sgreflect`` console script; returns the exit status."""
    args = parser().parse_args(argv)
    try:
        args.func(args)
    except CliError as e:
        print(f"sgreflect: error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"sgreflect: error: {e}", file=sys.stderr)
        while e.__cause__ is not None:       # Dr.Jit wraps the real error ("see above")
            e = e.__cause__
            print(f"  caused by: {e}", file=sys.stderr)
        return 1
    return 0
