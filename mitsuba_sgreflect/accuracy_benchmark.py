"""Accuracy against time, per scene: sgreflect's knobs, Mitsuba's path tracer, a VPL baseline.

For every scene (``scenes/*.xml`` unless named):

- **Reference**: Mitsuba's ``path`` at ``max_depth=3`` (direct + one bounce) and ``max_depth=2``
  (direct only) at ``ref_spp``, with its noise floors, through ``compare.measured_reference`` and
  its cache; the indirect part is md3 - md2 with the same seeds. ``path`` rather than
  ``ptracer``: on the shipped glossy scenes ptracer's relative MSE x time was 3.5-100x worse. Its
  **noise** is estimated from ``noise_passes`` independent passes: the per-pixel variance of a
  pass, scaled to ``ref_spp``, gives the relative MSE a perfect image would show against this
  reference (``ref_noise_rel_mse``) and the relative L1 of the indirect part likewise
  (``ref_noise_ind_rel_l1``, Gaussian: sqrt(2/pi) sigma).
- **sgreflect** (fresh integrator per run, ``mi.load_dict``): the defaults and one knob at a time
  (``SWEEP``). Its direct pass gets the spp of ``compare.balanced_spp`` (the lowest time x
  error, from the defaults at the scene's own spp: the ``spp`` row), the same for every run of
  the scene, so that the knobs change only the indirect light.
- **path** ``max_depth=3`` at 1, 4, 16, ... spp (each in one render where
  ``compare.pass_counts`` allows: a stratified sampler stratifies one render's samples), up to ``path_max_spp`` or to
  the first run slower than twice the slowest sgreflect run; and once at sgreflect's (defaults)
  time with ``compare.equal_time_render``.
- **VPL** (``vpl_baseline``): instant radiosity over ``vpl_counts``, Mitsuba's ``direct`` at
  sgreflect's direct spp.

Every method renders with the sampler ``sampler`` (``multijitter`` unless set; None: the scene's
own) in place of the scene's, through ``compare.load_scene``; the reference keeps the scene's.

Every run: the warm time ``time_s`` in seconds (the fastest of ``warm_renders`` renders after
the first, more for runs under MIN_TIMING_S; the defaults' the faster of that and the same
again after the sweep; until the image is on the host), ``extra_s`` = first render minus warm (pre-render
analysis and kernel compilation: a kernel compiles once per process, so only the first run that
needs it pays, and Dr.Jit's disk cache can make it near zero), relative MSE (eps 0.01) and HDR-FLIP
of the full image, relative L1 and energy ratio of the indirect part (``compare.metrics``).
The indirect part of a method's image is the image minus the same method's direct-only image at
the same seed and spp: sgreflect's direct pass is Mitsuba's ``direct`` (bit-identical), so
subtracting a direct-only render removes its Monte Carlo noise exactly and leaves sgreflect's
own indirect light; the path tracer's is md3 - md2 with the same seeds; the VPL baseline's is its
gather pass. A run whose error is within the reference's noise (relative MSE below twice the
noise floor, indirect L1 below sqrt(2) times it: then the error against the truth is below the
reference's own) is flagged in ``below_reference_noise``, not claimed.

The relative MSE **against the truth**, ``rel_mse_vs_truth``, is the relative MSE less the
reference's noise floor (``compare.error_vs_truth``); where that is below
``compare.TRUTH_RESOLUTION`` of the floor it is not resolved: the column holds that bound and the
run is flagged ``rel_mse_vs_truth``.

Per scene, the path tracer's measured curve (log error against log time, in time order) gives
the equal-time error ratio (path's error at sgreflect's time / sgreflect's error) and the
equal-error time ratio (path's time to sgreflect's error / sgreflect's time), interpolated, or
beyond the curve extrapolated with the slope of its last three runs (the Monte Carlo slope,
-1 for relative MSE and -1/2 for L1, when those are flat), for the full image's relative MSE
(measured, and against the truth) and the indirect part's relative L1; path runs flagged within
the reference's noise for an error are left out of its curve. The goal checked on scenes with
glossy caustics (a glossy reflector and a diffuse receiver): both ratios >= 10.

Writes into ``out_dir``: ``runs.csv`` (``COLUMNS`` + ``pre_*`` pre-render timings from
``integ.data.stats``), ``summary.json``, ``plots/<scene>.png``, ``images/<scene>/*.png``,
``report.md`` and ``index.html``.
"""
import csv
import datetime
import html
import json
import logging
import math
import os
import platform
import time
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
from tqdm import tqdm

