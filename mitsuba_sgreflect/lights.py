"""Light arriving at the reflector triangles, from Mitsuba's own emitters (pre-render, once per scene).

Every emitter is asked through ``Emitter.sample_direction`` from each triangle's centroid, so that
point, spot (with its falloff), directional and area lights all give exactly what Mitsuba's
direct integrator would see there:

- delta lights (point, spot, directional): one sample, a point light (SG sharpness infinite);
- area lights: ``area_samples`` stratified samples (a k x k grid of cell centres of Mitsuba's own
  sampling of the emitter, 16 by default), each with its own shadow test, merged per triangle
  into one SG light: its axis the mean direction, its width the spread of the samples plus their
  own solid angles, its irradiance their sum. One lobe per triangle and area light keeps the
  kernel as cheap as for a point light; the price is that a large light close to a sharp
  reflector is reflected as a round blob rather than with its own outline;
- environment lights light the scene directly only: their one-bounce light is not simulated
  (logged by the integrator).

Visibility toward each light sample is the fraction of ``points`` (stratified points on the
triangle) whose shadow ray reaches the sample (``raytrace``), the mean of a variance shadow map
of the sample over them (``vsm``; ``visibility.vsm``), or 1 (``none``).
"""
from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi

from . import scene_order
from .visibility import plan, raytrace, vsm


@dataclass
class IncidentLight:
    """One row per (triangle, light sample) that delivers light.

    direction: unit vector from the triangle's centroid toward the light sample (for an area
        light: the axis of the SG light its samples were merged into).
    irradiance: (rgb) irradiance on a plane facing the sample, W/m^2 (no cosine), already
        multiplied by the sample's weight 1/K and by its visibility.
    inv_sharpness: 1/lambda of the sample seen as an SG light; 0 for point and directional lights.
    distance: from the centroid to the light sample (for an area light: the irradiance-weighted
        mean over its samples; inf for directional lights), in scene units.
    light: index of the emitter in ``reflecting_emitters(scene)``.
    """
    triangle: np.ndarray
    direction: np.ndarray
    irradiance: np.ndarray
    inv_sharpness: np.ndarray
    distance: np.ndarray
    light: np.ndarray


def reflecting_emitters(scene):
    """Emitters whose light can be reflected (everything but environment lights), in
    ``scene_order``."""
    return [e for e in scene_order.emitters(scene) if not e.is_environment()]


def is_delta(emitter):
    """Point, spot or directional light: one sample, reflected as a point light."""
    return mi.has_flag(emitter.flags(), mi.EmitterFlags.DeltaPosition) or \
        mi.has_flag(emitter.flags(), mi.EmitterFlags.DeltaDirection)


def _emitter_samples(emitter, area_samples):
    """Stratified 2-D sample values for one emitter: one for delta lights, k x k for the rest."""
    delta = is_delta(emitter)
    k = 1 if delta else max(1, int(round(np.sqrt(area_samples))))
    g = (np.arange(k) + 0.5) / k
    u, v = np.meshgrid(g, g, indexing='ij')
    return np.stack([u.ravel(), v.ravel()], axis=1), delta


def sample_emitter(emitter, points, normals, uv):
    """``Emitter.sample_direction`` from every point (N, 3) with normal (N, 3) for every 2-D
    sample value of uv (K, 2): (DirectionSample3f, spectrum), N*K lanes, point-major."""
    N, K = len(points), len(uv)
    it = dr.zeros(mi.Interaction3f, N * K)
    it.p = mi.Point3f(*np.repeat(points, K, axis=0).T.astype(np.float32))
    it.n = mi.Normal3f(*np.repeat(normals, K, axis=0).T.astype(np.float32))
    return emitter.sample_direction(it, mi.Point2f(*np.tile(uv, (N, 1)).T.astype(np.float32)))


