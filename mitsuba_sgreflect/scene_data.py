"""Pre-render analysis: Mitsuba scene -> reflector triangles, materials, light, effects -> device buffers.

Runs once per scene (and again when the scene changes), in numpy and Dr.Jit:

1. every shape's BSDF as an SG material (``materials``), kept in a table indexed by the BSDF's
   Dr.Jit registry id so that the kernel can look up the receiver's material from ``si.bsdf()``;
2. every shape as triangles (``geometry``), black ones dropped, then subdivided where the
   per-triangle approximations need it (ALGORITHM.md §3.5: the incident direction is taken as
   constant over a triangle, so its extent must be small against its distance to the light);
3. the light arriving at each triangle (``lights``) and the radiance it reflects (``reflected_light``);
4. which of the four one-bounce terms the scene has (``effects``);
5. flat device arrays for the kernel (``one_bounce``).
"""
import logging
from dataclasses import dataclass, field

import numpy as np
import drjit as dr
import mitsuba as mi

from . import geometry, lights, materials, reflected_light

log = logging.getLogger("sgreflect")

EFFECTS = ("diffuse_diffuse", "diffuse_glossy", "glossy_diffuse", "glossy_glossy")
#: Longest triangle edge allowed, as a fraction of its distance to the nearest light:
#: diffuse reflectors and the sharpest glossy ones (alpha <= 0.1) at the two ends, linear in alpha.
EXTENT_RATIO_DIFFUSE, EXTENT_RATIO_SHARP = 0.25, 0.05
#: ... and as a fraction of the scene's bounding-box diagonal (receivers close to big triangles).
EXTENT_RATIO_SCENE = 1.0 / 24.0
#: ... but never below this fraction of the diagonal (triangles that touch a light).
MIN_EXTENT_SCENE = 1.0 / 400.0


@dataclass
class Settings:
    """The integrator properties that the pre-render step uses."""
    light_visibility: str = "raytrace"
    area_samples: int = 16
    visibility_samples: int = 16
    max_triangles: int = 5000
    effects: str = "auto"


@dataclass
class SceneData:
    """What the kernel needs, on the device. Counts are opaque so that a new scene reuses the kernel."""
    effects: dict
    n_triangles: object = None
    n_lobes: object = None
    buffers: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def bsdf_key(bsdf):
    """Dr.Jit registry id of a BSDF: the value ``reinterpret_array(UInt32, si.bsdf())`` takes."""
    return int(dr.reinterpret_array(mi.UInt32, mi.BSDFPtr(bsdf))[0])


def _warn_once(seen, msg):
    if msg not in seen:
        seen.add(msg)
        log.warning(msg)


