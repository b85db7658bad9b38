"""Imperfect shadow maps for reflector -> receiver visibility (Ritschel et al. 2008; ALGORITHM.md §7.2).

Pre-render (numpy): ``vpl_count`` virtual point lights (VPLs) are placed on the reflectors, half
of the weight by area and half by reflected power. Each VPL gets two paraboloid depth maps, one
per hemisphere of its facet normal, of ``ism_resolution``² texels, made by splatting a sparse,
fresh random set of points on every surface of the scene (nearest depth per texel) and filling
the holes by pull-push. The points are sampled per VPL in proportion to the solid angle of the
surface there, not by area as in the original method: uniform-area points leave a small occluder
near a VPL (a card over the floor) with a few points over hundreds of texels, whose holes show
the surfaces behind it, and pull-push fills holes but cannot tell them from such see-through
texels. Every reflector element (triangle or tree node) keeps
its three nearest VPLs (in the tree's 6-D metric of position and normal) and the barycentric
weights of its centre projected into their plane.

Render time (Dr.Jit): the visibility of element e from receiver x is the weighted sum of the
three VPLs' depth tests ‖x - v_k‖ <= depth_k(x) + bias, each bilinearly filtered over 2 x 2
texels (percentage-closer), so that it is smooth across the map.

Conventions: a VPL's frame is (s, t, n), n the facet normal; the hemisphere of x is the sign of
n.(x - v); paraboloid coordinates of a unit direction d in that hemisphere's frame are
(d_s, d_t) / (1 + |d_n|) in [-1, 1]²; depths are distances in scene units, inf where empty.
"""
import logging
from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi

from .. import geometry, reflected_light, scene_order
from ..device_arrays import to_device

log = logging.getLogger("sgreflect")

#: Points splatted per texel of a VPL's two maps: sparse on purpose, pull-push fills the holes.
POINTS_PER_TEXEL = 2.0
#: Occluders are sampled per facet, facets no longer than this fraction of the scene diagonal...
OCCLUDER_EDGE = 1.0 / 32.0
#: ... and no more than this many of them.
OCCLUDER_BUDGET = 20000
#: Pull averages, per 2 x 2 block, the samples within this relative depth of the block's nearest.
PULL_RANGE = 0.1
#: Depth-test bias, relative to the distance: a constant part, and a slope part in texels (a
#: surface at angle theta to the view spans tan(theta) x the texel's angle of relative depth,
#: of which the nearest sample of a texel lies up to about half below its centre).
DEPTH_BIAS, SLOPE_BIAS = 0.02, 0.75
#: The slope bias stops growing at this cosine of the angle to the receiver's normal.
COS_MIN = 0.1
#: Share of the VPLs placed by area; the rest by reflected power.
AREA_SHARE = 0.5
#: VPL origins sit this fraction of the scene diagonal off their facet (or its bulge, if larger).
LIFT = 1e-4


@dataclass
class VPLs:
    """position (V, 3); frame (V, 3, 3): rows s, t, n (n the facet normal); lift (V,): offset of
    the maps' origins off the facet, along +n for the front map and -n for the back one."""
    position: np.ndarray
    frame: np.ndarray
    lift: np.ndarray


class SurfaceSampler:
    """Points on every shape of the scene (the occluders), split into facets no longer than
    OCCLUDER_EDGE x the scene diagonal (at most OCCLUDER_BUDGET of them)."""

    def __init__(self, scene, diagonal):
        tris = []
        for placed in scene_order.shapes(scene):
            try:
                tris.append(geometry.shape_triangles(placed.shape, placed.to_world))
            except ValueError as e:
                log.warning("sgreflect: %s; it casts no shadow in the imperfect shadow maps", e)
        V = np.concatenate([t.vertices for t in tris]) if tris else np.zeros((0, 3, 3))
        facets = geometry.Triangles(V, V, np.zeros(len(V)))
        facets, _, _ = geometry.subdivide(facets, lambda cur, src: np.full(len(cur), OCCLUDER_EDGE * diagonal),
                                          OCCLUDER_BUDGET)
        self.vertices, self.normals = facets.vertices, facets.face_normals
        self.centroids, self.areas = facets.centroids, facets.areas
        self.cdf = np.cumsum(self.areas) / max(self.areas.sum(), 1e-300)

    def sample(self, count, rng):
        """(count, 3) points uniform by area, and their facet normals."""
        t = np.minimum(np.searchsorted(self.cdf, rng.random(count)), len(self.cdf) - 1)
        return _point_in(self.vertices[t], rng), self.normals[t]

    def sample_seen_from(self, origins, count, rng):
        """`count` points for each origin (O, 3), (O * count, 3) origin-major: facets chosen in
        proportion to the solid angle they subtend there (area / distance^2, the distance kept
        above the facet's size), so that near occluders get as many points per texel of a map at
        the origin as far ones."""
        d2 = ((self.centroids[None] - origins[:, None]) ** 2).sum(-1)
        w = self.areas[None] / np.maximum(d2, self.areas[None])
        cdf = np.cumsum(w, axis=1)
        cdf /= cdf[:, -1:]
        u = rng.random((len(origins), count))
        t = np.minimum(np.stack([np.searchsorted(c, ui) for c, ui in zip(cdf, u)]), len(self.areas) - 1).ravel()
        return _point_in(self.vertices[t], rng)


