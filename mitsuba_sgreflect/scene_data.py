"""Pre-render analysis: Mitsuba scene -> reflector triangles, materials, light, effects -> device buffers.

Runs once per scene (and again when the scene changes), in numpy and Dr.Jit:

1. every shape's BSDF as an SG material (``materials``), kept in a table indexed by the BSDF's
   Dr.Jit registry id so that the kernel can look up the receiver's material from ``si.bsdf()``;
2. every shape as triangles (``geometry``), black ones dropped, then subdivided where the
   per-triangle approximations need it (ALGORITHM.md §3.5: the incident direction is taken as
   constant over a triangle, so its extent must be small against its distance to the light);
3. the light arriving at each triangle (``lights``) and the radiance it reflects (``reflected_light``);
4. which of the four one-bounce terms the scene has (``effects``);
5. the reflector tree over every mesh with at least ``tree_threshold`` triangles (``tree``);
6. flat device arrays for the kernel (``one_bounce``, ``cut``).
"""
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import drjit as dr
import mitsuba as mi

from . import geometry, lights, materials, reflected_light, scene_order, tree as reflector_tree
from .device_arrays import to_device
from .visibility import ism, plan, raytrace

log = logging.getLogger("sgreflect")

EFFECTS = ("diffuse_diffuse", "diffuse_glossy", "glossy_diffuse", "glossy_glossy")
#: Longest triangle edge allowed, as a fraction of its distance to the nearest light:
#: diffuse reflectors and the sharpest glossy ones (alpha <= 0.1) at the two ends, linear in alpha.
EXTENT_RATIO_DIFFUSE, EXTENT_RATIO_SHARP = 0.25, 0.05
#: ... and as a fraction of the scene's bounding-box diagonal (receivers close to big triangles).
EXTENT_RATIO_SCENE = 1.0 / 24.0
#: ... and as a fraction of the distance to the nearest surface in front of it that it exchanges
#: glossy light with (a receiver close to a big triangle sees it too wide for the model's one
#: direction per triangle), probed along NEAR_PROBES fixed directions within arccos(NEAR_PROBE_COS)
#: of its normal (what lies at grazing angles, such as a ring's own concave face beside it,
#: exchanges little light; probing out to 84 degrees split the ring's whole face).
EXTENT_RATIO_NEAR, NEAR_PROBES, NEAR_PROBE_COS = 0.25, 16, 0.5
#: ... but never below this fraction of the diagonal (triangles that touch a light or another surface).
MIN_EXTENT_SCENE = 1.0 / 400.0
#: A triangle that a shadow boundary crosses is split 1 -> 4 up to this many times (the model
#: takes the light on a triangle as uniform over it); the boundary of a point, spot or
#: directional light, sharp at every scale, up to SHADOW_SPLIT_LEVELS_HARD times.
SHADOW_SPLIT_LEVELS, SHADOW_SPLIT_LEVELS_HARD = 3, 6
#: A triangle that a hard boundary still crosses after that is cut along it, where the light
#: changes along its edges: found at this many points per edge, then by bisections
#: (``_cut_along_shadow_lines``).
SHADOW_EDGE_SAMPLES, SHADOW_EDGE_BISECTIONS = 16, 6
#: Glossy triangles on a curved surface are split until their vertex normals differ by at most
#: GRAZING_SPREAD times the cosine of the light's incidence (at least COS_GRAZING_MIN), in
#: radians: lit at grazing, a lobe's irradiance, sharpness and shadowing change across a facet by
#: more than its one set of them stands for (a GGX 0.5 ball lit from behind, its light on the
#: diffuse ball under it: 0.911 -> 0.949 of the path tracer's; no shipped scene's triangles
#: reach the bound).
GRAZING_SPREAD, COS_GRAZING_MIN = 1.0, 0.05
#: The subdivision toward the lights and the first shadow splits add at most this share of
#: ``max_triangles`` to the lit input triangles, the subdivision toward nearby glossy surfaces at
#: most NEAR_SUBDIVISION_SHARE more, the split at grazing incidence GRAZING_SUBDIVISION_SHARE
#: more; the hard shadow boundaries' further splits and cuts may use the rest (``_subdivide``,
#: ``_budget``).
LIGHT_SUBDIVISION_SHARE, NEAR_SUBDIVISION_SHARE, GRAZING_SUBDIVISION_SHARE = 0.1, 0.5, 0.1
#: Receiver-visibility shadow rays aim at a triangle's centroid and at these points toward each
#: vertex (barycentric weight of the vertex).
VIS_TOWARD_VERTEX = 0.6
#: A triangle whose visibility points' light spreads by more than this fraction of its largest
#: is partly lit (``_visibility_targets``).
PARTLY_LIT = 0.005
#: A textured reflector triangle's colours are averaged over this many points of it, each found
#: by a ray cast from this fraction of the triangle's longest edge off its facet
#: (``_triangle_textures``).
TEXTURE_POINTS = 16
TEXTURE_LIFT = 0.1
#: In the tree's 6-D split points a unit normal counts as this fraction of the scene diagonal.
TREE_NORMAL_SCALE = 1.0 / 8.0


