"""Accuracy against time on every shipped scene: sgreflect's knobs, Mitsuba's path tracer and a
VPL baseline (``mitsuba_sgreflect.accuracy_benchmark``; the same as ``sgreflect bench``).

Run from the repository root:
    .venv/bin/python benchmarks/accuracy_vs_time.py --quick          # 32x32, reduced sweep: minutes
    .venv/bin/python benchmarks/accuracy_vs_time.py                  # the scenes' 128x128, full sweep
    .venv/bin/python benchmarks/accuracy_vs_time.py --scenes glossy_ring --out out/ring

Writes runs.csv, summary.json, report.md, index.html, plots/ and images/ into --out
(default out/bench_quick with --quick, else out/bench).
"""
import argparse
import sys
from pathlib import Path

import mitsuba_sgreflect  # noqa: F401  (chooses a JIT variant and registers 'sgreflect')
from mitsuba_sgreflect import accuracy_benchmark


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="32x32 images and a reduced sweep")
    p.add_argument("--scenes", nargs="+", metavar="SCENE",
                   help="scene files or shipped scene names (default: every scenes/*.xml)")
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument("--cache", default=".cache/references",
                   help="reference cache folder (default: %(default)s)")
    args = p.parse_args(argv)
    command = " ".join(["benchmarks/accuracy_vs_time.py", *(argv if argv is not None else sys.argv[1:])])
    accuracy_benchmark.bench(args.quick, args.scenes, args.out, args.cache, command=command)


if __name__ == "__main__":
    main()