def _point_in(V, rng):
    """One uniform random point in each triangle of V (n, 3, 3)."""
    u, v = rng.random((2, len(V)))
    su = np.sqrt(u)
    return (1 - su)[:, None] * V[:, 0] + (su * (1 - v))[:, None] * V[:, 1] + (su * v)[:, None] * V[:, 2]


def place_vpls(tris, weights, count, lift, rng):
    """`count` VPLs on triangles `tris` (geometry.Triangles), by systematic sampling of the
    weights (N,) in the given triangle order (spatially coherent for tree order), at a random
    point of each chosen triangle. lift: minimum offset of the maps' origins (scene units)."""
    cdf = np.cumsum(weights) / weights.sum()
    t = np.minimum(np.searchsorted(cdf, (np.arange(count) + rng.random()) / count), len(cdf) - 1)
    n = tris.face_normals[t]
    return VPLs(_point_in(tris.vertices[t], rng), geometry.orthonormal_frames(n), np.maximum(tris.bulge[t], lift))


def placement_weights(areas, diffuse, lobe_amplitude, lobe_sharpness):
    """VPL weights (N,): AREA_SHARE by area, the rest by reflected power
    (``reflected_light.reflected_power``)."""
    power = reflected_light.reflected_power(areas, diffuse, lobe_amplitude, lobe_sharpness)
    share = lambda w: w / w.sum() if w.sum() > 0 else np.full(len(w), 1.0 / len(w))
    return AREA_SHARE * share(areas) + (1 - AREA_SHARE) * share(power)


def depth_maps(sampler, vpls, resolution, rng, chunk=16):
    """(V, 2, R, R) float32 nearest distance per texel of each VPL's front and back paraboloid
    map (inf where nothing is seen), holes filled by pull-push. R must be a power of two."""
    V, R = len(vpls.position), resolution
    per_map = int(POINTS_PER_TEXEL * 2 * R * R)
    depth = np.full(V * 2 * R * R, np.inf)
    for first in range(0, V, chunk):
        k = np.arange(first, min(V, first + chunk))
        P = sampler.sample_seen_from(vpls.position[k], per_map, rng)
        vpl = np.repeat(k, per_map)
        frame = vpls.frame[vpl]
        back = np.einsum('ij,ij->i', P - vpls.position[vpl], frame[:, 2]) < 0
        origin = vpls.position[vpl] + frame[:, 2] * np.where(back, -vpls.lift[vpl], vpls.lift[vpl])[:, None]
        local = np.einsum('ijk,ik->ij', frame, P - origin)
        dist = np.linalg.norm(local, axis=1)
        lz = np.abs(local[:, 2])
        ok = (dist > 0) & (np.sign(local[:, 2]) == np.where(back, -1.0, 1.0))
        ix = np.clip(((local[:, 0] / (dist + lz) + 1) * 0.5 * R).astype(np.int64), 0, R - 1)
        iy = np.clip(((local[:, 1] / (dist + lz) + 1) * 0.5 * R).astype(np.int64), 0, R - 1)
        texel = ((vpl * 2 + back) * R + iy) * R + ix
        np.minimum.at(depth, texel[ok], dist[ok])
    return pull_push(depth.reshape(V * 2, R, R)).reshape(V, 2, R, R).astype(np.float32)