from . import compare, image_io, scene_order
from .integrator import PROPERTIES
from .vpl_baseline import VPLBaseline

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
PATH_SEED = compare.EQUAL_TIME_SEED + 100_000   # sweep run j uses PATH_SEED + 10_000 j + pass
GOAL = 10.0                  # both ratios on glossy-caustic scenes
HTML_VPL_COUNT = 256         # the seminar's VPL count, shown on the page and in the report
ERRORS = ("rel_mse", "rel_mse_vs_truth", "ind_rel_l1")     # the errors the ratios are computed for
MC_SLOPE = {"rel_mse": -1.0, "rel_mse_vs_truth": -1.0, "ind_rel_l1": -0.5}  # d log(error) / d log(time)
MIN_TIMING_S = 0.25          # cheap runs are repeated until they add up to this; fastest counts
ERROR_LABELS = {"rel_mse": "rel. MSE (full image)",
                "rel_mse_vs_truth": "rel. MSE against the truth (full image, the reference's noise taken out)",
                "ind_rel_l1": "rel. L1 (indirect part)",
                "flip": "HDR-FLIP (full image)"}


@dataclass(frozen=True)
class Knob:
    """An sgreflect property swept one at a time: its values, and the properties it needs."""
    values: tuple
    needs: tuple = ()        # ((name, value), ...) set together with the knob


# The full sweep; each run is the defaults with one knob changed (plus what it needs).
SWEEP = {
    "pieces": Knob((1, 2, 3, 4)),
    "cut_error": Knob((0.2, 0.05, 0.01, 0.002)),
    "max_cut": Knob((30, 100, 1000)),
    "cut_spacing": Knob((1, 2, 4, 8)),
    "light_visibility": Knob(("raytrace", "vsm", "none")),
    "receiver_visibility": Knob(("raytrace", "ism", "none")),
    "vpl_count": Knob((25, 50, 100, 200, 400), (("receiver_visibility", "ism"),)),
    "ism_resolution": Knob((16, 32, 64, 128), (("receiver_visibility", "ism"),)),
    "vsm_resolution": Knob((128, 256, 512, 1024), (("light_visibility", "vsm"),)),
}
QUICK_SWEEP = {"pieces": (1,), "cut_error": (0.2,), "light_visibility": ("vsm",),
               "receiver_visibility": ("ism",)}


@dataclass(frozen=True)
class Settings:
    """How a benchmark run is set up. ``resolution``: pixels per side (None: the scene's film);
    ``sweep``: knob -> the values of ``SWEEP[knob]`` to run; ``sampler``: the methods' sampler
    (``compare.load_scene``; None: the scene's)."""
    resolution: object
    ref_spp: int
    path_max_spp: int
    vpl_counts: tuple
    sweep: dict
    warm_renders: int
    noise_passes: int = compare.NOISE_PASSES
    balance: bool = True
    sampler: object = compare.DEFAULT_SAMPLER


FULL = Settings(resolution=None, ref_spp=65536, path_max_spp=16384,
                vpl_counts=(16, 64, 256, 1024, 4096),
                sweep={k: v.values for k, v in SWEEP.items()}, warm_renders=2)
QUICK = Settings(resolution=32, ref_spp=65536, path_max_spp=16384, vpl_counts=(64, 256, 1024),
                 sweep=QUICK_SWEEP, warm_renders=1)

COLUMNS = ("scene", "method", "knob", "value", "properties", "width", "height", "spp", "time_s",
           "extra_s", "rel_mse", "rel_mse_vs_truth", "ind_rel_l1", "ind_energy", "flip",
           "below_reference_noise", "ref_spp", "ref_noise_rel_mse", "ref_noise_ind_rel_l1")
STAT_PREFIX = "pre_"         # + a key of integ.data.stats ending in _s (pre-render seconds)


# --- the runs ----------------------------------------------------------------------------------

def with_knobs(settings, knobs):
    """``settings`` sweeping only the knobs named in ``knobs`` (its values of them; SWEEP's where
    the mode leaves a knob out); none: the defaults alone, with the path tracer and the VPL
    baseline, which is what the ratios need."""
    unknown = sorted(set(knobs) - set(SWEEP))
    if unknown:
        raise ValueError(f"unknown knob(s) {', '.join(unknown)}; the sweep has {', '.join(SWEEP)}")
    return replace(settings, sweep={k: settings.sweep.get(k, SWEEP[k].values) for k in knobs})


def sweep_configs(sweep):
    """[(knob, value, properties)]: the defaults first, then each knob's values, every distinct
    configuration once; ``properties`` are those that differ from the integrator's defaults."""
    configs, seen = [("defaults", "-", {})], {"{}"}
    for knob, values in sweep.items():
        for value in values:
            props = non_default({**dict(SWEEP[knob].needs), knob: value})
            key = json.dumps(props, sort_keys=True)
            if key not in seen:
                seen.add(key)
                configs.append((knob, value, props))
    return configs


def non_default(props):
    """The sgreflect properties in ``props`` that differ from the defaults in ``PROPERTIES``."""
    return {k: v for k, v in props.items() if PROPERTIES[k][1] != v}


def _fastest(render, repeats):
    """Call ``render()`` -> (..., seconds) ``repeats`` times, and more (up to 50) until the
    calls add up to MIN_TIMING_S; returns the last result and the fastest call's seconds."""
    results = [render()]
    while len(results) < repeats or (sum(r[-1] for r in results) < MIN_TIMING_S
                                     and len(results) < 50):
        results.append(render())
    return results[-1], min(r[-1] for r in results)