@dataclass
class Settings:
    """The integrator properties that the pre-render step uses."""
    light_visibility: str = "raytrace"
    receiver_visibility: str = "raytrace"
    vsm_resolution: int = 512
    vpl_count: int = 200
    ism_resolution: int = 64
    area_samples: int = 16
    visibility_samples: int = 16
    max_triangles: int = 50000
    effects: str = "auto"
    tree_threshold: int = 200


@dataclass
class SceneData:
    """What the kernel needs, on the device. Counts are opaque so that a new scene reuses the kernel.

    Elements 0..n_triangles-1 are the reflector triangles, the first n_loose of them outside any
    tree; elements from n_triangles on are the tree's inner nodes (``tree``). Every triangle and
    node has n_slots lobe slots, one per (light, NDF lobe, side) that occurs in the scene.
    receiver_visibility is the mode the kernel uses ('none' where the scene needs none)."""
    effects: dict
    receiver_visibility: str = "none"
    n_triangles: object = None
    n_loose: object = None
    n_roots: int = 0
    n_slots: object = None
    buffers: dict = field(default_factory=dict)
    leaf_first: object = None    # numpy (E,): first leaf position of each element (tree.leaf_spans)
    radiance_scale: float = 0.0  # a typical one-bounce radiance (``_radiance_scale``)
    textured_receivers: bool = False  # some material's reflectance is a texture (``one_bounce.receiver``)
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
    shapes = scene_order.shapes(scene)

    # 1. Materials, one per distinct BSDF.
    mats, keys, shape_mat = [], {}, []
    for shape in (p.shape for p in shapes):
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
    parts, tri_mat, tri_group = [], [], []
    for group, (placed, mat_index) in enumerate(zip(shapes, shape_mat)):
        if not reflective[mat_index]:
            continue
        try:
            tris = geometry.shape_triangles(placed.shape, placed.to_world)
        except ValueError as e:
            _warn_once(warned, f"{e}; it receives light but does not reflect any")
            continue
        parts.append(tris)
        tri_mat.append(np.full(len(tris), mat_index))
        tri_group.append(np.full(len(tris), group))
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
                                for f in ('vertices', 'normals', 'bulge')))
    tri_mat, tri_group = np.concatenate(tri_mat), np.concatenate(tri_group)
    n_input = len(tris)

    tris, src = _subdivide(scene, tris, tri_mat, table, emitters, settings, warned)
    tri_mat, tri_group = tri_mat[src], tri_group[src]

    # 3. Light at the triangles and what they reflect.
    fn, sn, cen = tris.face_normals, tris.shading_normals, tris.centroids
    vis_points = _visibility_points(tris, settings.visibility_samples)
    timer = time.perf_counter()
    incident, point_light = lights.incident_light(scene, cen, fn, vis_points, tris.bulge, settings.area_samples,
                                     settings.light_visibility, settings.vsm_resolution)
    light_s = time.perf_counter() - timer
    refl = reflected_light.reflected_light(tris, tri_mat, incident, table,
                                           _triangle_textures(scene, shapes, tris, tri_mat, tri_group, table))
    vis_targets = _visibility_targets(tris, vis_points, geometry.stratified_barycentrics(settings.visibility_samples),
                                      point_light)

    # Triangles that send out no diffuse light are skipped by the diffuse loop.
    lit = refl.diffuse.reshape(len(tris), -1).max(axis=1) > 0
    if not lit.any() and not len(refl.lobe_triangle):
        _warn_once(warned, "no reflector is lit (every surface a light reaches is in shadow or "
                           "faces away from it): there is no one-bounce light, the image is the direct light")

    # 4. Effects.
    receivers = np.array(sorted(set(shape_mat)))
    effects = decide_effects(settings.effects, has_diffuse_reflector=bool(lit.any()),
                             has_glossy_reflector=len(refl.lobe_triangle) > 0,
                             has_diffuse_receiver=bool((table['diffuse'][receivers].max(axis=1) > 0).any()),
                             has_glossy_receiver=bool((table['specular'][receivers].max(axis=1) > 0).any()))

    # 5. The triangles that send out light, loose ones first, and the tree over the rest.
    slot_keys, lobe_slot = np.unique(np.stack([refl.lobe_light, refl.lobe_ndf, refl.lobe_side.astype(np.int64)], 1),
                                     axis=0, return_inverse=True)
    used = lit.copy()
    used[refl.lobe_triangle] = True
    group_size = np.bincount(tri_group[used], minlength=len(shapes))
    in_tree = used & (group_size[tri_group] >= settings.tree_threshold)
    order = np.concatenate([np.nonzero(used & ~in_tree)[0], np.nonzero(in_tree)[0]])
    remap = np.full(len(tris), -1)
    remap[order] = np.arange(len(order))
    S, N = len(slot_keys), len(order)
    amplitude, axis, sharpness = np.zeros((N, S, 3)), np.zeros((N, S, 3)), np.zeros((N, S))
    stretch, iso = np.ones((N, S)), np.ones((N, S))
    rows = (remap[refl.lobe_triangle], lobe_slot.ravel())
    amplitude[rows], axis[rows], sharpness[rows] = refl.lobe_amplitude, refl.lobe_axis, refl.lobe_sharpness
    stretch[rows], iso[rows] = refl.lobe_stretch, refl.lobe_iso
    deviation = np.zeros((N, S, 3, 3))
    deviation[rows] = refl.lobe_deviation

    timer = time.perf_counter()
    diag = _scene_diagonal(scene)
    tree = reflector_tree.build(tris.vertices[order], np.where(in_tree[order], tri_group[order], -1 - np.arange(N)),
                                settings.tree_threshold, TREE_NORMAL_SCALE * diag, sn[order])
    radiance_range = reflector_tree.node_radiance_range(tree, refl.diffuse[order])
    radiant = reflector_tree.node_radiant_vectors(tree, refl.diffuse[order])
    lobes = reflector_tree.node_lobes(tree, amplitude, axis, sharpness, stretch, iso)
    build_s = time.perf_counter() - timer

    timer = time.perf_counter()
    receiver_visibility, ism_buffers = _receiver_visibility(scene, settings, tris.select(order), tree,
                                                            refl.diffuse[order], amplitude, sharpness, diag)
    ism_s = time.perf_counter() - timer

    # 6. Device buffers.
    f32 = lambda a: to_device(mi.Float, a, np.float32)
    u32 = lambda a: to_device(mi.UInt32, a, np.uint32)
    b = {}
    V = tris.vertices[order]
    for k in range(3):
        b[f'v{k}'] = to_device(mi.Float64, V[:, k], np.float64)
    b['vis_target'] = f32(vis_targets[order].reshape(-1, 3))       # 4 per triangle
    b['normal'] = f32(fn[order])
    b['bulge'] = f32(tris.bulge[order])
    b['tri_diffuse_eta'] = f32(table['diffuse_eta'][tri_mat[order]])
    b['shading_normal'] = f32(sn[order])
    b['reflector_alpha'] = f32(table['alpha'][tri_mat[order]])
    b['reflector_ggx'] = f32(table['ggx'][tri_mat[order]])
    b['slot_side'] = f32(slot_keys[:, 2])
    b['slot_point'] = f32([lights.is_delta(emitters[k]) for k in slot_keys[:, 0]])
    b['lobe_iso'] = f32(iso)                                        # per triangle and slot
    if effects['glossy_diffuse']:                                   # only that term focuses
        for k in range(3):
            b[f'lobe_deviation{k}'] = f32(deviation[:, :, k].reshape(-1, 3))
    # per element (triangles, then inner nodes)
    for side, name in enumerate(('front', 'back')):
        b[f'radiance_{name}'] = f32(refl.diffuse[order][:, side])   # the triangles' own
        for stat, values in zip(('_lo', '_hi'), radiance_range):
            b[f'radiance_{name}{stat}'] = f32(values[:, side])
    for name in ('axis', 'sharpness', 'amplitude', 'amplitude_lo', 'amplitude_hi', 'sharpness_lo',
                 'sharpness_hi', 'stretch', 'stretch_lo', 'stretch_hi', 'cone'):
        values = getattr(lobes, name)
        b['lobe_' + name] = f32(np.where(np.isfinite(values), values, 3e38))
    # per inner node
    M = tree.n_nodes
    node = slice(N, N + M)
    b['node_left'], b['node_right'] = u32(tree.left), u32(tree.right)
    b['node_parent'] = u32(tree.parents())
    b['node_centre'] = f32(tree.centre[node])
    b['node_area'] = f32(tree.area[node])
    b['node_area_vector'] = f32(tree.area_vector[node])
    for side, name in enumerate(('front', 'back')):
        for c in range(3):
            b[f'node_radiant_{name}{c}'] = f32(radiant[node, side, c])
    b['node_normal'] = f32(tree.normal[node])
    b['node_cone'] = f32(tree.cone[node])
    b['node_box_lo'], b['node_box_hi'] = f32(tree.box_lo[node]), f32(tree.box_hi[node])
    cov = tree.covariance[node]
    b['node_covariance'] = f32(np.stack([cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2],
                                         cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]], axis=1))
    b['node_representative'] = u32(tree.representative[node])
    vis = tree.visibility_members().ravel()        # the node's shadow-ray targets (raytrace)
    b['node_vis_point'], b['node_vis_normal'] = f32(vis_targets[order][vis, 0]), f32(fn[order][vis])
    b['node_vis_bulge'] = f32(tris.bulge[order][vis])
    b['roots'] = u32(tree.roots)
    leaf_first, leaf_last = tree.leaf_spans()
    b['elem_first_leaf'], b['elem_last_leaf'] = u32(leaf_first), u32(leaf_last)
    b.update(_receiver_table(keys, table))
    b.update(ism_buffers)
    dr.eval(*b.values())

    n_loose = len(tree.loose)
    stats = dict(input_triangles=n_input, triangles=N, loose_triangles=n_loose,
                 diffuse_triangles=int(lit.sum()), lobes=len(refl.lobe_triangle), slots=S,
                 emitters=len(emitters), tree_nodes=M, tree_roots=len(tree.roots),
                 tree_depth=int(tree.depth.max(initial=-1)) + 1, tree_build_s=build_s,
                 light_s=light_s, ism_s=ism_s)
    log.info("sgreflect: %d reflector triangles (%d before subdivision), %d diffusely lit, "
             "%d glossy lobes from %d emitters; %d in %d trees (%d nodes, depth %d, built in %.2f s)",
             N, n_input, stats['diffuse_triangles'], stats['lobes'], len(emitters), N - n_loose,
             len(tree.roots), M, stats['tree_depth'], build_s)
    textured_receivers = bool(table['diffuse_texture'][receivers].max() > 0
                              or table['specular_texture'][receivers].max() > 0)
    if textured_receivers:
        log.info("sgreflect: textured receivers take their textures' colours averaged over each pixel")
    return SceneData(effects=effects, receiver_visibility=receiver_visibility, n_triangles=dr.opaque(mi.UInt32, N), n_loose=dr.opaque(mi.UInt32, n_loose),
                     n_roots=len(tree.roots), n_slots=dr.opaque(mi.UInt32, S), buffers=b,
                     leaf_first=leaf_first, stats=stats,
                     radiance_scale=_radiance_scale(tris.areas[order], refl.diffuse[order], amplitude, sharpness, diag),
                     textured_receivers=textured_receivers)


