"""The accuracy benchmark's own correctness: a tiny run end to end, the curve arithmetic, the
sweep table, and the VPL baseline against the path tracer on a diffuse scene."""
import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers sgreflect)
from mitsuba_sgreflect import accuracy_benchmark as ab  # noqa: E402
from mitsuba_sgreflect import cli, compare, image_io, vpl_baseline  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"
TINY = replace(ab.QUICK, resolution=16, ref_spp=1024, path_max_spp=64, vpl_counts=(16, 64),
               sweep={"cut_error": (0.2,)}, noise_passes=8)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    return ab.run(["seminar_triangle_glossy"], TINY, tmp / "out", tmp / "cache", progress=False)


def test_csv_has_every_column_filled(tiny_run):
    with open(tiny_run.out_dir / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"sgreflect", "path", "path_equal_time", "vpl"}
    for r in rows:
        missing = [c for c in ab.COLUMNS if r.get(c, "") == ""]
        assert not missing, (r["method"], r["knob"], missing)
        assert float(r["time_s"]) > 0 and float(r["rel_mse"]) >= 0
        assert float(r["ref_noise_rel_mse"]) > 0 and float(r["ref_noise_ind_rel_l1"]) > 0
    sg = [r for r in rows if r["method"] == "sgreflect"]
    assert {r["knob"] for r in sg} >= {"defaults", "cut_error"}
    assert all(r[ab.STAT_PREFIX + "light_s"] != "" for r in sg)   # pre-render timings recorded