def pull_push(depth):
    """Fill the empty (inf) texels of each map (M, R, R): pull builds a pyramid of 2 x 2 means
    over the samples near each block's nearest (PULL_RANGE), push fills a level's empty texels
    from the next coarser level with bilinear weights 9/3/3/1. A map with no sample stays inf."""
    levels = [depth]
    while levels[-1].shape[-1] > 1:
        d = levels[-1]
        M, r = d.shape[0], d.shape[1] // 2
        block = d.reshape(M, r, 2, r, 2).transpose(0, 1, 3, 2, 4).reshape(M, r, r, 4)
        near = block.min(axis=-1, keepdims=True)
        keep = np.isfinite(block) & (block <= near * (1 + PULL_RANGE))
        count = keep.sum(axis=-1)
        mean = np.where(keep, block, 0.0).sum(axis=-1) / np.maximum(count, 1)
        levels.append(np.where(count > 0, mean, np.inf))
    for level in range(len(levels) - 2, -1, -1):
        fine = levels[level]
        levels[level] = np.where(np.isfinite(fine), fine, _upsample(levels[level + 1]))
    return levels[0]


def _upsample(coarse):
    """Bilinear 2x upsampling (M, r, r) -> (M, 2r, 2r), edges clamped: each fine texel takes 3/4
    of its coarse parent and 1/4 of the neighbour on its side, per axis (9/3/3/1 in 2-D)."""
    def axis(a, ax):
        pad = [(0, 0)] * a.ndim
        pad[ax] = (1, 1)
        p = np.pad(a, pad, mode='edge')
        take = lambda lo: np.take(p, np.arange(lo, lo + a.shape[ax]), axis=ax)
        low, mid, high = take(0), take(1), take(2)
        out = np.stack([0.75 * mid + 0.25 * low, 0.75 * mid + 0.25 * high], axis=ax + 1)
        shape = list(a.shape)
        shape[ax] *= 2
        return out.reshape(shape)
    return axis(axis(coarse, 1), 2)


def nearest_vpls(centres, normals, vpls, normal_scale, chunk=4096):
    """The three nearest VPLs of each element (centres, unit normals (E, 3)) in the 6-D metric
    |dp|^2 + normal_scale^2 |dn|^2, and the barycentric weights (E, 3) of the centre projected
    into the plane of the three (negative ones clamped to 0, then renormalised); inverse-distance
    weights where the three are (nearly) collinear or coincide."""
    P, Nv = vpls.position, vpls.frame[:, 2]
    k = min(3, len(P))
    idx = np.zeros((len(centres), 3), np.int64)
    for a in range(0, len(centres), chunk):
        c, n = centres[a:a + chunk], normals[a:a + chunk]
        d2 = ((c[:, None, :] - P[None]) ** 2).sum(-1) + normal_scale ** 2 * ((n[:, None, :] - Nv[None]) ** 2).sum(-1)
        near = np.argpartition(d2, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d2, near, axis=1), axis=1)
        idx[a:a + chunk, :k] = np.take_along_axis(near, order, axis=1)
    if k < 3:
        idx[:, k:] = idx[:, :1]
    v = P[idx]                                           # (E, 3, 3)
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    cross = np.cross(e1, e2)
    area2 = np.linalg.norm(cross, axis=1)
    scale2 = np.maximum((e1 ** 2).sum(1), (e2 ** 2).sum(1))
    degenerate = area2 <= 1e-3 * np.maximum(scale2, 1e-300)
    nv = cross / np.maximum(area2, 1e-300)[:, None]
    q = centres - np.einsum('ij,ij->i', centres - v[:, 0], nv)[:, None] * nv
    # barycentrics of q: the areas of the sub-triangles opposite each vertex, signed along nv
    sub = lambda a, b: np.einsum('ij,ij->i', np.cross(a - q, b - q), nv)
    bary = np.stack([sub(v[:, 1], v[:, 2]), sub(v[:, 2], v[:, 0]), sub(v[:, 0], v[:, 1])], axis=1)
    bary = np.maximum(bary, 0.0)
    inv_dist = 1.0 / np.maximum(np.linalg.norm(centres[:, None, :] - v, axis=2), 1e-12)
    w = np.where((degenerate | (bary.sum(1) <= 0))[:, None], inv_dist, bary)
    if k < 3:
        w[:, k:] = 0.0
    return idx, w / w.sum(axis=1, keepdims=True)


def build(scene, sampler, tris, weights, element_centres, element_normals, count, resolution,
          normal_scale, diagonal, seed=0):
    """Device buffers of the imperfect shadow maps: VPLs on `tris` (placed by `weights`), their
    maps, and each element's three VPLs and weights."""
    rng = np.random.default_rng(seed)
    vpls = place_vpls(tris, weights, count, LIFT * diagonal, rng)
    depth = depth_maps(sampler, vpls, resolution, rng)
    idx, w = nearest_vpls(element_centres, element_normals, vpls, normal_scale)
    return {**map_buffers(vpls, depth), 'ism_vpl': to_device(mi.UInt32, idx, np.uint32),
            'ism_weight': to_device(mi.Float, w, np.float32)}


