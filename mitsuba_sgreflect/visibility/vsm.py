"""Variance shadow maps (ALGORITHM.md 7.1) from Mitsuba's lights: light -> reflector visibility.

Built once per light sample by casting rays with Mitsuba's ray tracer
(``scene.ray_intersect_preliminary``), evaluated in numpy at world points.

Conventions:
- world units throughout; depths are linear distances: Euclidean from the map's origin for the
  perspective and cube maps (point, spot and area lights), and along the direction of travel of
  the light from a plane outside the scene's bounding box for the orthographic map (directional
  lights);
- directions point away from the light (the rays it casts); a directional light's direction is
  its ``to_world`` +z, the way its light travels;
- a map is one or more square faces of ``resolution`` texels per side; face ``f`` has the frame
  ``frames[f]`` (rows: right, up, forward) and covers local coordinates x, y in [-1, 1]:
  perspective x = (d . right) / (d . forward) / half[0], orthographic x = (d . right) / half[0],
  with d the point minus the map's origin (same for y, up and half[1]);
- texel (row i, column j) of a face is centred on y = (i + 0.5) / R * 2 - 1, x = (j + 0.5) / R * 2 - 1;
  every face is traced GUARD texels past its edges, so that the filter and the bilinear lookup
  see the real neighbours there (across cube seams too) instead of clamped edges;
- moments M1 = E[z], M2 = E[z^2] are stored in float32 after the Gaussian pre-filter; rays that
  miss count as a finite far depth (twice the depth range).
"""
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from .. import geometry

# Gaussian pre-filter: standard deviation in texels, truncated at FILTER_RADIUS texels (5 taps).
# It smooths shadow edges over a few texels; wider filters widen the penumbra and the region
# where two occluders' depths mix (light bleeding). Worst share of floor points off their ray
# test by > 0.5 at 128^2 for sigma 0.7 / 1 / 1.5 texels: 0.41 / 0.42 / 0.46 %.
FILTER_SIGMA = 1.0
FILTER_RADIUS = 2
# Texels traced past each face edge: the filter's reach plus one kept for bilinear lookups.
GUARD = FILTER_RADIUS + 1
# Light-bleeding reduction: p' = clip((p - kappa) / (1 - kappa), 0, 1). With a receiver at a
# distance g behind a lower occluder that is D behind a higher one, the raw Chebyshev bound
# peaks at 1 / (1 + 2 g / D)^2, so kappa = 0.3 removes bleeding wherever g >= 0.41 D. Measured
# (tests/test_vsm.py, g = D / 2; the depth bias shortens g): peak visibility in the shadow at
# kappa 0 / 0.2 / 0.3 / 0.4: 0.27-0.28 / 0.09-0.10 / 0 / 0 at 256^2, 0.29-0.32 / 0.12-0.15 /
# 0-0.03 / 0 at 128^2; kappa 0.2-0.4 changes single-blocker disagreement with ray tests by
# < 0.03 % of the floor points (0.4 % at 128^2, all at penumbra edges).
LIGHT_BLEEDING_KAPPA = 0.3
# Variance floor, relative to the squared depth range: a lone occluder shadows receivers more
# than about 1.5 sqrt(SIGMA2_MIN_REL) * depth range (0.5 %) behind it.
SIGMA2_MIN_REL = 1e-5
# Depth bias in texels: the receiver is moved toward the light by this many texel footprints
# (texel size at its depth; the fixed texel size of the orthographic map) before the test.
# Surfaces the map sees are acne-free even with none; at a concave crease (a wall standing on
# the floor) the filter pulls M1 toward the nearer surface. Measured within 0.2 of a crease at
# 128^2 (tests/test_vsm.py), share of lit points below 0.98 at bias 0 / 1 / 2 / 3 texels:
# perspective and cube maps 40-51 % / <= 0.04 % / 0 / 0, orthographic map (wall lit at 79
# degrees incidence) 74 % / 29 % / 0.5 % (min 0.97) / 0. The price: occluders closer than
# about the bias to a receiver cast no shadow (2 texels at 512^2 and 3 m: 2.3 cm).
DEPTH_BIAS_TEXELS = 2.0
# Area lights: rays start this far (relative to the depth range) off the emitter along its
# normal, so that they do not hit the emitter itself.
AREA_OFFSET_REL = 1e-4
# Widest spot light (cutoff half-angle, degrees) given one perspective map; wider: a cube map.
MAX_PERSPECTIVE_HALF_ANGLE = 60.0