def _sgreflect_run(scene, props, spp, warm_renders):
    """A fresh sgreflect with ``props`` rendered at ``spp``: (first render's seconds, the image,
    the warm time: the fastest of ``warm_renders`` after the first (``_fastest``), the
    integrator's pre-render stats)."""
    integ = mi.load_dict({"type": "sgreflect", **props})
    render = partial(compare.timed_render, scene, integ, spp=spp)
    first_s = render()[1]
    (img, _), warm_s = _fastest(render, warm_renders)
    return first_s, img, warm_s, integ.data.stats


@dataclass
class SceneRun:
    """One scene's runs (``rows``: dicts with ``COLUMNS``), reference, the images shown on the
    page (name -> (image, indirect, row)) and the summary (see ``summarize``)."""
    name: str
    size: tuple
    ref: compare.Reference
    rows: list = field(default_factory=list)
    images: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    direct_note: str = ""      # how sgreflect's direct spp was chosen (``compare.balanced_spp``)


def bench_scene(scene_path, settings, cache_dir, progress=True):
    """Every run of one scene (see the module docstring); returns a ``SceneRun``."""
    scene_path = Path(scene_path)
    params = _size_params(scene_path, settings.resolution)
    ref = compare.measured_reference(scene_path, settings.ref_spp, cache_dir, params, settings.noise_passes, progress)
    scene = compare.load_scene(scene_path, params, settings.sampler)
    run = SceneRun(scene_path.stem, compare.film_size(scene), ref)
    configs = sweep_configs(settings.sweep)
    n_path = int(round(math.log(settings.path_max_spp, 4))) + 1
    bar = tqdm(total=1 + len(configs) + n_path + 1 + len(settings.vpl_counts),
               desc=run.name, unit="run", disable=not progress)
    renders = []             # (image, indirect) of each row

    def record(method, knob, value, props, spp, time_s, extra_s, img, ind, stats=None):
        row = dict(scene=run.name, method=method, knob=knob, value=value,
                   properties=json.dumps(props, sort_keys=True), width=run.size[0],
                   height=run.size[1], spp=spp, time_s=time_s, extra_s=max(extra_s, 0.0),
                   ref_spp=ref.spp, ref_noise_rel_mse=ref.noise_rel_mse,
                   ref_noise_ind_rel_l1=ref.noise_ind_rel_l1,
                   **compare.metrics(img, ref.image, ind, ref.indirect, ref.noise_rel_mse))
        row["below_reference_noise"] = below_noise(row, ref)
        row.update({STAT_PREFIX + k: v for k, v in (stats or {}).items() if k.endswith("_s")})
        run.rows.append(row)
        renders.append((img, ind))
        bar.set_postfix_str(f"{method} {knob}={value}")
        bar.update()
        return row

    direct_only = {}

    def direct_image(spp):
        """Mitsuba ``direct`` as sgreflect renders it (``indirect: false``), seed 0."""
        if spp not in direct_only:
            direct_only[spp] = compare.direct_pass(scene, {"type": "sgreflect"}, spp)
        return direct_only[spp]

    def sgreflect(knob, value, props, spp):
        first_s, img, warm_s, stats = _sgreflect_run(scene, props, spp, settings.warm_renders)
        return record("sgreflect", knob, value, props, spp, warm_s, first_s - warm_s, img,
                      img - direct_image(spp), stats)

    # sgreflect: the defaults at the scene's spp, to balance the direct pass; then the sweep.
    spp = compare.scene_spp(scene)
    probe = sgreflect("spp", spp, {}, spp)
    if settings.balance:
        probe_ind = renders[-1][1]
        spp, run.direct_note = compare.balanced_spp(
            scene, mi.load_dict({"type": "sgreflect"}), spp, probe["time_s"],
            compare.relative_mse(ref.direct + probe_ind, ref.image), ref.image)
        spp = compare.rendered_spp(scene, spp)
    if spp == probe["spp"]:              # the probe is the defaults run
        probe.update(knob="defaults", value="-")
        configs = configs[1:]
        bar.total -= 1
    for knob, value, props in configs:
        sgreflect(knob, value, props, spp)
    # The defaults' time is the path tracer's equal-time target and the point every ratio is
    # read at, and a passing load on the machine skews one timing: they are timed again after
    # the sweep and keep the faster (in the thirty-third session's run of the GGX triangle the
    # defaults took 9.75 s in the sweep's first run, four runs of the same image 6.96-7.98 s).
    defaults = next(i for i, r in enumerate(run.rows) if r["knob"] == "defaults")
    again_s = _sgreflect_run(scene, {}, spp, settings.warm_renders)[2]
    run.rows[defaults]["time_s"] = sg_time = min(run.rows[defaults]["time_s"], again_s)

    # The path tracer over spp (in as few passes as compare.pass_counts allows), then at sgreflect's time.
    path3, path2 = (mi.load_dict({"type": "path", "max_depth": d}) for d in (3, 2))
    slowest = max(r["time_s"] for r in run.rows)
    for j in range(n_path):
        n = 4 ** j
        counts = compare.pass_counts(scene, n)
        seed = PATH_SEED + 10_000 * j
        first_s = compare.timed_render(scene, path3, spp=counts[0], seed=seed)[1]   # compile
        (img, _), time_s = _fastest(partial(compare.render_passes, scene, path3, counts, seed), 1)
        img2, _ = compare.render_passes(scene, path2, counts, seed)
        record("path", "spp", n, {"max_depth": 3}, sum(counts), time_s, first_s - time_s / len(counts),
               img, img - img2)
        if time_s > 2 * slowest and j >= 2:
            bar.total -= n_path - 1 - j
            break
    eq = compare.equal_time_render(scene, path3, sg_time)
    eq2, _ = compare.render_passes(scene, path2, eq.counts, compare.EQUAL_TIME_SEED)
    record("path_equal_time", "target_s", round(sg_time, 4), {"max_depth": 3}, eq.spp,
           eq.time_s, 0.0, eq.image, eq.image - eq2)
    equal_time = len(run.rows) - 1

    # The VPL baseline over its count, at sgreflect's direct spp.
    for count in settings.vpl_counts:
        vpl = VPLBaseline(count)
        render = partial(vpl.render, scene, spp)
        first_s = render()[-1]
        (img, ind, _), warm_s = _fastest(render, settings.warm_renders)
        record("vpl", "vpl_count", count, dict(vpl_count=count, clamp=vpl.clamp,
                                               gather_spp=vpl.gather_spp, made=vpl.vpl_count_made()),
               spp, warm_s, first_s - warm_s, img, ind)
    bar.close()

    shown = {"sgreflect": defaults, "path_equal_time": equal_time}
    vpl = [i for i, r in enumerate(run.rows) if r["method"] == "vpl"]
    if vpl:
        shown["vpl"] = min(vpl, key=lambda i: abs(math.log(run.rows[i]["value"] / HTML_VPL_COUNT)))
    run.images = {name: (*renders[i], run.rows[i]) for name, i in shown.items()}
    run.summary = summarize(run, _has_glossy_caustics(scene))
    return run


