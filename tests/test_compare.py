"""compare.py metrics and reference cache; `sgreflect render` / `compare` end to end (tiny images)."""
import json
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

mi.set_variant("llvm_ad_rgb")
import mitsuba_sgreflect  # noqa: E402,F401  (registers sgreflect)
from mitsuba_sgreflect import cli, compare, image_io  # noqa: E402
from conftest import T, diffuse, plane_and_panel, render  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "scenes" / "seminar_triangle_sharp.xml"
TINY = ["-D", "resx=16", "-D", "resy=16"]


def test_metrics_identical():
    ref = np.random.default_rng(0).uniform(0.1, 2.0, (8, 8, 3)).astype(np.float32)
    assert compare.relative_mse(ref, ref) == 0.0
    assert compare.relative_l1(ref, ref) == 0.0
    assert compare.energy_ratio(ref, ref) == 1.0
    assert compare.flip(ref, ref) == pytest.approx(0.0, abs=1e-6)
    assert all(isinstance(f(ref, ref), float) for f in (compare.relative_mse, compare.relative_l1,
                                                         compare.energy_ratio, compare.flip))


def test_metrics_known_perturbation():
    ref = np.full((4, 4, 3), 0.5, np.float32)
    img = ref + np.float32(0.1)
    assert compare.relative_mse(img, ref) == pytest.approx(0.01 / (0.25 + 0.01), rel=1e-5)
    assert compare.relative_mse(img, ref, eps=0.0) == pytest.approx(0.04, rel=1e-5)
    assert compare.relative_l1(img, ref) == pytest.approx(0.2, rel=1e-5)
    assert compare.energy_ratio(img, ref) == pytest.approx(1.2, rel=1e-5)
    assert 0.0 < compare.flip(img, ref) <= 1.0


def test_metrics_mixed_pixels():
    ref = np.zeros((1, 2, 3), np.float32)
    ref[0, 0] = 1.0                               # one white and one black pixel
    img = ref.copy()
    img[0, 1] = 0.1                               # light where the reference is black
    assert compare.relative_mse(img, ref) == pytest.approx((0.01 / 0.01 * 3) / 6, rel=1e-5)
    assert compare.relative_l1(img, ref) == pytest.approx(0.3 / 3.0, rel=1e-5)
    assert compare.energy_ratio(img, ref) == pytest.approx(3.3 / 3.0, rel=1e-5)


def test_direct_noise_is_the_error_a_direct_render_at_that_spp_has():
    # compare.balanced_spp weighs the direct pass's noise against the indirect part's error: the
    # two-seed estimate must be the rel MSE a render at that spp shows against a converged one,
    # and fall as 1/spp. A small area light over a diffuse floor (no heavy-tailed noise).
    light = {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 8.0}},
             "to_world": T().translate([0.0, 1.5, 1.0]).rotate([1, 0, 0], 90).scale(0.3)}
    s = plane_and_panel(diffuse(0.5), light=light, res=24)
    s["integrator"] = {"type": "sgreflect"}
    scene = mi.load_dict(s)
    integ = scene.integrator()
    direct = mi.load_dict({**integ.properties(), "indirect": False})
    converged = render(scene, direct, 4096, seed=99)
    noise = {}
    for spp in (4, 16):
        noise[spp] = compare.direct_noise(scene, integ, spp, converged)[1]
        actual = np.mean([compare.relative_mse(render(scene, direct, spp, seed=10 + k), converged)
                          for k in range(4)])
        assert 0.8 < actual / noise[spp] < 1.25, (spp, actual, noise[spp])
    assert 3.0 < noise[4] / noise[16] < 5.3, noise


def test_reference_cache(tmp_path):
    params = {"resx": 8, "resy": 8}
    first = compare.reference(SCENE, 4, 2, tmp_path, params, progress=False)
    second = compare.reference(SCENE, 4, 2, tmp_path, params, progress=False)
    assert not first.cached and second.cached
    np.testing.assert_array_equal(first.image, second.image)
    assert len(list(tmp_path.glob("*.exr"))) == 1
    key = compare.cache_key(SCENE, 4, 2, (8, 8), params)
    assert key != compare.cache_key(SCENE, 8, 2, (8, 8), params)
    assert key != compare.cache_key(SCENE, 4, 3, (8, 8), params)
    assert key != compare.cache_key(SCENE, 4, 2, (16, 16), params)
    assert SCENE.parent / "triangle.ply" in compare.referenced_files(SCENE)


def test_scene_uses_sgreflect():
    integrator = compare.load_scene(SCENE, {"resx": 8, "resy": 8}).integrator()
    assert integrator.properties()["type"] == "sgreflect"


def test_scene_loads_with_another_sampler_of_its_sample_count():
    resolver = [str(f) for f in mi.file_resolver()]
    own = compare.load_scene(SCENE, {"resx": 8, "resy": 8})
    scene = compare.load_scene(SCENE, {"resx": 8, "resy": 8}, "multijitter")
    assert [str(f) for f in mi.file_resolver()] == resolver          # left as it was
    sampler = scene.sensors()[0].sampler()
    assert sampler.class_name() == "MultijitterSampler"
    assert sampler.sample_count() == own.sensors()[0].sampler().sample_count() == 64
    assert len(scene.shapes()) == len(own.shapes())                   # triangle.ply found beside it
    assert compare.rendered_spp(scene, 2048) == 45 * 46 and compare.rendered_spp(own, 2048) == 2048