def test_path_error_falls_with_spp(tiny_run):
    path = sorted((r for r in tiny_run.runs[0].rows if r["method"] == "path"),
                  key=lambda r: r["spp"])
    assert [r["spp"] for r in path] == [1, 4, 16, 64]
    errors = [r["rel_mse"] for r in path]
    # each 4x more samples: about 4x less relative MSE; allow noise, demand the trend
    assert all(b < 0.8 * a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < errors[0] / 8


def test_report_page_and_ratios(tiny_run):
    out = tiny_run.out_dir
    for name in ("report.md", "index.html"):
        assert "seminar_triangle_glossy" in (out / name).read_text()
    assert (out / "plots" / "seminar_triangle_glossy.png").stat().st_size > 0
    assert (out / "images" / "seminar_triangle_glossy" / "sgreflect_flip.png").is_file()
    summary = json.loads((out / "summary.json").read_text())["scenes"][0]
    assert summary["glossy_caustics"]
    for metric in ab.ERRORS:
        ratio = summary["ratios"][metric]["equal_time_ratio"]
        assert math.isfinite(ratio) and ratio > 0
        assert math.isfinite(summary["ratios"][metric]["equal_error_ratio"])
    assert len(summary["verdict"]) == len(ab.ERRORS)


def test_the_error_against_the_truth_does_not_depend_on_the_references_noise(tmp_path):
    """An image's rel MSE against a reference counts the reference's noise too; less the
    reference's noise floor (``compare.error_vs_truth``) it estimates the error against the truth,
    which must not depend on the reference. A path image at 256 spp against references of 1024
    and 16384 spp (64 x 64; the first one's noise is a quarter of the image's error, as in the
    benchmark's hard cases): over eight image seeds the rel MSE differed by 1.16-1.30x, the
    estimates by 0.95-1.05x."""
    scene_path, params = SCENES / "seminar_triangle_glossy.xml", {"resx": 64, "resy": 64}
    refs = [compare.measured_reference(scene_path, spp, tmp_path, params, passes=8, progress=False)
            for spp in (1024, 16384)]
    scene = compare.load_scene(scene_path, params)
    img, _ = compare.timed_render(scene, mi.load_dict({"type": "path", "max_depth": 3}), spp=256,
                                  seed=ab.PATH_SEED)
    measured = [compare.relative_mse(img, r.image) for r in refs]
    truth = [compare.error_vs_truth(m, r.noise_rel_mse) for m, r in zip(measured, refs)]
    assert measured[0] > 1.1 * measured[1], measured
    assert truth[0] == pytest.approx(truth[1], rel=0.1), (measured, truth)


def test_curve_interpolation_and_extrapolation():
    points = [(t, 1.0 / t) for t in (0.01, 0.1, 1.0)]         # relative MSE ~ 1 / time
    e, how = ab.path_error_at(points, 0.3, -1.0)
    assert e == pytest.approx(1 / 0.3) and how == "interpolated"
    e, how = ab.path_error_at(points, 10.0, -1.0)
    assert e == pytest.approx(0.1) and how.startswith("extrapolated")
    assert ab.path_error_at(points, 0.001, -1.0) == (pytest.approx(100.0), "at least")
    t, how = ab.path_time_for(points, 2.0, -1.0)
    assert t == pytest.approx(0.5) and how == "interpolated"
    t, how = ab.path_time_for(points, 0.01, -1.0)
    assert t == pytest.approx(100.0) and how.startswith("extrapolated")
    assert ab.path_time_for(points, 1000.0, -1.0) == (pytest.approx(0.01), "at most")
    flat = [(0.01, 1.0), (0.1, 1.0), (1.0, 1.0)]              # no slope: the Monte Carlo one
    assert ab.path_error_at(flat, 100.0, -0.5)[0] == pytest.approx(0.1)


def test_sweep_configs_are_distinct_and_start_with_defaults():
    configs = ab.sweep_configs({k: v.values for k, v in ab.SWEEP.items()})
    assert configs[0] == ("defaults", "-", {})
    keys = [json.dumps(p, sort_keys=True) for _, _, p in configs]
    assert len(keys) == len(set(keys))
    assert ("vpl_count", 400, {"receiver_visibility": "ism", "vpl_count": 400}) in configs
    assert not any(k == "pieces" and v == 3 for k, v, _ in configs)   # the default: no new run
    for _, _, props in configs:
        mi.load_dict({"type": "sgreflect", **props})             # every value is accepted


def test_knobs_cut_the_sweep_down():
    assert ab.with_knobs(ab.FULL, []).sweep == {}
    assert ab.sweep_configs(ab.with_knobs(ab.FULL, []).sweep) == [("defaults", "-", {})]
    quick = ab.with_knobs(ab.QUICK, ["cut_error", "max_cut"])
    assert quick.sweep == {"cut_error": ab.QUICK.sweep["cut_error"], "max_cut": ab.SWEEP["max_cut"].values}
    with pytest.raises(ValueError, match="unknown knob.*bogus"):
        ab.with_knobs(ab.FULL, ["pieces", "bogus"])
    assert cli.parser().parse_args(["bench", "--knobs"]).knobs == []
    assert cli.parser().parse_args(["bench"]).knobs is None


def test_cli_bench_is_wired():
    args = cli.parser().parse_args(["bench", "--quick", "--scenes", "glossy_ring", "--out", "x"])
    assert args.func is cli.cmd_bench and args.quick and args.scenes == ["glossy_ring"]
    with pytest.raises(FileNotFoundError):
        ab.resolve_scenes(["no_such_scene"])
    assert all(p.suffix == ".xml" for p in ab.resolve_scenes())


def test_vpl_converges_to_path_on_diffuse_scene(tmp_path):
    """Many VPLs, clamped: the indirect energy within 15 % of the path tracer's, and closer
    per pixel than a few VPLs."""
    scene_path = SCENES / "seminar_triangle_diffuse.xml"
    params = {"resx": 16, "resy": 16}
    ref3, ref2 = (compare.reference(scene_path, 4096, d, tmp_path, params, progress=False)
                  for d in (3, 2))
    ref_ind = ref3.image - ref2.image
    scene = compare.load_scene(scene_path, params)
    errors = {}
    for count in (64, 16384):
        full, ind, seconds = vpl_baseline.VPLBaseline(count).render(scene, spp=16)
        assert full.shape == ind.shape == ref_ind.shape and seconds > 0
        assert (ind >= 0).all()
        errors[count] = (compare.energy_ratio(ind, ref_ind), compare.relative_l1(ind, ref_ind))
    assert errors[16384][0] == pytest.approx(1.0, abs=0.15), errors
    assert errors[16384][1] < errors[64][1], errors


def test_vpl_without_any_vpl_gives_direct_light_only():
    """Photons that all leave the scene (a light aimed away from everything) make no VPL: the
    indirect image is zero and the full one is Mitsuba's direct, not a failed gather."""
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8}},
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
        "light": {"type": "spot", "cutoff_angle": 10.0, "intensity": {"type": "rgb", "value": 10.0},
                  "to_world": mi.ScalarTransform4f().look_at([0, 0, 1], [0, 0, 2], [0, 1, 0])},
    })
    vpl = vpl_baseline.VPLBaseline(16)
    full, ind, _ = vpl.render(scene, spp=4)
    assert vpl.vpl_count_made() == 0
    assert (ind == 0).all() and np.isfinite(full).all()
    direct = image_io.as_rgb(mi.render(scene, integrator=mi.load_dict({"type": "direct"}), spp=4))
    assert np.array_equal(full, direct)