def _triangle_textures(scene, shapes, tris, tri_mat, tri_group, table):
    """The factors (N, 3), (N, 3) on each reflector triangle's diffuse and specular colours where
    its material is textured (ones elsewhere): ``materials.texture_scale`` averaged over
    TEXTURE_POINTS points of the triangle. Each point's surface interaction (its uv) comes from a
    ray cast along the facet's normal from TEXTURE_LIFT of its longest edge above it (and, where that
    hits another shape, from below), which finds a tessellated curved shape's true surface too;
    a point whose rays hit other shapes only is left out, a triangle with none keeps the means."""
    scales = np.ones((len(tris), 3)), np.ones((len(tris), 3))
    d_inv, s_inv = table['diffuse_texture'][tri_mat], table['specular_texture'][tri_mat]
    idx = np.nonzero((d_inv.max(axis=1) > 0) | (s_inv.max(axis=1) > 0))[0]
    if not len(idx):
        return scales
    bary = geometry.stratified_barycentrics(TEXTURE_POINTS)
    points = _pulled_in(tris.select(idx), np.einsum('sk,nkj->nsj', bary, tris.vertices[idx])).reshape(-1, 3)
    lift = np.repeat(TEXTURE_LIFT * tris.max_edge[idx] + 1e-6 * _scene_diagonal(scene), len(bary))
    normal = np.repeat(tris.face_normals[idx], len(bary), axis=0)
    shape_ids = np.array([int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(p.shape))[0]) for p in shapes])
    want = mi.UInt32(shape_ids[np.repeat(tri_group[idx], len(bary))].astype(np.uint32))
    vec = lambda a: mi.Vector3f(*np.asarray(a, np.float32).T)
    found, si = mi.Bool(False), None
    for sign in (1.0, -1.0):
        ray = mi.Ray3f(mi.Point3f(*(points + sign * lift[:, None] * normal).astype(np.float32).T), vec(-sign * normal))
        ray.maxt = mi.Float((2.0 * lift).astype(np.float32))
        hit = scene.ray_intersect(ray, ~found)
        ok = ~found & hit.is_valid() & (dr.reinterpret_array(mi.UInt32, hit.shape) == want)
        si = hit if si is None else dr.select(ok, hit, si)
        found |= ok
    log.info("sgreflect: %d textured reflector triangles take their textures' means over each triangle",
             len(idx))
    col = lambda a: mi.Color3f(*np.repeat(a[idx], len(bary), axis=0).astype(np.float32).T)
    d, s = materials.texture_scale(si, col(d_inv), col(s_inv), found)
    weight = np.asarray(found.numpy(), np.float64).reshape(len(idx), -1)
    count = weight.sum(axis=1, keepdims=True)
    for out, factor in zip(scales, (d, s)):
        f = np.asarray(factor.numpy(), np.float64).T.reshape(len(idx), len(bary), 3)
        mean = np.einsum('ns,nsc->nc', weight, f) / np.maximum(count, 1)
        out[idx] = np.where(count > 0, mean, 1.0)
    return scales