@dataclass
class ShadowMap:
    """One light sample's variance shadow map (moments of the linear distance, pre-filtered)."""
    origin: np.ndarray      # (3,) light position, or the centre of the orthographic map's plane
    frames: np.ndarray      # (F, 3, 3) rows right, up, forward per face
    half: tuple             # (x, y): tan of the half-angles (perspective) or half-extents (ortho)
    orthographic: bool
    depth_range: float      # largest depth of the scene from the map (sigma2_min, far depth)
    moments: np.ndarray     # (F, R + 2, R + 2, 2) float32 filtered M1, M2 (one guard texel a side)

    def visibility(self, points: np.ndarray) -> np.ndarray:
        """(M, 3) float64 world points -> (M,) float64 in [0, 1]: the light-bleeding-reduced
        one-sided Chebyshev bound; 1 for points the map does not cover (outside a spot light's
        frustum, outside the directional map's extent)."""
        face, x, y, t, covered = _project(self, np.asarray(points, np.float64))
        m1, m2 = _bilinear(self.moments, face, x, y)
        texel = 2 * max(self.half) / (self.moments.shape[1] - 2) * (1.0 if self.orthographic else t)
        p = _chebyshev(t - DEPTH_BIAS_TEXELS * texel, m1, m2, SIGMA2_MIN_REL * self.depth_range ** 2)
        return np.where(covered, p, 1.0)


def _cube_frames():
    """Six faces: face axis + 3 * (negative) looks along sign * e_axis, with right = e_(axis+1)
    and up = sign * e_(axis+2) (right x up = forward); ``_local`` relies on this order."""
    e = np.eye(3)
    return np.array([[e[(i + 1) % 3], s * e[(i + 2) % 3], s * e[i]] for s in (1, -1) for i in range(3)])


def _frame(forward):
    """A right-handed orthonormal frame (rows right, up, forward) around `forward`."""
    return geometry.orthonormal_frames(np.asarray(forward) / np.linalg.norm(forward))[0]


def _local(frames, d):
    """Face and right, up, forward coordinates of offsets d (M, 3) in a map's frames: the face
    of the dominant axis of d for a cube map (see ``_cube_frames``). Written out element-wise:
    numpy's threaded BLAS is slow for these thin products on a busy machine."""
    if len(frames) == 1:
        right, up, fwd = (d[:, 0] * f[0] + d[:, 1] * f[1] + d[:, 2] * f[2] for f in frames[0])
        return np.zeros(len(d), np.int64), right, up, fwd
    row, axis = np.arange(len(d)), np.argmax(np.abs(d), axis=1)
    fwd = d[row, axis]
    sign = np.where(fwd < 0, -1.0, 1.0)
    return axis + 3 * (fwd < 0), d[row, (axis + 1) % 3], sign * d[row, (axis + 2) % 3], sign * fwd


def _project(sm, points):
    """Face, face coordinates x, y in [-1, 1], depth and coverage of world points in a map."""
    d = points - sm.origin
    face, right, up, fwd = _local(sm.frames, d)
    if sm.orthographic:
        x, y, t, front = right / sm.half[0], up / sm.half[1], fwd, fwd >= 0
    else:
        safe = np.where(fwd > 0, fwd, 1.0)
        x, y, t, front = right / safe / sm.half[0], up / safe / sm.half[1], np.linalg.norm(d, axis=1), fwd > 0
    covered = front & (np.abs(x) <= 1) & (np.abs(y) <= 1)
    return face, x, y, t, covered