def _size_params(scene_path, resolution):
    """XML substitutions for a ``resolution``² film (none when None or the scene has no
    ``resx``/``resy`` defaults)."""
    names = {e.get("name") for e in ET.parse(scene_path).getroot().iter("default")}
    if resolution is None or not {"resx", "resy"} <= names:
        return {}
    return {"resx": int(resolution), "resy": int(resolution)}


def _has_glossy_caustics(scene):
    """Whether the scene has a glossy or mirror reflector and a diffuse receiver."""
    flags = [p.shape.bsdf().flags() for p in scene_order.shapes(scene) if p.shape.bsdf() is not None]
    shiny = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.DeltaReflection
    return any(f & shiny for f in flags) and any(mi.has_flag(f, mi.BSDFFlags.DiffuseReflection)
                                                 for f in flags)


def below_noise(row, ref):
    """'no', or the errors of ``row`` that the reference's noise could account for ('+'-joined)."""
    within = {"rel_mse": row["rel_mse"] < 2.0 * ref.noise_rel_mse,
              "rel_mse_vs_truth": not compare.resolved(row["rel_mse"], ref.noise_rel_mse),
              "ind_rel_l1": row["ind_rel_l1"] < math.sqrt(2.0) * ref.noise_ind_rel_l1}
    return "+".join(name for name, yes in within.items() if yes) or "no"


def flagged(row, metric):
    """Whether ``row``'s ``metric`` is within the reference's noise (``below_noise``)."""
    return metric in row["below_reference_noise"].split("+")


# --- equal time and equal error on the path tracer's curve --------------------------------------

def _log_curve(points):
    """log time, log error of (time, error) points with error > 0, in time order."""
    pts = sorted((t, e) for t, e in points if e > 0 and t > 0)
    if not pts:
        raise ValueError("the path tracer's curve has no point with a positive error")
    return np.log([t for t, _ in pts]), np.log([e for _, e in pts])


def _tail_slope(lt, le, mc_slope):
    """d log e / d log t of the last three points (``mc_slope`` when that is not falling)."""
    slope = np.polyfit(lt[-3:], le[-3:], 1)[0] if len(lt) >= 2 else mc_slope
    return float(slope) if slope < -0.1 else mc_slope


def path_error_at(points, t, mc_slope):
    """The error of the measured (time, error) curve at time ``t``: (error, how), how being
    'interpolated', 'extrapolated, slope s' past its slowest point, or 'at least' before its
    fastest one (a path tracer with less time than its cheapest run is no better than that)."""
    lt, le = _log_curve(points)
    x = math.log(t)
    if x < lt[0]:
        return math.exp(le[0]), "at least"
    if x <= lt[-1]:
        return math.exp(np.interp(x, lt, le)), "interpolated"
    slope = _tail_slope(lt, le, mc_slope)
    return math.exp(le[-1] + slope * (x - lt[-1])), f"extrapolated, slope {slope:.2f}"


