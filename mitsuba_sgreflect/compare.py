"""Side by side against Mitsuba's path tracer: error metrics, cached references, equal-time runs.

Conventions: images are linear HDR float32 numpy arrays (H, W, 3); times are wall-clock seconds
measured after ``dr.eval`` + ``dr.sync_thread``. The reference is Mitsuba's ``path`` at
``max_depth=3`` (direct + one bounce); its indirect part is ``path`` md3 − md2 rendered with the
same seeds (so the two share their camera paths and the difference is non-negative).

The compared methods render with a stratified sampler, ``multijitter`` by default, in place of
the scene's (``load_scene``): on the shipped scenes it cut the path tracer's relative MSE at
equal spp 3-10x against Mitsuba's default ``independent`` and the noise of sgreflect's direct
pass 20-50x, so a comparison with ``independent`` understates the path tracer. A stratified
sampler stratifies the samples of one render, so the path tracer renders all of its spp at once
where it can (``pass_counts``). The cached reference keeps the scene's own sampler: its noise
floor is measured with it.

The reference's own noise adds its variance to every image's relative MSE against it (the
image's error and the reference's noise are independent). Its **noise floor** is estimated from
the variance of seeded passes (``measured_reference``), and the relative MSE **against the truth**
is the relative MSE less that floor (``error_vs_truth``), not resolved below TRUTH_RESOLUTION of
it; ``tests/test_bench.py`` checks that two references of different spp give the same estimate.

FLIP is HDR-FLIP (``flip_evaluator``) on the linear images, with the exposure range that FLIP
derives from the reference, so that every method in one comparison is judged on the same scale.
"""
import hashlib
import json
import math
import re
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import drjit as dr
import flip_evaluator
import mitsuba as mi
import numpy as np
from tqdm import tqdm

from . import image_io

REF_SEED = 1_000_000   # reference passes use seeds REF_SEED, REF_SEED + 1, ...
EQUAL_TIME_SEED = 2_000_000   # equal-time path render: independent of the reference's samples
REF_PASS_SPP = 256     # the reference's passes (``reference``) and its noise passes (``measured_reference``)
NOISE_PASSES = 16      # passes the reference's noise floor is estimated from
TRUTH_RESOLUTION = 0.1   # a rel MSE against the truth below this share of the noise floor: unresolved
MAX_RENDER_SAMPLES = 2 ** 28   # samples (pixels x spp) per render call; more are split into passes
SAMPLERS = ("independent", "stratified", "multijitter", "orthogonal", "ldsampler")
DEFAULT_SAMPLER = "multijitter"
EQUAL_TIME_TOLERANCE = 0.1   # an equal-time render further than this share off its target is redone


# --- metrics ---------------------------------------------------------------------------------

def _pair(img, ref):
    img, ref = np.asarray(img, np.float64), np.asarray(ref, np.float64)
    if img.shape != ref.shape:
        raise ValueError(f"image shape {img.shape} differs from reference shape {ref.shape}")
    return img, ref


def relative_squared_error(img, ref, eps=0.01):
    """(img − ref)² / (ref² + eps) per pixel and channel."""
    img, ref = _pair(img, ref)
    return (img - ref) ** 2 / (ref ** 2 + eps)


def relative_mse(img, ref, eps=0.01):
    """mean((img − ref)² / (ref² + eps)) over all pixels and channels."""
    return float(np.mean(relative_squared_error(img, ref, eps)))


def relative_l1(img, ref):
    """Σ|img − ref| / Σ|ref| (0 for identical images)."""
    img, ref = _pair(img, ref)
    return float(np.abs(img - ref).sum() / np.abs(ref).sum())


def energy_ratio(img, ref):
    """Σimg / Σref (1 when the total energy matches)."""
    img, ref = _pair(img, ref)
    return float(img.sum() / ref.sum())


def flip_map(img, ref):
    """Per-pixel HDR-FLIP error (H, W) in [0, 1] of linear ``img`` against linear ``ref``."""
    img, ref = _pair(img, ref)
    err, _, _ = flip_evaluator.evaluate(np.maximum(ref, 0).astype(np.float32),
                                        np.maximum(img, 0).astype(np.float32), "HDR",
                                        applyMagma=False, computeMeanError=False)
    return np.asarray(err, np.float32).reshape(ref.shape[:2])