def _receiver_visibility(scene, settings, tris, tree, diffuse, lobe_amplitude, lobe_sharpness, diag):
    """The kernel's reflector -> receiver visibility mode and its buffers: for 'ism', imperfect
    shadow maps where probe rays find that something can block (else 'none'). tris: the
    reflector triangles in element order, with their diffuse radiance and lobes (VPL weights)."""
    if settings.receiver_visibility != 'ism':
        return settings.receiver_visibility, {}
    weights = ism.placement_weights(tris.areas, diffuse, lobe_amplitude, lobe_sharpness)
    sampler = ism.SurfaceSampler(scene, diag)
    rng = np.random.default_rng(1)
    x, n = sampler.sample(plan.RECEIVER_PROBES, rng)
    y = ism.place_vpls(tris, weights, plan.RECEIVER_PROBES, ism.LIFT * diag, rng)
    if not plan.receivers_can_be_blocked(scene, x, n, y.position, y.frame[:, 2], y.lift):
        return 'none', {}
    return 'ism', ism.build(scene, sampler, tris, weights, tree.centre, tree.normal, settings.vpl_count,
                            settings.ism_resolution, TREE_NORMAL_SCALE * diag, diag)


def _receiver_table(keys, table):
    """Material arrays indexed by BSDF registry id (unused ids: black)."""
    size = max(keys) + 1
    out = {}
    for name, arr in table.items():
        full = np.zeros((size,) + arr.shape[1:], np.float32)
        for key, idx in keys.items():
            full[key] = arr[idx]
        out['mat_' + name] = to_device(mi.Float, full)
    return out