def _rays(origin, frames, half, orthographic, resolution):
    """Ray origins and unit directions (F * (R + 2 GUARD)^2, 3) through every texel centre of a
    map and its guard band."""
    c = (np.arange(-GUARD, resolution + GUARD) + 0.5) / resolution * 2 - 1
    y, x = np.meshgrid(c * half[1], c * half[0], indexing='ij')
    offsets = x[None, :, :, None] * frames[:, None, None, 0] + y[None, :, :, None] * frames[:, None, None, 1]
    fwd = np.broadcast_to(frames[:, None, None, 2], offsets.shape)
    if orthographic:
        return (origin + offsets).reshape(-1, 3), fwd.reshape(-1, 3)
    d = (fwd + offsets).reshape(-1, 3)
    return np.broadcast_to(origin, d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)


def _trace(scene, origins, directions, far):
    """Distance to the first hit along each ray (one batch), `far` where it misses."""
    o, d = (mi.Point3f(*a.T.astype(np.float32)) for a in (origins, directions))
    t = scene.ray_intersect_preliminary(mi.Ray3f(o, mi.Vector3f(d)), coherent=True).t.numpy()
    return np.where(np.isfinite(t), t, far)


def _gaussian_blur(a):
    """Separable Gaussian over the two texel axes of (F, N, N, C), shifted slices, 'valid' part
    only: (F, N - 2 FILTER_RADIUS, N - 2 FILTER_RADIUS, C) (the guard band supplies the edges)."""
    k = np.arange(-FILTER_RADIUS, FILTER_RADIUS + 1)
    w = np.exp(-0.5 * (k / FILTER_SIGMA) ** 2)
    w /= w.sum()
    n = a.shape[1] - 2 * FILTER_RADIUS
    a = sum(wi * a[:, i:i + n] for i, wi in enumerate(w))
    return sum(wi * a[:, :, i:i + n] for i, wi in enumerate(w))


def _bilinear(moments, face, x, y):
    """Bilinear interpolation of (F, R + 2, R + 2, 2) moments (one guard texel a side) at face
    coordinates x, y in [-1, 1]."""
    n = moments.shape[1]
    u, v = ((c + 1) * 0.5 * (n - 2) + 0.5 for c in (x, y))
    j, i = (np.clip(np.floor(c), 0, n - 2).astype(np.int64) for c in (u, v))
    fu, fv = np.clip(u - j, 0, 1)[:, None], np.clip(v - i, 0, 1)[:, None]
    texels = np.ascontiguousarray(moments).view(np.uint64).ravel()     # (M1, M2) pairs as one word
    base = (face * n + i) * n + j

    def at(k):
        return texels[base + k].view(np.float32).reshape(-1, 2).astype(np.float64)
    m = (at(0) * (1 - fu) + at(1) * fu) * (1 - fv) + (at(n) * (1 - fu) + at(n + 1) * fu) * fv
    return m[:, 0], m[:, 1]


def _chebyshev(t, m1, m2, sigma2_min):
    """One-sided Chebyshev bound on P(z >= t) for the (biased) depth t, with light-bleeding
    reduction; 1 where t <= M1."""
    sigma2 = np.maximum(m2 - m1 * m1, sigma2_min)
    p = sigma2 / (sigma2 + (t - m1) ** 2)
    p = np.clip((p - LIGHT_BLEEDING_KAPPA) / (1 - LIGHT_BLEEDING_KAPPA), 0.0, 1.0)
    return np.where(t <= m1, 1.0, p)


def _build(scene, origin, frames, half, orthographic, depth_range, resolution):
    """Trace every texel of a map in one batch and keep its filtered moments."""
    origin = np.asarray(origin, np.float64)
    z = _trace(scene, *_rays(origin, frames, half, orthographic, resolution), 2 * depth_range)
    n = resolution + 2 * GUARD
    z = z.reshape(len(frames), n, n).astype(np.float64)
    moments = _gaussian_blur(np.stack([z, z * z], axis=-1)).astype(np.float32)
    return ShadowMap(origin, frames, half, orthographic, float(depth_range), moments)