def prepare(scene, settings: Settings) -> SceneData:
    warned = set()
    shapes = list(scene.shapes())

    # 1. Materials, one per distinct BSDF.
    mats, keys, shape_mat = [], {}, []
    for shape in shapes:
        bsdf = shape.bsdf()
        key = bsdf_key(bsdf)
        if key not in keys:
            mat = materials.material_from_bsdf(bsdf)
            if mat.approximation:
                _warn_once(warned, f"BSDF {bsdf.class_name()} (shape '{shape.id()}'): {mat.approximation}")
            keys[key] = len(mats)
            mats.append(mat)
        shape_mat.append(keys[key])
    table = materials.material_table(mats)
    reflective = (table['diffuse'].max(axis=1) > 0) | (table['specular'].max(axis=1) > 0)

    # 2. Reflector triangles.
    parts, tri_mat = [], []
    for shape, mat_index in zip(shapes, shape_mat):
        if not reflective[mat_index]:
            continue
        try:
            tris = geometry.shape_triangles(shape)
        except ValueError as e:
            _warn_once(warned, f"{e}; it receives light but does not reflect any")
            continue
        parts.append(tris)
        tri_mat.append(np.full(len(tris), mat_index))
    emitters = lights.reflecting_emitters(scene)
    if scene.environment() is not None:
        _warn_once(warned, "environment light: lights the scene directly; its one-bounce light is not "
                           "simulated yet")
    if not emitters:
        raise ValueError("sgreflect: the scene has no light that can be reflected (no point, spot, "
                         "directional or area emitter); nothing to compute one bounce from")
    if not parts:
        raise ValueError("sgreflect: the scene has no surface that reflects light (every shape is "
                         "black or cannot be tessellated); nothing to reflect")
    tris = geometry.Triangles(*(np.concatenate([getattr(p, f) for p in parts])
                                for f in ('vertices', 'normals', 'curvature')))
    tri_mat = np.concatenate(tri_mat)
    n_input = len(tris)

    tris, tri_mat = _subdivide_for_lights(scene, tris, tri_mat, table, emitters, settings, warned)

    # 3. Light at the triangles and what they reflect.
    fn, sn, cen = tris.face_normals, tris.shading_normals, tris.centroids
    bary = geometry.stratified_barycentrics(settings.visibility_samples)
    vis_points = np.einsum('sk,nkj->nsj', bary, tris.vertices)
    # Pull the shadow-ray origins a hair inside the triangle so that they never sit on an edge.
    vis_points = 0.999 * vis_points + 0.001 * cen[:, None, :]
    incident = lights.incident_light(scene, cen, fn, vis_points, tris.bulge, settings.area_samples,
                                     settings.light_visibility)
    refl = reflected_light.reflected_light(fn, sn, tri_mat, incident, table)

    # Triangles that send out no diffuse light are skipped by the diffuse loop.
    lit = refl.diffuse.reshape(len(tris), -1).max(axis=1) > 0

    # 4. Effects.
    receivers = np.array(sorted(set(shape_mat)))
    effects = decide_effects(settings.effects, has_diffuse_reflector=bool(lit.any()),
                             has_glossy_reflector=len(refl.lobe_triangle) > 0,
                             has_diffuse_receiver=bool((table['diffuse'][receivers].max(axis=1) > 0).any()),
                             has_glossy_receiver=bool((table['specular'][receivers].max(axis=1) > 0).any()))

    # 5. Device buffers: lit triangles first (the diffuse loop runs over them), then the
    #    triangles that only carry glossy lobes.
    used = np.zeros(len(tris), bool)
    used[refl.lobe_triangle] = True
    order = np.concatenate([np.nonzero(lit)[0], np.nonzero(used & ~lit)[0]])
    remap = np.full(len(tris), -1)
    remap[order] = np.arange(len(order))
    n_diffuse = int(lit.sum())

    b = {}
    V = tris.vertices[order]
    for k in range(3):
        b[f'v{k}'] = mi.Float64(V[:, k].ravel())
    b['normal'] = mi.Float(fn[order].ravel().astype(np.float32))
    b['bulge'] = mi.Float(tris.bulge[order].astype(np.float32))
    b['radiance_front'] = mi.Float(refl.diffuse[order, 0].ravel().astype(np.float32))
    b['radiance_back'] = mi.Float(refl.diffuse[order, 1].ravel().astype(np.float32))
    b['tri_diffuse_eta'] = mi.Float(table['diffuse_eta'][tri_mat[order]].astype(np.float32))
    b['lobe_tri'] = mi.UInt32(remap[refl.lobe_triangle].astype(np.uint32))
    b['lobe_side'] = mi.Float(refl.lobe_side.astype(np.float32))
    b['lobe_axis'] = mi.Float(refl.lobe_axis.ravel().astype(np.float32))
    b['lobe_sharpness'] = mi.Float(refl.lobe_sharpness.astype(np.float32))
    b['lobe_amplitude'] = mi.Float(refl.lobe_amplitude.ravel().astype(np.float32))
    b.update(_receiver_table(keys, table))
    dr.eval(*b.values())

    stats = dict(input_triangles=n_input, triangles=len(tris), diffuse_triangles=n_diffuse,
                 lobes=len(refl.lobe_triangle), emitters=len(emitters))
    log.info("sgreflect: %d reflector triangles (%d before subdivision), %d diffusely lit, "
             "%d glossy lobes from %d emitters", len(tris), n_input, n_diffuse, stats['lobes'], len(emitters))
    return SceneData(effects=effects, n_triangles=dr.opaque(mi.UInt32, n_diffuse),
                     n_lobes=dr.opaque(mi.UInt32, len(refl.lobe_triangle)), buffers=b, stats=stats)


def _receiver_table(keys, table):
    """Material arrays indexed by BSDF registry id (unused ids: black)."""
    size = max(keys) + 1
    out = {}
    for name, arr in table.items():
        full = np.zeros((size,) + arr.shape[1:], np.float32)
        for key, idx in keys.items():
            full[key] = arr[idx]
        out['mat_' + name] = mi.Float(full.ravel())
    return out