def _radiance_scale(areas, diffuse, lobe_amplitude, lobe_sharpness, diag):
    """A typical one-bounce radiance: that of a white diffuse receiver lit by all the reflectors'
    power (``reflected_light.reflected_power``) from half the scene's diagonal away,
    P / (pi^2 (diag / 2)^2). Scales with the lights and the geometry as the image does."""
    power = reflected_light.reflected_power(areas, diffuse, lobe_amplitude, lobe_sharpness).sum()
    return float(power / (np.pi ** 2 * max(0.5 * diag, 1e-30) ** 2))


def _scene_diagonal(scene):
    """Length of the diagonal of the scene's bounding box."""
    bb = scene.bbox()
    return float(np.linalg.norm(np.array(bb.max, np.float64) - np.array(bb.min, np.float64)))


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


def _nearest_glossy_partner(scene, tris, glossy, both_sides):
    """(N,) distance from each triangle's centroid to the nearest surface it exchanges glossy
    light with: any surface facing it where the triangle is `glossy` (N,), else a glossy one (a
    diffuse triangle's light reaches a diffuse receiver through the exact polygon irradiance,
    which holds for a triangle seen wide; in a glossy lobe it does not). Found along NEAR_PROBES
    fixed directions spread over the cone of its face normal (and of the opposite one where
    `both_sides`), out to arccos(NEAR_PROBE_COS) off the normal; inf where none is found (the
    floor under a box meets the box's inside). The rays start lifted off curved facets
    (Triangles.bulge), so that the analytic shape a facet stands for is not found in front of it."""
    k = np.arange(NEAR_PROBES) + 0.5
    z = NEAR_PROBE_COS + (1.0 - NEAR_PROBE_COS) * k / NEAR_PROBES
    phi = k * np.pi * (3.0 - np.sqrt(5.0))                  # the golden angle
    r = np.sqrt(1.0 - z * z)
    local = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    frames = geometry.orthonormal_frames(tris.face_normals)                 # rows s, t, n
    nearest = np.full(len(tris), np.inf)
    for side in (1.0, -1.0):
        rows = np.arange(len(tris)) if side > 0 else np.nonzero(both_sides)[0]
        if len(rows) == 0:
            continue
        d = np.einsum('kl,nlj->nkj', local * [1.0, 1.0, side], frames[rows]).reshape(-1, 3)
        n = np.repeat(side * tris.face_normals[rows], NEAR_PROBES, axis=0)
        p = np.repeat(tris.centroids[rows], NEAR_PROBES, axis=0) + n * np.repeat(tris.bulge[rows], NEAR_PROBES)[:, None]
        t, glossy_hit = raytrace.facing_hit(scene, p, n, d)
        t = np.where(glossy_hit | np.repeat(glossy[rows], NEAR_PROBES), t, np.inf)
        nearest[rows] = np.minimum(nearest[rows], t.reshape(len(rows), NEAR_PROBES).min(axis=1))
    return nearest