def map_buffers(vpls, depth):
    """Device buffers of the VPLs and their maps (V, 2, R, R), as ``vpl_visibility`` reads them."""
    f32 = lambda a: to_device(mi.Float, a, np.float32)
    return {'vpl_position': f32(vpls.position), 'vpl_frame': f32(vpls.frame.reshape(-1, 9)),
            'vpl_lift': f32(vpls.lift), 'ism_depth': f32(np.minimum(depth, 3e38)),
            'ism_resolution': dr.opaque(mi.UInt32, depth.shape[-1])}


def vpl_visibility(b, k, x, n, active):
    """Visibility (Float in [0, 1]) of VPL k (UInt32) from receivers at x (Point3f) with normal n:
    the depth test, bilinearly filtered over the 2 x 2 nearest texels of k's map.

    Each texel is tested against the depth of the receiver's tangent plane along the texel's
    centre direction (not against the receiver's own depth), so that a planar receiver does not
    shadow itself across the filter's footprint; what is left is the spread of depths within one
    texel (SLOPE_BIAS) and a constant DEPTH_BIAS."""
    R = b['ism_resolution']
    Rf = mi.Float(R)
    p = dr.gather(mi.Point3f, b['vpl_position'], k, active)
    s = dr.gather(mi.Vector3f, b['vpl_frame'], 3 * k, active)
    t = dr.gather(mi.Vector3f, b['vpl_frame'], 3 * k + 1, active)
    nv = dr.gather(mi.Vector3f, b['vpl_frame'], 3 * k + 2, active)
    lift = dr.gather(mi.Float, b['vpl_lift'], k, active)
    back = dr.dot(x - p, nv) < 0
    nv = dr.select(back, -nv, nv)             # the hemisphere's own frame (s, t, nv)
    o = p + nv * lift
    d = x - o
    height = dr.dot(d, n)                     # the receiver plane: points q with n.(q - o) = height
    dist = dr.norm(d)
    inv = 1.0 / dr.maximum(dist + dr.dot(d, nv), 1e-30)
    # continuous texel coordinates, texel centres at integers
    u = (dr.dot(d, s) * inv + 1.0) * 0.5 * Rf - 0.5
    v = (dr.dot(d, t) * inv + 1.0) * 0.5 * Rf - 0.5
    u0, v0 = dr.floor(u), dr.floor(v)
    fu, fv = u - u0, v - v0
    base = (2 * k + dr.select(back, mi.UInt32(1), mi.UInt32(0))) * R
    seen = mi.Float(0.0)
    for du, dv, weight in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                           (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        ix = dr.clip(mi.Int32(u0) + du, 0, mi.Int32(R) - 1)
        iy = dr.clip(mi.Int32(v0) + dv, 0, mi.Int32(R) - 1)
        # the texel centre's direction (inverse paraboloid map)
        a = (mi.Float(ix) + 0.5) * (2.0 / Rf) - 1.0
        c = (mi.Float(iy) + 0.5) * (2.0 / Rf) - 1.0
        r2 = a * a + c * c
        w = (s * (2.0 * a) + t * (2.0 * c) + nv * (1.0 - r2)) / (1.0 + r2)
        cos = dr.dot(w, n)
        plane = dr.select(cos * height > 0, height / cos, dr.inf)   # inf: the plane is not met
        texel = 2.0 * (1.0 + dr.dot(w, nv)) / Rf                    # angular size of the texel
        tan = dr.safe_sqrt(1.0 - cos * cos) / dr.maximum(dr.abs(cos), COS_MIN)
        reach = plane * (1.0 - DEPTH_BIAS - SLOPE_BIAS * texel * tan)
        depth = dr.gather(mi.Float, b['ism_depth'], (base + mi.UInt32(iy)) * R + mi.UInt32(ix), active)
        seen += dr.select(reach <= depth, weight, 0.0)
    return dr.select(active, seen, 0.0)


def visibility(b, e, x, n, active):
    """Visibility of reflector element e (UInt32) from receivers at x with normal n: its three
    VPLs' tests blended with the element's weights."""
    seen = mi.Float(0.0)
    for i in range(3):
        w = dr.gather(mi.Float, b['ism_weight'], 3 * e + i, active)
        on = active & (w > 0)
        k = dr.gather(mi.UInt32, b['ism_vpl'], 3 * e + i, on)
        seen += dr.select(on, w * vpl_visibility(b, k, x, n, on), 0.0)
    return seen