def _light_distance(scene, centroids, emitters):
    """Distance from each point to the nearest reflecting light (inf for directional lights)."""
    d = np.full(len(centroids), np.inf)
    for e in emitters:
        if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaDirection):
            continue
        if mi.has_flag(e.flags(), mi.EmitterFlags.Surface):
            bb = e.get_shape().bbox()
            lo, hi = np.array(bb.min, np.float64), np.array(bb.max, np.float64)
            d = np.minimum(d, np.linalg.norm(centroids - np.clip(centroids, lo, hi), axis=1))
        else:
            ds, _ = lights.sample_emitter(e, centroids, np.zeros_like(centroids), np.array([[0.5, 0.5]]))
            d = np.minimum(d, np.broadcast_to(np.asarray(ds.dist.numpy(), np.float64), (len(centroids),)))
    return d


def _subdivide_for_lights(scene, tris, tri_mat, table, emitters, settings, warned):
    """Subdivide the lit triangles so that each is small against its distance to the light.

    Triangles that no light reaches from the front (or from either side, for two-sided
    materials) reflect nothing and are dropped first.
    """
    lit = lights.facing_any_light(scene, tris, table['twosided'][tri_mat] > 0)
    tris, tri_mat = tris.select(lit), tri_mat[lit]
    bb = scene.bbox()
    diag = float(np.linalg.norm(np.array(bb.max, np.float64) - np.array(bb.min, np.float64)))
    alpha = table['alpha'][tri_mat]
    glossy = table['specular'][tri_mat].max(axis=1) > 0
    t = np.clip((alpha - 0.1) / 0.4, 0.0, 1.0)
    ratio = np.where(glossy, EXTENT_RATIO_SHARP + t * (EXTENT_RATIO_DIFFUSE - EXTENT_RATIO_SHARP),
                     EXTENT_RATIO_DIFFUSE)

    def target(cur, src):
        # Near contact with a light the distance goes to 0; MIN_EXTENT_SCENE keeps that finite.
        dist = np.maximum(_light_distance(scene, cur.centroids, emitters), MIN_EXTENT_SCENE * diag / ratio[src])
        return np.minimum(ratio[src] * dist, EXTENT_RATIO_SCENE * diag)

    out, src, capped = geometry.subdivide(tris, target, settings.max_triangles)
    if capped:
        _warn_once(warned, f"subdivision stopped at max_triangles={settings.max_triangles}: some reflector "
                           "triangles stay larger than the one-bounce model wants (raise max_triangles)")
    return out, tri_mat[src]


def decide_effects(requested, has_diffuse_reflector, has_glossy_reflector,
                   has_diffuse_receiver, has_glossy_receiver):
    """Which one-bounce terms to trace: {name: bool}. ``requested`` is 'auto' or a comma list."""
    present = {
        "diffuse_diffuse": has_diffuse_reflector and has_diffuse_receiver,
        "diffuse_glossy": has_diffuse_reflector and has_glossy_receiver,
        "glossy_diffuse": has_glossy_reflector and has_diffuse_receiver,
        "glossy_glossy": has_glossy_reflector and has_glossy_receiver,
    }
    if requested == "auto":
        for name, on in present.items():
            src, dst = name.split("_")
            why = (f"{'a' if on else 'no'} {src} reflector lights {'a' if on else 'any'} {dst} receiver")
            log.info("sgreflect: effect %-15s %s (%s)", name, "on " if on else "off", why)
        return present
    chosen = parse_effects(requested)
    for name in EFFECTS:
        log.info("sgreflect: effect %-15s %s (requested%s)", name, "on " if name in chosen else "off",
                 "" if (name in chosen) <= present[name] else "; the scene has none of it")
    return {name: (name in chosen) and present[name] for name in EFFECTS}


def parse_effects(text):
    """'auto', 'all', 'none' or a comma-separated subset of EFFECTS -> set of names (raises ValueError)."""
    text = text.strip()
    if text == "all":
        return set(EFFECTS)
    if text == "none":
        return set()
    names = {s.strip() for s in text.split(",") if s.strip()}
    bad = names - set(EFFECTS)
    if bad or not names:
        raise ValueError(f"sgreflect: unknown effects {sorted(bad) or [text]}; use 'auto', 'all', 'none' "
                         f"or a comma-separated list of {', '.join(EFFECTS)}")
    return names