def _subdivide_for_lights(scene, tris, tri_mat, table, emitters, settings, warned):
    """Subdivide the lit triangles so that each is small against its distance to the light;
    returns the triangles and the index of the input triangle each comes from.

    Triangles that no light reaches from the front (or from either side, for two-sided
    materials; ``lights.facing_any_light``, tested at four points of each) reflect nothing and
    are dropped: before the subdivision those already small enough, whose four points stand for
    them, and those facing no light; after it the rest (a spot's cone inside a big floor
    triangle misses all four of its points: the floor under a 22-degree spot was dropped, and a
    glossy panel that mirrored it got 0.61 of the path tracer's light).
    """
    twosided = table['twosided'][tri_mat] > 0
    diag = _scene_diagonal(scene)
    alpha = table['alpha'][tri_mat]
    glossy = table['specular'][tri_mat].max(axis=1) > 0
    t = np.clip((alpha - 0.1) / 0.4, 0.0, 1.0)
    ratio = np.where(glossy, EXTENT_RATIO_SHARP + t * (EXTENT_RATIO_DIFFUSE - EXTENT_RATIO_SHARP),
                     EXTENT_RATIO_DIFFUSE)

    def target_for(ratio):
        def target(cur, src):
            # Near contact with a light the distance goes to 0; MIN_EXTENT_SCENE keeps that finite.
            dist = np.maximum(_light_distance(scene, cur.centroids, emitters), MIN_EXTENT_SCENE * diag / ratio[src])
            return np.minimum(ratio[src] * dist, EXTENT_RATIO_SCENE * diag)
        return target

    big = tris.max_edge > target_for(ratio)(tris, np.arange(len(tris)))
    kept = np.zeros(len(tris), bool)             # (delta_facing keeps whatever the plain test keeps)
    kept[~big] = lights.facing_any_light(scene, tris.select(~big), twosided[~big])
    kept[big] = lights.facing_any_light(scene, tris.select(big), twosided[big], delta_facing=True)
    lit = np.nonzero(kept)[0]
    out, src, capped = geometry.subdivide(tris.select(kept), target_for(ratio[kept]),
                                          _budget(settings, LIGHT_SUBDIVISION_SHARE, len(lit)))
    if capped:
        _warn_once(warned, f"subdivision stopped after adding {LIGHT_SUBDIVISION_SHARE:.0%} of max_triangles="
                           f"{settings.max_triangles}: some reflector triangles stay larger than the one-bounce "
                           "model wants (raise max_triangles)")
    reached = lights.facing_any_light(scene, out, twosided[lit][src])
    return out.select(reached), lit[src[reached]]


def _visibility_points(tris, count):
    """(N, count, 3) stratified points on each triangle at which light visibility is tested."""
    return _pulled_in(tris, np.einsum('sk,nkj->nsj', geometry.stratified_barycentrics(count), tris.vertices))


def _pulled_in(tris, points):
    """Points (N, S, 3) on each triangle pulled a hair toward its centroid, so that a shadow ray
    from them never starts on an edge."""
    return 0.999 * points + 0.001 * tris.centroids[:, None, :]


def _visibility_targets(tris, points, barycentrics, point_light):
    """(N, 4, 3): where the receivers' shadow rays toward each triangle end (before the lift off a
    curved facet): its centroid and a point toward each vertex (VIS_TOWARD_VERTEX); on a triangle
    partly in shadow, the same points of its lit part, the light-weighted means of its visibility
    points `points` (N, S, 3; `barycentrics` (S, 3)) and of those nearest each vertex. The model
    gives such a triangle its mean light over all of it. A receiver that sees only the lit part
    (a box's side looking at the floor triangles its foot stands on, part of them under it in
    the dark) would otherwise count the dark part twice: as dark and as hidden."""
    c = tris.centroids
    out = np.concatenate([c[:, None], VIS_TOWARD_VERTEX * tris.vertices + (1.0 - VIS_TOWARD_VERTEX) * c[:, None]],
                         axis=1)
    top = point_light.max(axis=1)
    partly = (top > 0) & (point_light.min(axis=1) < (1.0 - PARTLY_LIT) * top)
    w, P = point_light[partly], points[partly]
    lit_centre = np.einsum('ns,nsj->nj', w, P) / w.sum(axis=1)[:, None]
    out[partly, 0] = lit_centre
    region = np.argmax(barycentrics, axis=1)
    for k in range(3):
        wk = w * (region == k)
        total = wk.sum(axis=1)
        mean = np.einsum('ns,nsj->nj', wk, P) / np.maximum(total, 1e-300)[:, None]
        out[partly, 1 + k] = np.where(total[:, None] > 0, mean, lit_centre)
    return out