def test_with_sampler_keeps_count_and_seed_only_and_names_what_it_cannot_do():
    xml = ('<scene version="3.0.0"><sensor type="perspective"><sampler type="stratified">'
           '<integer name="sample_count" value="16"/><integer name="seed" value="7"/>'
           '<boolean name="jitter" value="false"/></sampler></sensor>'
           '<sensor type="perspective"/></scene>')
    out = compare.with_sampler(xml, "independent")
    scene = mi.load_string(out)
    first, second = (s.sampler() for s in scene.sensors())
    assert first.class_name() == second.class_name() == "IndependentSampler"
    assert first.sample_count() == 16 and "jitter" not in out and 'name="seed"' in out
    with pytest.raises(ValueError, match="unknown sampler 'sobol'"):
        compare.with_sampler(xml, "sobol")
    with pytest.raises(ValueError, match="no <sensor>"):
        compare.with_sampler('<scene version="3.0.0"><include filename="cam.xml"/></scene>', "multijitter")


def test_the_path_tracer_under_multijitter_is_less_noisy():
    # What --sampler is for: the path tracer stratified over each pixel's samples, all in one
    # render, against a converged image (its own noise 2-7 % of the errors here). On the
    # point-lit GGX triangle over a floor (4D paths) multijitter at 256 spp had 4.5x less error
    # than independent; half of that fails.
    scene_path = SCENE.parent / "seminar_triangle_glossy.xml"
    params = {"resx": 16, "resy": 16}
    path3 = mi.load_dict({"type": "path", "max_depth": 3})
    converged = compare.reference(scene_path, 16384, 3, None, params, progress=False).image
    err = {}
    for sampler in ("independent", "multijitter"):
        scene = compare.load_scene(scene_path, params, sampler)
        err[sampler] = np.mean([compare.relative_mse(render(scene, path3, 256, seed=s), converged)
                                for s in range(3)])
    assert err["multijitter"] < err["independent"] / 2.25, err


def test_pass_counts_are_the_fewest_equal_passes_that_fit(monkeypatch):
    scenes = {name: compare.load_scene(SCENE, {"resx": 16, "resy": 16}, name)
              for name in ("independent", "multijitter")}
    monkeypatch.setattr(compare, "MAX_RENDER_SAMPLES", 256 * 1000)        # 1000 spp per pass at 16x16
    for name, scene in scenes.items():
        for spp in (1, 999, 1000, 1001, 4096):
            counts = compare.pass_counts(scene, spp)
            assert len(counts) == -(-spp // 1000) and len(set(counts)) == 1, (name, spp, counts)
            assert counts[0] == compare.rendered_spp(scene, counts[0])     # no rounding left to do
            assert spp <= sum(counts) and counts[0] <= 1000 + (0 if name == "independent" else 40)
    assert compare.pass_counts(scenes["independent"], 1001) == [501, 501]
    assert compare.pass_counts(scenes["multijitter"], 1001) == [23 * 22] * 2   # 501 rounded up


def test_cli_render(tmp_path):
    out = tmp_path / "r.exr"
    assert cli.main(["render", str(SCENE), "-o", str(out), "--spp", "4", *TINY]) == 0
    img = image_io.read_exr(out)
    assert img.shape == (16, 16, 3) and np.isfinite(img).all() and img.max() > 0
    assert out.with_suffix(".png").is_file()


def test_cli_compare(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", str(SCENE), "--ref-spp", "16", "--out", str(out),
            "--cache", str(tmp_path / "cache"), *TINY]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "path md3, equal time" in printed and "against the truth" in printed
    assert "'multijitter' sampler in place of the scene's own" in printed
    for name in ("comparison.png", "table.txt", "reference.exr", "reference_indirect.exr",
                 "sgreflect.exr", "sgreflect_indirect.exr", "path_equal_time.exr"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    floor = metrics["ref_noise_rel_mse"]
    assert floor > 0 and metrics["sampler"] == "MultijitterSampler"
    for row in metrics["rows"][1:]:
        for k in ("time_s", "rel_mse", "rel_mse_vs_truth", "flip", "ind_rel_l1", "ind_energy"):
            assert np.isfinite(row[k]), (row["method"], k)
        assert row["rel_mse_vs_truth"] == pytest.approx(compare.error_vs_truth(row["rel_mse"], floor))


def test_cli_bad_input(tmp_path, capsys):
    assert cli.main(["render", str(tmp_path / "missing.xml"), "-o", str(tmp_path / "x.exr")]) != 0
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["no-such-command"])
    assert e.value.code != 0
    for command in ("compare", "bench"):
        with pytest.raises(SystemExit) as e:
            cli.main([command, *(["scene.xml"] if command == "compare" else []), "--ref-spp", "0"])
        assert e.value.code != 0
        assert "positive integer" in capsys.readouterr().err
        with pytest.raises(SystemExit) as e:
            cli.main([command, *(["scene.xml"] if command == "compare" else []), "--sampler", "sobol"])
        assert e.value.code != 0 and "invalid choice: 'sobol'" in capsys.readouterr().err