def incident_light(scene, centroids, face_normals, vis_points, bulge, area_samples, visibility,
                   vsm_resolution=512):
    """Light at each triangle from every reflecting emitter.

    centroids, face_normals: (N, 3); vis_points: (N, S, 3) points on each triangle at which light
    visibility is tested, lifted `bulge` (N,) off the facet toward the light (see Triangles.bulge);
    visibility: 'raytrace' (a shadow ray from every point), 'vsm' (variance shadow maps of
    `vsm_resolution`, built only for lights that probe rays find can be blocked) or 'none'.
    Returns the IncidentLight rows and the light reaching each visibility point, (N, S): the
    lights' irradiance at the centroid (mean over RGB) times each point's visibility, summed.
    """
    N, S = vis_points.shape[:2]
    rows = []
    point_light = np.zeros((N, S))
    for index, emitter in enumerate(reflecting_emitters(scene)):
        uv, delta = _emitter_samples(emitter, area_samples)
        K = len(uv)
        tri = np.repeat(np.arange(N), K)
        ds, spec = sample_emitter(emitter, centroids, face_normals, uv)
        d, target = _rows(ds.d, N * K), _rows(ds.p, N * K)
        E = _rows(spec, N * K) / K
        directional = mi.has_flag(emitter.flags(), mi.EmitterFlags.DeltaDirection)
        dist = np.full(N * K, np.inf) if directional else \
            np.broadcast_to(np.asarray(ds.dist.numpy(), np.float64).reshape(-1), (N * K,)).copy()
        if delta:
            inv_lambda = np.zeros(N * K)
        else:
            pdf = np.broadcast_to(np.asarray(ds.pdf.numpy(), np.float64).reshape(-1), (N * K,))
            # A sample stands for 1/(K pdf) sr of the light; an SG with that integral has lambda = 2 pi K pdf.
            inv_lambda = np.where(pdf > 0, 1.0 / (2 * np.pi * K * np.maximum(pdf, 1e-30)), 0.0)
        vis = np.ones((N * K, S))                                  # per (triangle, sample), point
        if visibility != 'none':
            p, n, tgt = _shadow_rays(vis_points, face_normals, bulge, target, centroids, K, directional)
            if visibility == 'raytrace':
                vis = raytrace.unblocked(scene, p.reshape(-1, 3), n.reshape(-1, 3), tgt.reshape(-1, 3))
                vis = vis.reshape(N * K, S).astype(np.float64)
            elif plan.light_can_be_blocked(scene, index, emitter, p, n, tgt):
                normals = _rows(ds.n, N * K)
                ref = np.argmin(np.linalg.norm(centroids - centroids.mean(axis=0), axis=1))
                maps = vsm.light_maps(scene, emitter, target.reshape(N, K, 3)[ref],
                                      normals.reshape(N, K, 3)[ref], vsm_resolution)
                vis = np.stack([maps[k].visibility(p[k::K].reshape(-1, 3)).reshape(N, S) for k in range(K)],
                               axis=1).reshape(N * K, S)
        E = np.where(np.isfinite(E), E, 0.0)
        point_light += (E.mean(axis=1)[:, None] * vis).reshape(N, K, S).sum(axis=1)
        E = E * vis.mean(axis=1)[:, None]
        if K > 1:
            d, E, inv_lambda, dist = _merge_samples(d.reshape(N, K, 3), E.reshape(N, K, 3),
                                                    inv_lambda.reshape(N, K), dist.reshape(N, K), face_normals)
            tri = np.arange(N)
        keep = E.max(axis=1) > 0
        rows.append(IncidentLight(tri[keep], d[keep], E[keep], inv_lambda[keep], dist[keep],
                                  np.full(int(keep.sum()), index)))
    if not rows:
        return IncidentLight(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                             np.zeros(0, np.int64)), point_light
    return IncidentLight(*(np.concatenate([getattr(r, f) for r in rows])
                           for f in ('triangle', 'direction', 'irradiance', 'inv_sharpness', 'distance', 'light'))), \
        point_light


def _merge_samples(d, E, inv_lambda, dist, normals):
    """One SG light per triangle from its K samples of an area light (d, E: (N, K, 3)).

    Axis: the irradiance-weighted mean direction; width: the spread of the sample directions
    (von Mises-Fisher estimate 1/lambda = (1 - r^2) / (r (3 - r^2)) from the mean resultant
    length r) plus the samples' own mean width; irradiance: the sum, scaled so that the merged
    light gives the triangle the same cosine-weighted irradiance as its samples; distance: the
    irradiance-weighted mean of the samples'.
    """
    w = E.sum(axis=2)
    W = w.sum(axis=1)
    m = np.einsum('nk,nkj->nj', w, d) / np.maximum(W, 1e-300)[:, None]
    r = np.clip(np.linalg.norm(m, axis=1), 1e-6, 1 - 1e-9)
    axis = m / r[:, None]
    inv_spread = (1 - r * r) / (r * (3 - r * r))
    inv = inv_spread + np.einsum('nk,nk->n', w, inv_lambda) / np.maximum(W, 1e-300)
    cos_k = np.maximum(np.einsum('nkj,nj->nk', d, normals), 0.0)
    cos_axis = np.abs(np.einsum('nj,nj->n', axis, normals))
    scale = np.einsum('nk,nk->n', w, cos_k) / np.maximum(W * cos_axis, 1e-12)
    scale = np.where(cos_axis > 1e-3, np.minimum(scale, 4.0), 1.0)
    distance = np.einsum('nk,nk->n', w, dist) / np.maximum(W, 1e-300)
    return axis, E.sum(axis=1) * scale[:, None], inv, np.where(W > 0, distance, 1.0)


def shadow_crossed(scene, tris, points, area_samples=4, hard_only=False):
    """(N,) bool: triangles that a shadow boundary crosses, i.e. where for some light sample (a
    k x k grid of ``area_samples`` per area light) some of `points` (N, S, 3) on the triangle see
    it and others do not; with `hard_only`, the boundaries of point, spot and directional lights
    only (sharp, where an area light's penumbra spreads its edge). Shadow rays as in
    ``incident_light`` (lifted off curved facets)."""
    crossed = np.zeros(len(tris), bool)
    for E, vis in _sample_visibility(scene, tris, points, area_samples, hard_only):
        crossed |= ((E > 0) & vis.any(axis=2) & ~vis.all(axis=2)).any(axis=1)
    return crossed