def _subdivide(scene, tris, tri_mat, table, emitters, settings, warned):
    """The reflector triangles the model can take one light and one direction per triangle
    over: the lit input triangles (`tri_mat`: material rows of `table`), subdivided in turn

    1. toward the lights (``_subdivide_for_lights``), within LIGHT_SUBDIVISION_SHARE of
       max_triangles, and split where any light's shadow boundary crosses them,
       SHADOW_SPLIT_LEVELS times at most, within the same share: a triangle half in shadow would
       otherwise shine with half its light from all of its area, also from the part in the light;
    2. toward the surfaces they exchange glossy light with (``_nearest_glossy_partner``), within
       NEAR_SUBDIVISION_SHARE more, and where glossy and curved until their normals' spread is
       small against the light's incidence (``_split_at_grazing_incidence``), within
       GRAZING_SUBDIVISION_SHARE more;
    3. along the hard shadow boundaries of point, spot and directional lights (sharp at every
       scale), down to SHADOW_SPLIT_LEVELS_HARD levels below step 1's size in all, within
       max_triangles; what such a boundary still crosses is then cut along it
       (``_cut_along_shadow_lines``), within max_triangles too.

    Without light visibility there are no shadow boundaries to split along. Returns the
    triangles and the index of the input triangle each comes from."""
    tris, src = _subdivide_for_lights(scene, tris, tri_mat, table, emitters, settings, warned)
    lit = len(np.unique(src))                    # the lit input triangles
    budget = lambda share: _budget(settings, share, lit)
    size, step1 = tris.max_edge, np.arange(len(tris))
    shadows = settings.light_visibility != 'none'
    if shadows:
        tris, s = _split_crossed(scene, tris, settings, warned, size / 2 ** SHADOW_SPLIT_LEVELS, False,
                                 budget(LIGHT_SUBDIVISION_SHARE))
        step1 = step1[s]
    tris, s = _subdivide_near_glossy_partners(scene, tris, tri_mat[src[step1]], table, settings, warned,
                                              budget(LIGHT_SUBDIVISION_SHARE + NEAR_SUBDIVISION_SHARE))
    step1 = step1[s]
    tris, s = _split_at_grazing_incidence(tris, tri_mat[src[step1]], table, emitters, settings, warned,
                                          budget(LIGHT_SUBDIVISION_SHARE + NEAR_SUBDIVISION_SHARE
                                                 + GRAZING_SUBDIVISION_SHARE))
    step1 = step1[s]
    if shadows:
        tris, s = _split_crossed(scene, tris, settings, warned, size[step1] / 2 ** SHADOW_SPLIT_LEVELS_HARD,
                                 True, budget(1.0))
        step1 = step1[s]
        tris, s = _cut_along_shadow_lines(scene, tris, settings, warned, budget(1.0))
        step1 = step1[s]
    return tris, src[step1]


def _subdivide_near_glossy_partners(scene, tris, tri_mat, table, settings, warned, budget):
    """Subdivide the triangles (`tri_mat`: their material rows of `table`) until each is small
    against the distance to the nearest surface it exchanges glossy light with (EXTENT_RATIO_NEAR;
    ``_nearest_glossy_partner``), to at most `budget` triangles; returns the triangles and the
    index of the input triangle each comes from."""
    glossy = table['specular'][tri_mat].max(axis=1) > 0
    twosided = table['twosided'][tri_mat] > 0
    smallest = MIN_EXTENT_SCENE * _scene_diagonal(scene)

    def target(cur, src):
        near = _nearest_glossy_partner(scene, cur, glossy[src], twosided[src])
        return np.maximum(EXTENT_RATIO_NEAR * near, smallest)

    out, src, capped = geometry.subdivide(tris, target, budget)
    if capped:
        _warn_once(warned, f"the subdivision toward nearby glossy surfaces stopped at {budget} triangles "
                           f"(max_triangles={settings.max_triangles}; raise max_triangles)")
    return out, src


def _split_at_grazing_incidence(tris, tri_mat, table, emitters, settings, warned, budget):
    """Split the glossy triangles on curved surfaces (`tri_mat`: their material rows of `table`)
    until their vertex normals differ by at most GRAZING_SPREAD times the cosine of the light's
    incidence (``Triangles.normal_spread``, ``lights.incidence_cosine``), to at most `budget`
    triangles; returns the triangles and the index of the input triangle each comes from."""
    glossy = table['specular'][tri_mat].max(axis=1) > 0

    def target(cur, src):
        edge = np.full(len(cur), np.inf)
        spread = np.where(glossy[src], cur.normal_spread, 0.0)
        curved = np.nonzero(spread > 0)[0]
        cos = lights.incidence_cosine(cur.centroids[curved], cur.shading_normals[curved], emitters)
        # the normals' spread shrinks with the edge: the edge at which it is the allowed one
        edge[curved] = cur.max_edge[curved] * GRAZING_SPREAD * np.maximum(cos, COS_GRAZING_MIN) / spread[curved]
        return edge

    out, src, capped = geometry.subdivide(tris, target, budget)
    if capped:
        _warn_once(warned, f"the split of glossy triangles lit at grazing incidence stopped at {budget} triangles "
                           f"(max_triangles={settings.max_triangles}; raise max_triangles)")
    return out, src