def _corners(scene):
    """(8, 3) corners of the scene's bounding box."""
    b = scene.bbox()
    lo, hi = np.array(b.min, np.float64), np.array(b.max, np.float64)
    return np.array([[(lo, hi)[k >> a & 1][a] for a in range(3)] for k in range(8)])


def _perspective(scene, position, frames, half, resolution):
    """Perspective faces at `position`; depth range: the farthest bounding-box corner."""
    reach = np.linalg.norm(_corners(scene) - position, axis=1).max()
    return _build(scene, position, frames, half, False, reach, resolution)


def _directional(scene, direction, resolution):
    """Orthographic map perpendicular to `direction` covering the scene's bounding box."""
    frame = _frame(direction)
    corners = _corners(scene)
    centre = corners.mean(axis=0)
    local = (corners - centre) @ frame.T
    extent = np.abs(local).max(axis=0)
    margin = 1e-2 * np.linalg.norm(extent) + 1e-6
    plane = centre - (extent[2] + margin) * frame[2]
    return _build(scene, plane, frame[None], (extent[0] + margin, extent[1] + margin), True,
                  2 * (extent[2] + margin), resolution)


def light_maps(scene, emitter, positions, normals, resolution) -> list:
    """Maps for one Mitsuba emitter. positions, normals: (K, 3) numpy float64 light-sample
    positions on the emitter and the emitter's surface normal there (for area lights, from
    Emitter.sample_direction; for delta lights K = 1 and normals are ignored; for directional
    lights positions are ignored too). Returns K maps (one per sample position):
    - point light: a cube map (6 faces of resolution x resolution) at its position;
    - spot light: one perspective map around its axis (to_world +z) covering its cutoff_angle,
      or a cube map when the cutoff exceeds MAX_PERSPECTIVE_HALF_ANGLE;
    - directional light: one orthographic map perpendicular to the light direction covering the
      scene's bounding box, depth measured along the direction of travel from a plane outside it;
    - area light: a cube map at each sample position, rays starting AREA_OFFSET_REL * depth range
      off the emitter surface along `normals`. Points behind a one-sided emitter see it as their
      occluder (visibility 0), as they receive no light from it.
    Delta lights are placed from the emitter's own parameters (``positions`` only gives K = 1).
    resolution: texels per side of each face/map (int >= 8)."""
    if int(resolution) != resolution or resolution < 8:
        raise ValueError(f"light_maps: resolution must be an int >= 8, got {resolution!r}")
    resolution = int(resolution)
    kind = emitter.class_name()
    params = mi.traverse(emitter)
    cube = _cube_frames()
    if kind == 'PointLight':
        return [_perspective(scene, np.array(params['position'], np.float64).reshape(3), cube,
                             (1.0, 1.0), resolution)]
    if kind == 'SpotLight':
        m = np.array(params['to_world'].matrix, np.float64).reshape(4, 4)
        cutoff = float(params['cutoff_angle'][0])
        if cutoff > MAX_PERSPECTIVE_HALF_ANGLE:
            return [_perspective(scene, m[:3, 3], cube, (1.0, 1.0), resolution)]
        s = np.tan(np.radians(cutoff))
        return [_perspective(scene, m[:3, 3], _frame(m[:3, 2])[None], (s, s), resolution)]
    if kind == 'DirectionalEmitter':
        m = np.array(params['to_world'].matrix, np.float64).reshape(4, 4)
        return [_directional(scene, m[:3, 2], resolution)]
    if kind == 'AreaLight':
        positions = np.asarray(positions, np.float64).reshape(-1, 3)
        normals = np.broadcast_to(np.asarray(normals, np.float64).reshape(-1, 3), positions.shape)
        maps = []
        for p, n in zip(positions, normals):
            reach = np.linalg.norm(_corners(scene) - p, axis=1).max()
            origin = p + AREA_OFFSET_REL * reach * n / np.linalg.norm(n)
            maps.append(_perspective(scene, origin, cube, (1.0, 1.0), resolution))
        return maps
    raise ValueError(f"light_maps: cannot build a shadow map for emitter type '{kind}' "
                     "(supported: point, spot, directional and area lights; environment "
                     "emitters have no position to cast shadows from)")