def flip(img, ref):
    """Mean HDR-FLIP error of linear ``img`` against linear ``ref`` (0 = identical)."""
    return float(np.mean(flip_map(img, ref)))


# --- scenes and timed renders ----------------------------------------------------------------

def load_scene(scene_path, params=None, sampler=None):
    """``mi.load_file`` with XML substitutions ``params`` ({name: value}, e.g. {'resx': 64}), on
    one thread: twice in two sessions of repeated loads Mitsuba 3.9's parallel loader failed with
    "failed to instantiate bsdf plugin of type roughconductor: basic_string::_M_create", and
    did not when run again (its loader's races under repeated loads: mitsuba3 issue #849, where
    ``parallel=False`` is the maintainers' workaround). The shipped scenes load in well under a
    second either way.

    ``sampler``: one of SAMPLERS to replace every sensor's sampler with (``with_sampler``), its
    files found beside the scene file as ``mi.load_file`` finds them; None keeps the scene's."""
    scene_path = Path(scene_path)
    if not scene_path.is_file():
        raise FileNotFoundError(f"scene file not found: {scene_path}")
    kwargs = {k: str(v) for k, v in (params or {}).items()}
    if sampler is None:
        return mi.load_file(str(scene_path), parallel=False, **kwargs)
    text = with_sampler(scene_path.read_text(), sampler, scene_path)
    resolver = mi.file_resolver()
    saved = list(resolver)
    resolver.prepend(str(scene_path.resolve().parent))
    try:
        return mi.load_string(text, parallel=False, **kwargs)
    finally:
        resolver.clear()
        for folder in saved:
            resolver.append(folder)


def with_sampler(xml_text, sampler, name="scene"):
    """The scene XML ``xml_text`` with each ``<sensor>``'s sampler replaced by a ``sampler`` of
    the same ``sample_count`` and ``seed`` (a sensor without a sampler gets one with Mitsuba's
    default count). ``name``: the scene, for the error where a sensor cannot be reached (none in
    the file itself, e.g. one in an ``<include>``)."""
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler '{sampler}'; choose one of {', '.join(SAMPLERS)}")
    root = ET.fromstring(xml_text)
    sensors = list(root.iter("sensor"))
    if not sensors:
        raise ValueError(f"{name}: no <sensor> in the scene file itself, so its sampler cannot be "
                         f"replaced by '{sampler}' (keep the scene's own sampler instead)")
    for sensor in sensors:
        new = ET.Element("sampler", type=sampler)
        old = sensor.find("sampler")
        if old is None:
            sensor.append(new)
            continue
        new.extend(c for c in old if c.get("name") in ("sample_count", "seed"))
        sensor[list(sensor).index(old)] = new
    return ET.tostring(root, encoding="unicode")


def rendered_spp(scene, spp):
    """The spp the scene's sampler renders when asked for ``spp`` (stratified samplers round it,
    e.g. ``multijitter`` 2048 to 45 x 46 = 2070), found on a copy of it without its warning."""
    logger = mi.logger()
    level = logger.log_level()
    logger.set_log_level(mi.LogLevel.Error)
    try:
        sampler = scene.sensors()[0].sampler().clone()
        sampler.set_sample_count(int(spp))
        return int(sampler.sample_count())
    finally:
        logger.set_log_level(level)


def film_size(scene):
    """(width, height) in pixels of the scene's first sensor."""
    return tuple(int(v) for v in scene.sensors()[0].film().crop_size())


@dataclass
class Render:
    """One rendered image, its spp and its wall time ``time_s`` (see the function that made it)."""
    image: np.ndarray
    spp: int
    time_s: float
    cached: bool = False
    counts: tuple = ()     # the spp of each pass, where it was rendered in passes


def timed_render(scene, integrator=None, spp=0, seed=0):
    """Render and return (image as numpy, seconds); the clock stops after the kernels finished."""
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    seconds = time.perf_counter() - t0
    return image_io.as_rgb(img), seconds