def _cut_along_shadow_lines(scene, tris, settings, warned, budget):
    """Cut each triangle that a hard shadow boundary still crosses along it: where the light
    changes once along each of two of its edges (SHADOW_EDGE_SAMPLES points on each, the change
    then found by SHADOW_EDGE_BISECTIONS bisections), the triangle is cut along the segment
    between the two places; the boundary taken as straight across the triangle. The model gives
    a triangle one radiance over all of it: a receiver that sees only its lit part (a ring's face
    just above the floor at its foot, where the floor runs on under the ring in the dark) found
    it as dark as its mean, half of it at the foot. A triangle the boundary crosses otherwise (a
    shadow's corner, a curved edge) is left whole. Returns the triangles (a cut one as three) and
    the index of the input triangle each comes from. Each cut adds two triangles; where
    `budget` (triangles in all) leaves room for fewer, the largest crossed triangles are cut."""
    crossed = lights.shadow_crossed(scene, tris, _visibility_points(tris, settings.visibility_samples), hard_only=True)
    room = max((budget - len(tris)) // 2, 0)
    if crossed.sum() > room:
        _warn_once(warned, f"{int(crossed.sum()) - room} triangles that a hard shadow boundary crosses are not "
                           f"cut along it (max_triangles={settings.max_triangles}; raise max_triangles)")
        keep = np.nonzero(crossed)[0][np.argsort(-tris.areas[crossed])[:room]]
        crossed = np.zeros(len(tris), bool)
        crossed[keep] = True
    index = np.nonzero(crossed)[0]
    if len(index) == 0:
        return tris, np.arange(len(tris))
    part = tris.select(crossed)
    start, end = part.vertices, np.roll(part.vertices, -1, axis=1)     # edge k: vertex k -> k + 1

    def light_along_edges(t):
        """(n, 3, m): the light at parameters t (n, 3, m) along each edge."""
        p = start[:, :, None] + t[..., None] * (end - start)[:, :, None]
        return lights.hard_light_at_points(scene, part, _pulled_in(part, p.reshape(len(part), -1, 3))).reshape(t.shape)

    t = np.linspace(0.0, 1.0, SHADOW_EDGE_SAMPLES)                  # the vertices included
    light = light_along_edges(np.broadcast_to(t, (len(part), 3, SHADOW_EDGE_SAMPLES)))
    half = 0.5 * (light.min(axis=(1, 2)) + light.max(axis=(1, 2)))[:, None, None]
    lit = light > half
    changes = (lit[:, :, 1:] != lit[:, :, :-1]).sum(axis=2)           # (n, 3)
    # one change on each of two edges: the lone vertex is the one they share
    ok = (np.sort(changes, axis=1) == [0, 1, 1]).all(axis=1)
    first = np.argmax(lit[:, :, 1:] != lit[:, :, :-1], axis=2)        # the sample before the change
    t_lo, t_hi = t[first], t[np.minimum(first + 1, SHADOW_EDGE_SAMPLES - 1)]
    lit_lo = np.take_along_axis(lit, first[..., None], axis=2)[..., 0]
    for _ in range(SHADOW_EDGE_BISECTIONS):
        mid = 0.5 * (t_lo + t_hi)
        same = (light_along_edges(mid[..., None]) > half)[..., 0] == lit_lo
        t_lo, t_hi = np.where(same, mid, t_lo), np.where(same, t_hi, mid)
    cross = 0.5 * (t_lo + t_hi)                                      # along edge k from vertex k
    rows = np.arange(len(part))
    lone = (np.argmin(changes, axis=1) + 2) % 3                      # the vertex off the uncrossed edge
    # edge `lone` runs lone -> lone+1 (t from lone); edge lone-1 runs lone-1 -> lone (t from lone-1)
    t_next = cross[rows, lone]
    t_prev = 1.0 - cross[rows, (lone + 2) % 3]
    pieces, piece_src = geometry.cut_through_edges(part.select(ok), lone[ok], t_next[ok], t_prev[ok])
    index = index[ok]
    whole = np.setdiff1d(np.arange(len(tris)), index)
    out = geometry.Triangles(*(np.concatenate([getattr(tris, f)[whole], getattr(pieces, f)])
                               for f in ('vertices', 'normals', 'bulge')))
    return out, np.concatenate([whole, index[piece_src]])


def _split_crossed(scene, tris, settings, warned, smallest, hard_only, budget):
    """One pass of ``_split_shadow_boundaries``: split the crossed triangles (by the hard
    boundaries only, or by all) until their longest edge is down to `smallest` (per triangle)."""
    def target(cur, src):
        # only the triangles still above their smallest size are traced
        split = cur.max_edge > 1.01 * smallest[src]
        if split.any():
            part = cur.select(split)
            split[split] = lights.shadow_crossed(scene, part, _visibility_points(part, settings.visibility_samples),
                                                 hard_only=hard_only)
        return np.where(split, 0.5 * cur.max_edge, np.inf)

    out, src, capped = geometry.subdivide(tris, target, budget)
    if capped:
        _warn_once(warned, f"the splitting of triangles that shadow boundaries cross stopped at {budget} "
                           f"triangles (max_triangles={settings.max_triangles}; raise max_triangles)")
    return out, src


def _budget(settings, share, base):
    """Triangles a subdivision stage may leave: the `base` lit input triangles and `share` of
    max_triangles more. max_triangles caps what subdivision adds, so that a dense mesh's own
    triangles do not use it up (a 40000-triangle sphere left its floor unsplit: two triangles
    for the floor's whole light and shadow, indirect rel L1 0.37)."""
    return base + int(share * settings.max_triangles)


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