def path_time_for(points, e, mc_slope):
    """The time at which the measured (time, error) curve first reaches error ``e``: (time, how),
    how being 'interpolated', 'extrapolated, slope s' below its lowest error, or 'at most' when
    its fastest run already has an error <= e."""
    lt, le = _log_curve(points)
    y = math.log(max(e, 1e-300))
    reached = np.nonzero(le <= y)[0]
    if len(reached) == 0:
        slope = _tail_slope(lt, le, mc_slope)
        return math.exp(lt[-1] + (y - le[-1]) / slope), f"extrapolated, slope {slope:.2f}"
    i = int(reached[0])
    if i == 0:
        return math.exp(lt[0]), "at most"
    frac = (y - le[i - 1]) / (le[i] - le[i - 1])
    return math.exp(lt[i - 1] + frac * (lt[i] - lt[i - 1])), "interpolated"


BRIEF_KEYS = ("spp", "time_s", "extra_s", "rel_mse", "rel_mse_vs_truth", "ind_rel_l1", "ind_energy",
              "flip", "below_reference_noise")


def summarize(run, glossy_caustics):
    """Per scene: the reference, sgreflect's defaults, the path tracer at equal time (measured),
    the VPL run nearest 256 VPLs, the ratios for each of ``ERRORS`` and the verdict lines."""
    sg = run.images["sgreflect"][2]
    path = [r for r in run.rows if r["method"] == "path"]
    ratios = {}
    for metric in ERRORS:
        points = [(r["time_s"], r[metric]) for r in path if not flagged(r, metric)]
        e_path, how_t = path_error_at(points, sg["time_s"], MC_SLOPE[metric])
        t_path, how_e = path_time_for(points, sg[metric], MC_SLOPE[metric])
        ratios[metric] = dict(path_error_at_equal_time=e_path,
                              equal_time_ratio=e_path / max(sg[metric], 1e-300),
                              equal_time_how=how_t, path_time_to_equal_error=t_path,
                              equal_error_ratio=t_path / sg["time_s"], equal_error_how=how_e)
    brief = lambda row: {k: row[k] for k in BRIEF_KEYS} if row else None
    summary = dict(scene=run.name, width=run.size[0], height=run.size[1],
                   glossy_caustics=glossy_caustics,
                   reference=dict(spp=run.ref.spp, time_s=run.ref.time_s,
                                  noise_rel_mse=run.ref.noise_rel_mse,
                                  noise_ind_rel_l1=run.ref.noise_ind_rel_l1),
                   sgreflect=brief(sg), path_equal_time=brief(run.images["path_equal_time"][2]),
                   vpl=brief(run.images["vpl"][2]) if "vpl" in run.images else None,
                   vpl_count=run.images["vpl"][2]["value"] if "vpl" in run.images else None,
                   ratios=ratios)
    summary["verdict"] = verdict(summary)
    return summary


def ratio_text(value, how):
    """'12.3x', '>= 12.3x', '<= 0.5x' or '12.3x (extrapolated ...)' for a ratio and its how."""
    prefix = {"at least": ">= ", "at most": "<= "}.get(how, "")
    suffix = f" ({how})" if how.startswith("extrapolated") else ""
    return f"{prefix}{value:.3g}x{suffix}"


def verdict(summary):
    """One line per error of ``ERRORS``: the 10x goals on glossy caustics, met or by how much not."""
    lines = []
    for metric in ERRORS:
        r = summary["ratios"][metric]
        et = ratio_text(r["equal_time_ratio"], r["equal_time_how"])
        ee = ratio_text(r["equal_error_ratio"], r["equal_error_how"])
        ratios = f"equal-time error ratio {et}, equal-error time ratio {ee}"
        if not summary["glossy_caustics"]:
            lines.append(f"{ERROR_LABELS[metric]}: {ratios}; no glossy caustics here, so the {GOAL:g}x "
                         "goal does not apply")
            continue
        worst = min(r["equal_time_ratio"], r["equal_error_ratio"])
        status = "goal met" if worst >= GOAL else (f"goal NOT met, short by {GOAL / worst:.3g}x "
                                                   f"(needs >= {GOAL:g}x for both)")
        text = f"{ERROR_LABELS[metric]}: {status}: {ratios}"
        if flagged(summary["sgreflect"], metric):
            text += "; sgreflect's error is within the reference's noise, so these ratios are lower bounds"
        lines.append(text)
    return lines


# --- output: CSV, plots, images, report, page ---------------------------------------------------

def write_csv(runs, path):
    """Every run of every scene: ``COLUMNS``, then the ``pre_*`` columns any run has."""
    rows = [r for run in runs for r in run.rows]
    stats = sorted({k for r in rows for k in r if k.startswith(STAT_PREFIX)})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*COLUMNS, *stats])
        w.writeheader()
        w.writerows(rows)