def hard_light_at_points(scene, tris, points):
    """(N, S): the irradiance (mean over RGB) of the point, spot and directional lights at each
    triangle's centroid, times whether each of `points` (N, S, 3) sees them, summed over the lights."""
    light = np.zeros(points.shape[:2])
    for E, vis in _sample_visibility(scene, tris, points, 1, True):
        light += np.einsum('nk,nks->ns', E, vis)
    return light


def _sample_visibility(scene, tris, points, area_samples, hard_only):
    """For each reflecting emitter (with `hard_only`, each point, spot and directional one): the
    irradiance (mean over RGB) of its K samples at each triangle's centroid, (N, K), and whether
    each of `points` (N, S, 3) sees each sample, (N, K, S) bool."""
    N, S = points.shape[:2]
    for emitter in reflecting_emitters(scene):
        if hard_only and not is_delta(emitter):
            continue
        uv, _ = _emitter_samples(emitter, area_samples)
        K = len(uv)
        ds, spec = sample_emitter(emitter, tris.centroids, tris.face_normals, uv)
        directional = mi.has_flag(emitter.flags(), mi.EmitterFlags.DeltaDirection)
        p, n, tgt = _shadow_rays(points, tris.face_normals, tris.bulge, _rows(ds.p, N * K), tris.centroids,
                                 K, directional)
        vis = raytrace.unblocked(scene, p.reshape(-1, 3), n.reshape(-1, 3), tgt.reshape(-1, 3))
        E = np.nan_to_num(_rows(spec, N * K).mean(axis=1), nan=0.0, posinf=0.0)
        yield E.reshape(N, K), vis.reshape(N, K, S)


def facing_any_light(scene, tris, twosided, delta_facing=False):
    """Triangles that some reflecting light reaches on a side that reflects (no shadow test).

    Tested at the centroid and at three points near the vertices, with 4 samples per area light.
    With `delta_facing`, a point that faces a delta light counts though the light gives it
    nothing (a spot's cone or a projector's frustum can fall between the four points).
    """
    if not len(tris):
        return np.zeros(0, bool)
    pts = np.concatenate([tris.centroids[:, None, :], 0.9 * tris.vertices + 0.1 * tris.centroids[:, None, :]], axis=1)
    n = tris.face_normals
    P, M = pts.reshape(-1, 3), np.repeat(n, 4, axis=0)
    lit = np.zeros(len(P), bool)
    for emitter in reflecting_emitters(scene):
        uv, _ = _emitter_samples(emitter, 4)
        K = len(uv)
        ds, spec = sample_emitter(emitter, P, M, uv)
        E = _rows(spec, len(P) * K).max(axis=1)
        cos = np.einsum('ij,ij->i', _rows(ds.d, len(P) * K), np.repeat(M, K, axis=0))
        reached = (E > 0) | (delta_facing and is_delta(emitter))
        ok = reached & ((cos > 0) | np.repeat(np.repeat(twosided, 4), K))
        lit |= ok.reshape(len(P), K).any(axis=1)
    return lit.reshape(len(tris), 4).any(axis=1)


def incidence_cosine(points, normals, emitters):
    """(N,) smallest |cos| between each normal (N, 3) and the direction from its point (N, 3) to
    each of `emitters` (toward an area light's centre; 1 where there are no points or lights)."""
    cos = np.ones(len(points))
    if len(points) == 0:
        return cos
    for e in emitters:
        ds, _ = sample_emitter(e, points, normals, np.array([[0.5, 0.5]]))
        cos = np.minimum(cos, np.abs(np.einsum('ij,ij->i', normals, _rows(ds.d, len(points)))))
    return cos


def _rows(v, n):
    """A Dr.Jit 3-vector (possibly of width 1) as an (n, 3) float64 array."""
    a = np.asarray(v.numpy(), np.float64).reshape(3, -1).T
    return np.broadcast_to(a, (n, 3)).copy()


def _shadow_rays(vis_points, face_normals, bulge, target, centroids, K, directional):
    """Shadow rays from each triangle's points toward each of its K light samples, row-major
    (triangle, sample): starts (N*K, S, 3) lifted off the facet toward the light, the facet
    normals there, and the ends (a distant light: the same direction from every point)."""
    S = vis_points.shape[1]
    p = np.repeat(vis_points, K, axis=0)                       # (N*K, S, 3)
    if directional:
        tgt = p + (target - np.repeat(centroids, K, axis=0))[:, None, :]
    else:
        tgt = np.repeat(target[:, None, :], S, axis=1)
    n = np.repeat(np.repeat(face_normals, K, axis=0)[:, None, :], S, axis=1)
    side = np.sign(np.einsum('nsj,nsj->ns', tgt - p, n))[..., None]
    return p + n * side * np.repeat(bulge, K)[:, None, None], n, tgt