def direct_pass(scene, properties, spp):
    """sgreflect's direct pass alone (numpy): the integrator of these properties with
    ``indirect: false``, at `spp` and seed 0. It is the same seeded Monte Carlo as the direct
    pass inside that integrator's image at seed 0, so that image minus it is exactly its
    indirect part."""
    return timed_render(scene, mi.load_dict({**properties, "indirect": False}), spp=spp)[0]


def scene_spp(scene):
    """Samples per pixel of the scene's own sampler."""
    return int(scene.sensors()[0].sampler().sample_count())


def pass_counts(scene, spp):
    """At least ``spp`` split into the fewest equal passes of at most MAX_RENDER_SAMPLES samples
    over the scene's film, each a count its sampler renders as it is (``rendered_spp``): a
    stratified sampler stratifies the samples of one render, and compiles a kernel per spp, so
    that passes of one size share theirs."""
    per = max(1, MAX_RENDER_SAMPLES // int(np.prod(film_size(scene))))
    passes = -(-int(spp) // per)
    return [rendered_spp(scene, -(-int(spp) // passes))] * passes


def render_passes(scene, integrator, counts, seed, desc=None):
    """Average of renders with ``counts[i]`` spp and seeds ``seed + i``, weighted by spp.
    Returns (image, total seconds); ``desc`` shows a tqdm progress bar."""
    acc, total = 0.0, 0.0
    for i, n in enumerate(tqdm(counts, desc=desc, unit="pass", disable=desc is None, leave=False)):
        img, seconds = timed_render(scene, integrator, spp=n, seed=seed + i)
        acc = acc + img.astype(np.float64) * (n / sum(counts))
        total += seconds
    return np.asarray(acc, np.float32), total


# --- cached references -----------------------------------------------------------------------

def referenced_files(scene_path, params=None):
    """Files the scene XML names by filename (PLY, OBJ, textures, includes) that exist on disk."""
    scene_path = Path(scene_path)
    root = ET.parse(scene_path).getroot()
    subst = {e.get("name"): e.get("value") for e in root.iter("default")}
    subst.update({k: str(v) for k, v in (params or {}).items()})
    files = []
    for e in root.iter():
        name = e.get("filename") if e.get("filename") is not None else (
            e.get("value") if e.get("name") == "filename" else None)
        if name is None:
            continue
        name = re.sub(r"\$(\w+)", lambda m: subst.get(m.group(1), m.group(0)), name)
        path = (scene_path.parent / name).resolve()
        if path.is_file():
            files.append(path)
    return sorted(set(files))


def cache_key(scene_path, spp, max_depth, resolution, params=None):
    """Hex digest over the scene bytes, its referenced files, substitutions, resolution, spp,
    max_depth, Mitsuba version and variant."""
    h = hashlib.sha256()
    h.update(Path(scene_path).read_bytes())
    for f in referenced_files(scene_path, params):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    meta = dict(params=sorted((k, str(v)) for k, v in (params or {}).items()),
                resolution=list(resolution), spp=int(spp), max_depth=int(max_depth),
                mitsuba=mi.__version__, variant=mi.variant())
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


def reference(scene_path, spp, max_depth, cache_dir, params=None, pass_spp=REF_PASS_SPP, progress=True):
    """Mitsuba ``path`` render at ``max_depth`` and ``spp``, averaged over seeded passes of at most
    ``pass_spp`` (seeds REF_SEED + i), cached in ``cache_dir`` as EXR + JSON (None: no cache).

    Returns a ``Render`` whose ``time_s`` is the total render time (compilation included), as
    measured when it was first computed; ``cached`` says whether it came from disk.
    """
    scene = load_scene(scene_path, params)
    resolution = film_size(scene)
    stem = f"{Path(scene_path).stem}_md{max_depth}_spp{spp}"
    exr = meta_file = None
    if cache_dir is not None:
        key = cache_key(scene_path, spp, max_depth, resolution, params)[:20]
        exr = Path(cache_dir) / f"{stem}_{key}.exr"
        meta_file = exr.with_suffix(".json")
        if exr.is_file() and meta_file.is_file():
            meta = json.loads(meta_file.read_text())
            return Render(image_io.read_exr(exr), spp, meta["time_s"], cached=True)
    integrator = mi.load_dict({"type": "path", "max_depth": int(max_depth)})
    counts = [pass_spp] * (spp // pass_spp) + ([spp % pass_spp] if spp % pass_spp else [])
    img, total = render_passes(scene, integrator, counts, REF_SEED,
                               f"reference {stem}" if progress else None)
    result = Render(img, spp, total)
    if exr is not None:
        image_io.write_exr(exr, result.image)
        meta_file.write_text(json.dumps(dict(scene=str(scene_path), spp=spp, max_depth=max_depth,
                                             resolution=list(resolution), time_s=total,
                                             params={k: str(v) for k, v in (params or {}).items()},
                                             mitsuba=mi.__version__, variant=mi.variant()), indent=1))
    return result


# --- the reference and its noise -------------------------------------------------------------

@dataclass
class Reference:
    """``path`` md3 (``image``), md2 (``direct``) and the indirect part md3 - md2 (all (H, W, 3)),
    with their noise floors: the errors a perfect image would show against this reference."""
    image: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    spp: int
    time_s: float             # md3 + md2 render time when first computed
    cached: bool
    noise_rel_mse: float      # relative MSE of this reference against the truth (expected)
    noise_ind_rel_l1: float   # relative L1 of its indirect part against the truth (expected)


def measured_reference(scene_path, spp, cache_dir, params=None, passes=NOISE_PASSES, progress=True):
    """The cached references md3 and md2 at ``spp`` (``reference``) and their noise floors,
    estimated from ``passes`` passes of min(REF_PASS_SPP, spp // passes) spp with seeds REF_SEED + i
    (the reference's own first passes where they have REF_PASS_SPP spp), cached beside them as
    ``<scene>_md3_spp<N>_noise<K>x<M>_<key>.json``. Returns a ``Reference``."""
    ref3 = reference(scene_path, spp, 3, cache_dir, params, progress=progress)
    ref2 = reference(scene_path, spp, 2, cache_dir, params, progress=progress)
    indirect = ref3.image - ref2.image
    pass_spp = max(1, min(REF_PASS_SPP, spp // passes))
    noise_file = None
    if cache_dir is not None:
        h, w = ref3.image.shape[:2]              # the film's size, as ``reference`` keyed it
        key = cache_key(scene_path, spp, 3, (w, h), params)[:20]
        noise_file = Path(cache_dir) / f"{Path(scene_path).stem}_md3_spp{spp}_noise{passes}x{pass_spp}_{key}.json"
    if noise_file is not None and noise_file.is_file():
        noise = json.loads(noise_file.read_text())
    else:
        noise = _reference_noise(scene_path, params, spp, passes, pass_spp, ref3.image, indirect)
        if noise_file is not None:
            noise_file.write_text(json.dumps(noise, indent=1))
    return Reference(ref3.image, ref2.image, indirect, spp, ref3.time_s + ref2.time_s, ref3.cached and ref2.cached,
                     noise["noise_rel_mse"], noise["noise_ind_rel_l1"])


def _reference_noise(scene_path, params, spp, passes, pass_spp, image, indirect):
    """Noise floors of a ``spp`` reference: the variance over ``passes`` seeded passes of
    ``pass_spp`` (md3 and md3 - md2), times pass_spp / spp, against ``image`` / ``indirect``."""
    scene = load_scene(scene_path, params)
    path3, path2 = (mi.load_dict({"type": "path", "max_depth": d}) for d in (3, 2))
    sums = np.zeros((2, 2) + image.shape)           # [md3, indirect] x [sum, sum of squares]
    t0 = time.perf_counter()
    for i in range(passes):
        img3, _ = timed_render(scene, path3, spp=pass_spp, seed=REF_SEED + i)
        img2, _ = timed_render(scene, path2, spp=pass_spp, seed=REF_SEED + i)
        for j, x in enumerate((img3.astype(np.float64), (img3 - img2).astype(np.float64))):
            sums[j, 0] += x
            sums[j, 1] += x * x
    sigma = np.sqrt(np.maximum((sums[:, 1] - sums[:, 0] ** 2 / passes) / (passes - 1), 0.0)
                    * (pass_spp / spp))           # per-pixel standard deviation of the reference
    # An image off by one sigma everywhere has the expected relative MSE; |N(0, s)| = sqrt(2/pi) s.
    return dict(noise_rel_mse=relative_mse(image + sigma[0], image),
                noise_ind_rel_l1=math.sqrt(2 / math.pi) * relative_l1(indirect + sigma[1], indirect),
                passes=passes, pass_spp=pass_spp, spp=spp, seconds=time.perf_counter() - t0,
                mitsuba=mi.__version__, variant=mi.variant())


def error_vs_truth(rel_mse, noise_rel_mse):
    """The relative MSE against the truth of an image whose relative MSE against the reference
    is ``rel_mse``: that less the reference's noise floor (the image's error and the reference's
    noise are independent, so their variances add), and at least TRUTH_RESOLUTION of the floor
    (below it the floor's estimate does not resolve it)."""
    return max(rel_mse - noise_rel_mse, TRUTH_RESOLUTION * noise_rel_mse)


def resolved(rel_mse, noise_rel_mse):
    """Whether ``error_vs_truth`` resolves this relative MSE (is not its lower clamp)."""
    return rel_mse - noise_rel_mse >= TRUTH_RESOLUTION * noise_rel_mse


# --- the comparison --------------------------------------------------------------------------

def equal_time_render(scene, integrator, target_s, probe_spp=16, tries=3):
    """Render with ``integrator`` for about ``target_s`` seconds (warm), all its spp at once
    where ``pass_counts`` allows (seeds EQUAL_TIME_SEED + i), so that a stratified sampler is at
    its best. The spp comes from the time per spp of the timed render before, the first from
    one of ``probe_spp``; each spp is rendered once untimed first (a stratified sampler
    compiles a kernel per spp: ``multijitter``'s took 0.6-0.9 s on a 32x32 film), and up to
    ``tries`` until one is within EQUAL_TIME_TOLERANCE of the target. Returns the ``Render``
    nearest the target, with its pass counts."""
    timed_render(scene, integrator, spp=probe_spp, seed=EQUAL_TIME_SEED)   # compile
    spp, seconds = probe_spp, timed_render(scene, integrator, spp=probe_spp, seed=EQUAL_TIME_SEED)[1]
    best = None
    for _ in range(tries):
        counts = pass_counts(scene, max(1, round(target_s * spp / max(seconds, 1e-9))))
        timed_render(scene, integrator, spp=counts[0], seed=EQUAL_TIME_SEED)     # compile
        img, seconds = render_passes(scene, integrator, counts, EQUAL_TIME_SEED)
        spp = sum(counts)
        if best is None or abs(seconds - target_s) < abs(best.time_s - target_s):
            best = Render(img, spp, seconds, counts=tuple(counts))
        if abs(seconds - target_s) <= EQUAL_TIME_TOLERANCE * target_s:
            break
    return best


@dataclass
class Comparison:
    """Result of ``compare``: images (name -> (H, W, 3) linear), renders and metrics per method."""
    scene: str
    resolution: tuple
    own: str = "sgreflect"   # image name of the scene's own integrator
    images: dict = field(default_factory=dict)
    rows: list = field(default_factory=list)   # reference, own integrator, equal-time path
    notes: list = field(default_factory=list)  # warnings printed under the table
    noise_rel_mse: float = None                # the reference's noise floor (``measured_reference``)
    sampler: str = None                        # the compared renders' sampler (its class name)

    COLUMNS = (("method", "{}"), ("spp", "{:d}"), ("time_s", "{:.3f}"), ("compile_s", "{:.3f}"),
               ("rel_mse", "{:.3e}"), ("rel_mse_vs_truth", "{:.3e}"), ("flip", "{:.4f}"),
               ("ind_rel_l1", "{:.4f}"), ("ind_energy", "{:.4f}"))
    HEADERS = ("method", "spp", "time [s]", "compile [s]", "rel MSE", "vs truth", "FLIP",
               "ind. rel L1", "ind. energy")

    def table(self):
        """The metrics as an aligned text table (``-`` where a value does not apply)."""
        cells = [list(self.HEADERS)]
        for row in self.rows:
            cells.append([fmt.format(row[k]) if row.get(k) is not None else "-"
                          for k, fmt in self.COLUMNS])
        widths = [max(len(r[i]) for r in cells) for i in range(len(self.HEADERS))]
        lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                           for i, (c, w) in enumerate(zip(r, widths))) for r in cells]
        lines.insert(1, "-" * len(lines[0]))
        w, h = self.resolution
        return "\n".join([f"{self.scene}  ({w}x{h})", *lines, *(f"note: {n}" for n in self.notes)])

    def save(self, out_dir, exposure=0.0):
        """Write every image as EXR, ``comparison.png``, ``table.txt`` and ``metrics.json``."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, img in self.images.items():
            image_io.write_exr(out_dir / f"{name}.exr", img)
        (out_dir / "table.txt").write_text(self.table() + "\n")
        (out_dir / "metrics.json").write_text(json.dumps(
            dict(scene=self.scene, resolution=list(self.resolution), sampler=self.sampler,
                 ref_noise_rel_mse=self.noise_rel_mse, rows=self.rows), indent=1))
        comparison_figure(self, out_dir / "comparison.png", exposure)
        return out_dir


def metrics(img, ref, ind=None, ref_ind=None, noise_rel_mse=None):
    """Relative MSE and FLIP of the full image, and its relative MSE against the truth where the
    reference's noise floor ``noise_rel_mse`` is given (``error_vs_truth``); relative L1 and
    energy ratio of the indirect part where given (``ind`` against ``ref_ind``)."""
    m = dict(rel_mse=relative_mse(img, ref), flip=flip(img, ref))
    if noise_rel_mse is not None:
        m["rel_mse_vs_truth"] = error_vs_truth(m["rel_mse"], noise_rel_mse)
    if ind is not None:
        m.update(ind_rel_l1=relative_l1(ind, ref_ind), ind_energy=energy_ratio(ind, ref_ind))
    return m


def direct_noise(scene, integ, spp, ref):
    """Warm time [s] of sgreflect's direct pass (``integ`` with ``indirect: false``) at ``spp``,
    and the relative MSE its Monte Carlo noise adds at that spp, normalised as ``relative_mse``
    against ``ref``: half the mean squared difference of two renders with seeds 0 and 1."""
    direct = mi.load_dict({**integ.properties(), "indirect": False})
    timed_render(scene, direct, spp=spp)                       # compile
    first, seconds = timed_render(scene, direct, spp=spp, seed=0)
    second, _ = timed_render(scene, direct, spp=spp, seed=1)
    ref = np.asarray(ref, np.float64)
    return seconds, relative_mse(ref + first - second, ref) / 2    # (first - second)² over ref² + eps


def balanced_spp(scene, integ, spp, probe_s, indirect_rel_mse, ref, max_factor=64):
    """spp for sgreflect's direct pass at which its time x full-image error is lowest, and a note.

    ``probe_s``: the warm time of sgreflect's image at ``spp``. The indirect pass is noise-free
    and costs T_i = ``probe_s`` minus the direct pass's time at ``spp``; the direct pass is
    Mitsuba's Monte Carlo: at n spp it costs about t n / spp and adds V spp / n to the relative
    MSE (t and V from ``direct_noise`` at ``spp``). The product (T_i + t n / spp)(E_i + V spp / n)
    is lowest at n = spp sqrt(T_i V / (t E_i)), where the direct pass's share of the time equals
    its share of the error. E_i is ``indirect_rel_mse``, the indirect part's relative MSE against
    the reference (the one number the choice takes from it). Rounded to a power of two times
    ``spp``, between ``spp`` and ``max_factor`` times it.
    """
    direct_s, noise = direct_noise(scene, integ, spp, ref)
    indirect_s = max(probe_s - direct_s, 1e-6)
    best = np.sqrt(indirect_s * noise / (max(direct_s, 1e-6) * max(indirect_rel_mse, 1e-30)))
    factor = 2 ** int(np.clip(np.round(np.log2(max(best, 1e-30))), 0, np.log2(max_factor)))
    note = (f"direct pass at {spp * factor} spp: at {spp} spp it took {direct_s:.3f} s and added "
            f"{noise:.2e} to the rel MSE, the indirect pass {indirect_s:.3f} s and {indirect_rel_mse:.2e}")
    return int(spp * factor), note


def compare(scene_path, ref_spp=1024, params=None, cache_dir=None, progress=True, balance=True,
            sampler=DEFAULT_SAMPLER):
    """Render ``scene_path`` with its own integrator and with Mitsuba's ``path`` and measure both.

    Steps: references ``path`` md3 and md2 at ``ref_spp`` and their noise floor (cached, see
    ``measured_reference``; every rel MSE is given against the truth as well, ``error_vs_truth``,
    and the note under the table says what the reference's noise does to the ratio); the
    scene's integrator at its spp (compile); when it is sgreflect (has ``properties()``) and
    with ``balance``, once more (its indirect part: the image minus its direct pass, the same
    seeded Monte Carlo) to choose the direct pass's spp from ``balanced_spp`` instead of the
    scene's (its note goes under the table); sgreflect's direct pass alone at that spp (which
    also compiles the kernel a stratified sampler has per spp), then the scene's integrator at
    that spp (warm timing; its indirect part, as before, for the indirect metrics: the cut's
    threshold counts the direct light where the image holds it, so the indirect light alone
    would be another image); ``path`` md3 (and md2 with the same seeds, for its indirect part) for the warm
    sgreflect time (``equal_time_render``).
    ``params`` are XML substitutions; ``sampler`` replaces the scene's sampler for both methods
    (``load_scene``; None keeps it), not for the reference. Returns a ``Comparison``.
    """
    scene = load_scene(scene_path, params, sampler)
    integ = scene.integrator()
    if integ is None:
        raise ValueError(f"{scene_path} has no <integrator>")
    spp = scene_spp(scene)
    steps = tqdm(total=4, desc="compare", unit="step", disable=not progress, leave=False)

    ref = measured_reference(scene_path, ref_spp, cache_dir, params, progress=progress)
    steps.update()

    has_props = hasattr(integ, "properties")
    own_name = "sgreflect" if has_props else f"scene integrator ({integ.class_name()})"
    own_ind, notes = None, []
    if sampler is not None:
        notes.append(f"{own_name} and the path tracer render with Mitsuba's '{sampler}' sampler in place of "
                     "the scene's own (the reference keeps the scene's)")
    _, first_s = timed_render(scene, spp=spp)                  # compile (and pre-render)
    compile_s, own_direct = None, None
    if has_props:
        if balance:
            probe, probe_s = timed_render(scene, spp=spp)      # the indirect pass and a direct pass at spp
            compile_s = first_s - probe_s
            probe_ind = probe - direct_pass(scene, integ.properties(), spp)
            balanced, note = balanced_spp(scene, integ, spp, probe_s,
                                          relative_mse(ref.direct + probe_ind, ref.image), ref.image)
            notes.append(note)
            spp = rendered_spp(scene, balanced)
        # sgreflect's direct pass alone, for its indirect part below; before the timed render,
        # it compiles the kernel that a stratified sampler has for each spp
        own_direct = direct_pass(scene, integ.properties(), spp)
    own, warm_s = timed_render(scene, spp=spp)
    if has_props:
        own_ind = own - own_direct
    steps.update()

    path3 = mi.load_dict({"type": "path", "max_depth": 3})
    eq = equal_time_render(scene, path3, warm_s)
    eq3, eq_spp = eq.image, eq.spp
    steps.update()
    eq2, _ = render_passes(scene, mi.load_dict({"type": "path", "max_depth": 2}), eq.counts, EQUAL_TIME_SEED)
    eq_ind = eq3 - eq2

    res = Comparison(str(scene_path), film_size(scene), "sgreflect" if has_props else "scene_integrator",
                     notes=notes, sampler=scene.sensors()[0].sampler().class_name())
    res.images = {"reference": ref.image, "reference_md2": ref.direct,
                  "reference_indirect": ref.indirect, res.own: own,
                  "path_equal_time": eq3, "path_equal_time_indirect": eq_ind}
    if own_ind is not None:
        res.images["sgreflect_indirect"] = own_ind
    res.rows = [
        dict(method=f"reference path md3 + md2{' (cached)' if ref.cached else ''}", spp=ref_spp,
             time_s=ref.time_s),
        dict(method=own_name, spp=spp, time_s=warm_s,
             compile_s=max(first_s - warm_s if compile_s is None else compile_s, 0.0),
             **metrics(own, ref.image, own_ind, ref.indirect, ref.noise_rel_mse)),
        dict(method="path md3, equal time", spp=eq_spp, time_s=eq.time_s,
             **metrics(eq3, ref.image, eq_ind, ref.indirect, ref.noise_rel_mse)),
    ]
    res.noise_rel_mse = ref.noise_rel_mse
    res.notes.append(truth_note(res.rows[1], res.rows[2], ref.noise_rel_mse))
    if eq_spp > ref_spp / 4:
        res.notes.append(f"the equal-time path render ({eq_spp} spp) is not much less noisy than "
                         f"the reference ({ref_spp} spp): raise the reference spp to trust its errors")
    steps.update()
    steps.close()
    return res


def truth_note(own, path, noise_rel_mse):
    """The line under ``compare``'s table on the reference's noise: its floor, and the path
    tracer's rel MSE over the own integrator's, as measured and against the truth (rows with
    ``rel_mse`` and ``rel_mse_vs_truth``)."""
    text = (f"the reference's noise floor (the rel MSE a perfect image would show) is {noise_rel_mse:.2e}; "
            f"path / {own['method']}, rel MSE at equal time: {path['rel_mse'] / own['rel_mse']:.2f}x measured")
    if not resolved(own["rel_mse"], noise_rel_mse):
        return (text + f", against the truth at least {path['rel_mse_vs_truth'] / own['rel_mse_vs_truth']:.2f}x "
                "(the image's error is within the reference's noise: raise the reference spp to resolve it)")
    return text + f", {path['rel_mse_vs_truth'] / own['rel_mse_vs_truth']:.2f}x against the truth"


def comparison_figure(res, path, exposure=0.0):
    """PNG: tone-mapped reference, own integrator and equal-time path (top); the reference's
    indirect part at +2 stops and the HDR-FLIP maps of the two methods, with a colour bar (bottom)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ref_row, own_row, eq_row = res.rows
    fig = Figure(figsize=(9.6, 6.6), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    top = [("reference", ref_row), (res.own, own_row), ("path_equal_time", eq_row)]
    for ax, (name, row) in zip(axes[0], top):
        ax.imshow(image_io.tonemap(res.images[name], exposure), interpolation="nearest")
        extra = f", FLIP {row['flip']:.3f}" if "flip" in row else ""
        ax.set_title(f"{row['method']}\n{row['spp']} spp, {row['time_s']:.3f} s{extra}", fontsize=9)
    axes[1, 0].imshow(image_io.tonemap(res.images["reference_indirect"], exposure + 2),
                      interpolation="nearest")
    axes[1, 0].set_title("reference indirect (md3 - md2), +2 stops", fontsize=9)
    for ax, row, name in ((axes[1, 1], own_row, res.own), (axes[1, 2], eq_row, "path_equal_time")):
        im = ax.imshow(flip_map(res.images[name], res.images["reference"]), cmap="magma",
                       vmin=0.0, vmax=1.0, interpolation="nearest")
        ax.set_title(f"HDR-FLIP error, mean {row['flip']:.3f}", fontsize=9)
    fig.colorbar(im, ax=list(axes[1, 1:]), shrink=0.9, label="HDR-FLIP (0 = no visible error)")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{Path(res.scene).name}  {res.resolution[0]}x{res.resolution[1]}", fontsize=10)
    fig.savefig(path)