def curves(run, sweep):
    """(label, rows, line style, annotate with values) for each curve of the scene's plot."""
    rows = run.rows
    sg = run.images["sgreflect"][2]
    sg_runs = [r for r in rows if r["method"] == "sgreflect" and r["spp"] == sg["spp"]]
    out = [("path md3 (spp)", [r for r in rows if r["method"] == "path"], "o-", True),
           ("path, equal time", [r for r in rows if r["method"] == "path_equal_time"], "X", False),
           ("VPL (count)", [r for r in rows if r["method"] == "vpl"], "s-", True)]
    probe = [r for r in rows if r["method"] == "sgreflect" and r["knob"] == "spp"]
    if probe:
        out.append(("sgreflect direct spp", [*probe, dict(sg, value=sg["spp"])], "v--", True))
    for knob, values in sweep.items():
        default = PROPERTIES[knob][1]
        ordered = sorted({*values, default}) if not isinstance(default, str) else \
            [default, *(v for v in values if v != default)]
        by_props = {r["properties"]: r for r in sg_runs}
        keys = [json.dumps(non_default({**dict(SWEEP[knob].needs), knob: v}), sort_keys=True)
                for v in ordered]
        knob_rows = [dict(by_props[k], value=v) for k, v in zip(keys, ordered) if k in by_props]
        if len(knob_rows) > 1:
            out.append((f"sgreflect {knob}", knob_rows,
                        "d" if isinstance(default, str) else "d-", True))
    out.append(("sgreflect defaults", [sg], "*", False))
    return out


def plot_scene(run, sweep, path):
    """PNG: error against warm time, log-log, one curve per method and knob; three panels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    floors = {"rel_mse": run.ref.noise_rel_mse, "ind_rel_l1": run.ref.noise_ind_rel_l1}
    for ax, metric in zip(axes, ("rel_mse", "ind_rel_l1", "flip")):
        for label, rows, style, annotate in curves(run, sweep):
            pts = [(r["time_s"], r[metric], r["value"]) for r in rows if r[metric] > 0]
            if not pts:
                continue
            ms = 14 if style == "*" else 5
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, ms=ms, lw=1, label=label)
            for x, y, v in pts if annotate else ():
                ax.annotate(str(v), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6)
        if metric in floors and floors[metric] > 0:
            ax.axhline(floors[metric], ls=":", color="grey", label="reference noise")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("warm time [s]")
        ax.set_title(ERROR_LABELS[metric], fontsize=10)
        ax.grid(True, which="both", alpha=0.2)
    axes[0].legend(fontsize=7, loc="lower left")
    w, h = run.size
    fig.suptitle(f"{run.name} ({w}x{h}): error against time; reference path md3, "
                 f"{run.ref.spp} spp", fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


PAGE_IMAGES = (("reference", "reference (path md3)"), ("sgreflect", "sgreflect (defaults)"),
               ("path_equal_time", "path md3, equal time"), ("vpl", "VPL"))


def write_images(run, folder):
    """PNGs for the page: each image (tone-mapped), its indirect part (+2 stops), its HDR-FLIP
    map and the absolute error of its indirect part (viridis; white = half the reference
    indirect's 99th percentile). Returns {name: caption}."""
    import matplotlib.image

    folder.mkdir(parents=True, exist_ok=True)
    ref_ind = run.ref.indirect.mean(axis=2)
    scale = 0.5 * max(float(np.percentile(ref_ind, 99)), 1e-12)
    shown = {"reference": (run.ref.image, run.ref.indirect, None), **run.images}
    captions = {}
    for name, title in PAGE_IMAGES:
        if name not in shown:
            continue
        img, ind, row = shown[name]
        image_io.write_png(folder / f"{name}.png", img)
        image_io.write_png(folder / f"{name}_indirect.png", ind, 2.0)
        if row is None:
            captions[name] = f"{title}<br>{run.ref.spp} spp"
            continue
        matplotlib.image.imsave(folder / f"{name}_flip.png", compare.flip_map(img, run.ref.image),
                                cmap="magma", vmin=0.0, vmax=1.0)
        matplotlib.image.imsave(folder / f"{name}_indirect_error.png",
                                np.abs(ind.mean(axis=2) - ref_ind), cmap="viridis", vmin=0.0,
                                vmax=scale)
        count = f" {row['value']}" if name == "vpl" else ""
        captions[name] = (f"{title}{count}<br>{row['spp']} spp, {row['time_s']:.3g} s<br>"
                          f"rel MSE {row['rel_mse']:.3g}, FLIP {row['flip']:.3f}<br>"
                          f"indirect L1 {row['ind_rel_l1']:.3g}, energy {row['ind_energy']:.3f}")
    return captions


def machine():
    """The machine in words: CPU, cores, Mitsuba variant, Dr.Jit's threads."""
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {os.cpu_count()} CPU threads, Mitsuba {mi.__version__} {mi.variant()}, "
            f"Dr.Jit {dr.__version__} ({dr.thread_count()} worker threads)")


def _g(x, fmt=".3g"):
    return "-" if x is None or x == "" else format(x, fmt)


def _settings_text(settings):
    res = "the scenes' own film" if settings.resolution is None else \
        f"{settings.resolution}x{settings.resolution}"
    sampler = settings.sampler or "each scene's own"
    return (f"{res}; reference path md3/md2 at {settings.ref_spp} spp (noise from "
            f"{settings.noise_passes} passes); path md3 at 1, 4, 16, ... spp up to "
            f"{settings.path_max_spp}; VPL counts {', '.join(map(str, settings.vpl_counts))}; "
            f"warm time = fastest of {settings.warm_renders} render(s) after the first; "
            f"sampler: {sampler} for every method, "
            "the scene's own for the reference")


def write_report(runs, settings, path, wall_s, command):
    """Markdown: how it ran, the per-scene ratios, the verdicts, and every run per scene."""
    lines = [
        "# sgreflect: accuracy against time", "",
        f"`{command}`, {datetime.date.today().isoformat()}, {wall_s:.0f} s in all, on {machine()}.",
        "", f"Settings: {_settings_text(settings)}.", "",
        "Reference: Mitsuba `path` max_depth=3 (indirect part: md3 - md2, same seeds); `path` "
        "rather than `ptracer`, whose relative MSE x time was 3.5-100x worse on these scenes. "
        "sgreflect: fresh integrator per run, direct pass at the spp of `compare.balanced_spp`. "
        "Ratios: on the path tracer's measured curve (log error against log time); "
        "equal-time ratio = path's error at sgreflect's time / sgreflect's error, equal-error "
        "ratio = path's time to sgreflect's error / sgreflect's time (> 1: sgreflect is better). "
        f"The goal on glossy caustics: both >= {GOAL:g}x.", "",
        "| scene | glossy caustics | sgreflect time [s] | error | sgreflect | path at equal time "
        "(interp.) | path equal-time run | equal-time ratio | equal-error ratio |",
        "|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        s = run.summary
        for metric in ERRORS:
            r = s["ratios"][metric]
            first = metric == ERRORS[0]
            lines.append(
                f"| {s['scene'] if first else ''} | {('yes' if s['glossy_caustics'] else 'no') if first else ''} "
                f"| {_g(s['sgreflect']['time_s']) if first else ''} | {ERROR_LABELS[metric]} "
                f"| {_g(s['sgreflect'][metric])} | {_g(r['path_error_at_equal_time'])} "
                f"| {_g(s['path_equal_time'][metric])} "
                f"| {ratio_text(r['equal_time_ratio'], r['equal_time_how'])} "
                f"| {ratio_text(r['equal_error_ratio'], r['equal_error_how'])} |")
    lines += ["", "## Verdicts", ""]
    for run in runs:
        lines += [f"- **{run.name}**: " + "; ".join(run.summary["verdict"])]
    for run in runs:
        s = run.summary
        w, h = run.size
        lines += ["", f"## {run.name} ({w}x{h})", "",
                  f"Reference: {run.ref.spp} spp, {run.ref.time_s:.1f} s when computed; noise floor "
                  f"rel MSE {run.ref.noise_rel_mse:.3g}, indirect rel L1 {run.ref.noise_ind_rel_l1:.3g}. "
                  + (f"sgreflect's {run.direct_note}. " if run.direct_note else "")
                  + f"![plot](plots/{run.name}.png)", ""]
        if s["vpl"]:
            v = s["vpl"]
            lines += [f"VPL baseline at {s['vpl_count']} VPLs: {v['time_s']:.3g} s, rel MSE "
                      f"{v['rel_mse']:.3g}, indirect rel L1 {v['ind_rel_l1']:.3g}, energy "
                      f"{v['ind_energy']:.3f}, FLIP {v['flip']:.3f}.", ""]
        lines += ["| method | knob | value | spp | time [s] | extra [s] | rel MSE | rel MSE vs truth "
                  "| ind. rel L1 | ind. energy | FLIP | within ref. noise |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in run.rows:
            lines.append(f"| {r['method']} | {r['knob']} | {r['value']} | {r['spp']} "
                         f"| {r['time_s']:.3g} | {r['extra_s']:.3g} | {r['rel_mse']:.3g} "
                         f"| {r['rel_mse_vs_truth']:.3g} | {r['ind_rel_l1']:.3g} | {r['ind_energy']:.3f} "
                         f"| {r['flip']:.4f} | {r['below_reference_noise']} |")
    path.write_text("\n".join(lines) + "\n")


def write_html(runs, captions, path, wall_s, command):
    """A static page: per scene the verdicts, the plot and the images side by side with their
    error maps (the PNGs of ``write_images``)."""
    esc = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>sgreflect benchmark</title>",
             "<style>body{font-family:sans-serif;max-width:1400px;margin:1em auto}"
             "td{vertical-align:top;text-align:center;font-size:12px;padding:4px}"
             "img.px{width:224px;image-rendering:pixelated}img.plot{max-width:100%}</style>",
             "</head><body><h1>sgreflect: accuracy against time</h1>",
             f"<p><code>{esc(command)}</code>, {datetime.date.today().isoformat()}, {wall_s:.0f} s, "
             f"{esc(machine())}. Details: <a href='report.md'>report.md</a>, "
             "<a href='runs.csv'>runs.csv</a>.</p>",
             "<p>Rows: the image; its indirect part (+2 stops); HDR-FLIP against the reference "
             "(magma, 0 to 1); absolute error of the indirect part (viridis, bright = half the "
             "reference indirect's 99th percentile).</p>"]
    for run in runs:
        names = [n for n, _ in PAGE_IMAGES if n in captions[run.name]]
        parts.append(f"<h2 id='{esc(run.name)}'>{esc(run.name)}</h2><ul>")
        parts += [f"<li>{esc(v)}</li>" for v in run.summary["verdict"]]
        parts.append(f"</ul><img class='plot' src='plots/{esc(run.name)}.png'><table><tr>")
        parts += [f"<td>{captions[run.name][n]}</td>" for n in names]
        for suffix in ("", "_indirect", "_flip", "_indirect_error"):
            parts.append("</tr><tr>")
            for n in names:
                file = Path("images") / run.name / f"{n}{suffix}.png"
                exists = (path.parent / file).is_file()
                parts.append(f"<td><img class='px' src='{esc(file.as_posix())}'></td>" if exists
                             else "<td>-</td>")
        parts.append("</tr></table>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts) + "\n")


# --- the whole benchmark -----------------------------------------------------------------------

def resolve_scenes(scenes=None):
    """Scene files: every ``scenes/*.xml`` when None, else each name as a path or a shipped
    scene's name (with or without .xml)."""
    if not scenes:
        return sorted(SCENES_DIR.glob("*.xml"))
    out = []
    for s in scenes:
        p = Path(s)
        if not p.is_file():
            p = SCENES_DIR / (s if s.endswith(".xml") else f"{s}.xml")
        if not p.is_file():
            raise FileNotFoundError(f"scene not found: {s} (neither a file nor in {SCENES_DIR})")
        out.append(p)
    return out


@dataclass
class BenchResult:
    """What ``run`` measured and wrote."""
    runs: list
    out_dir: Path
    wall_s: float


def run(scenes=None, settings=QUICK, out_dir="out/bench_quick", cache_dir=".cache/references",
        progress=True, command="sgreflect bench"):
    """Benchmark ``scenes`` (default: every shipped scene) and write the CSV, plots, images,
    ``summary.json``, ``report.md`` and ``index.html`` into ``out_dir``, again after each scene
    (a long run stopped early leaves the scenes it finished). ``cache_dir``: the reference
    cache (None: no cache); ``command``: how it was called, for the report."""
    t0 = time.perf_counter()
    scene_paths = resolve_scenes(scenes)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = logging.getLogger("sgreflect")
    level = log.level
    log.setLevel(logging.WARNING)         # one pre-render report per run would drown the bars
    runs, captions = [], {}
    try:
        for p in scene_paths:
            r = bench_scene(p, settings, cache_dir, progress)
            runs.append(r)
            plot_scene(r, settings.sweep, out_dir / "plots" / f"{r.name}.png")
            captions[r.name] = write_images(r, out_dir / "images" / r.name)
            write_results(runs, captions, settings, out_dir, time.perf_counter() - t0, command)
    finally:
        log.setLevel(level)
    return BenchResult(runs, out_dir, time.perf_counter() - t0)


def write_results(runs, captions, settings, out_dir, wall_s, command):
    """``runs.csv``, ``summary.json``, ``report.md`` and ``index.html`` of the scenes in ``runs``."""
    write_csv(runs, out_dir / "runs.csv")
    (out_dir / "summary.json").write_text(json.dumps(
        dict(command=command, machine=machine(), wall_s=wall_s, settings=asdict(settings),
             scenes=[r.summary for r in runs]), indent=1, default=str))
    write_report(runs, settings, out_dir / "report.md", wall_s, command)
    write_html(runs, captions, out_dir / "index.html", wall_s, command)


def bench(quick=False, scenes=None, out_dir=None, cache_dir=".cache/references", balance=True,
          command="sgreflect bench", ref_spp=None, sampler=compare.DEFAULT_SAMPLER, knobs=None):
    """``run`` in QUICK or FULL mode (output by default in out/bench_quick or out/bench), with
    the mode's reference spp unless ``ref_spp`` is given, ``sampler`` for the methods (None:
    the scene's) and the mode's sweep cut down to ``knobs`` where given (``with_knobs``), then
    print each scene's verdicts and where the results are. Returns the ``BenchResult``."""
    settings = replace(QUICK if quick else FULL, balance=balance, sampler=sampler)
    if knobs is not None:
        settings = with_knobs(settings, knobs)
    if ref_spp is not None:
        settings = replace(settings, ref_spp=int(ref_spp))
    out_dir = out_dir or Path("out") / ("bench_quick" if quick else "bench")
    res = run(scenes, settings, out_dir, cache_dir, command=command)
    for r in res.runs:
        print(f"{r.name}: " + "; ".join(r.summary["verdict"]))
    print(f"[sgreflect] {res.wall_s:.0f} s; wrote runs.csv, summary.json, report.md, index.html, "
          f"plots/ and images/ into {out_dir}")
    return res
