"""Reflector geometry: every shape of a Mitsuba scene as world-space triangles (numpy, float64).

Meshes (PLY, OBJ, ``rectangle``, ``cube``, merged meshes) are read as they are; Mitsuba's analytic
``sphere``, ``disk`` and ``cylinder`` are tessellated finely enough that their facets are far below
the size the one-bounce model needs (which `subdivide` then enforces), each facet turned to the
side of the normal Mitsuba gives the shape there (``flip_normals`` included). Triangles keep their
vertex normals so that a subdivided smooth mesh still reflects with interpolated (shading) normals.
"""
from dataclasses import dataclass

import numpy as np
import mitsuba as mi

from .device_arrays import to_device

#: Tessellation of analytic shapes: segments around the axis and rings along it.
SPHERE_SEGMENTS, SPHERE_RINGS = 48, 24
DISK_SEGMENTS, DISK_RINGS = 48, 6
CYLINDER_SEGMENTS, CYLINDER_RINGS = 48, 8


@dataclass
class Triangles:
    """A batch of world-space triangles.

    vertices: (N, 3, 3) positions; normals: (N, 3, 3) unit vertex normals, oriented to the side of
    the geometric normal (v1 - v0) x (v2 - v0), which is Mitsuba's outward face normal.
    bulge: (N,) upper bound of the distance between a facet and the curved surface it stands for
    (0 for meshes, which Mitsuba intersects as they are; > 0 for tessellated analytic shapes).
    Shadow rays start and end this far off the facet, so that the analytic shape Mitsuba
    intersects does not shadow its own tessellation. The pieces a facet is subdivided into lie in
    its plane and keep its bulge: taken from their own smaller edges, the sphere's facets split
    toward the floor it stands on found themselves in its shadow (the floor's caustic next to the
    contact 0.83 of the path tracer's light).
    """
    vertices: np.ndarray
    normals: np.ndarray
    bulge: np.ndarray

    def __len__(self):
        return len(self.vertices)

    @property
    def centroids(self):
        return self.vertices.mean(axis=1)

    @property
    def face_normals(self):
        return _normalize(self._cross())

    @property
    def areas(self):
        return 0.5 * np.linalg.norm(self._cross(), axis=1)

    @property
    def shading_normals(self):
        """Unit normal interpolated at the centroid (the face normal for flat meshes)."""
        n = _normalize(self.normals.mean(axis=1))
        flip = np.einsum('ij,ij->i', n, self.face_normals) < 0
        n[flip] = -n[flip]
        return n

    @property
    def normal_spread(self):
        """(N,) largest angle [rad] between two of each triangle's vertex normals (0 where flat)."""
        n = self.normals
        cos = np.minimum.reduce([np.einsum('ij,ij->i', n[:, a], n[:, b]) for a, b in ((0, 1), (1, 2), (0, 2))])
        return np.arccos(np.clip(cos, -1.0, 1.0))

    @property
    def max_edge(self):
        v = self.vertices
        return np.max(np.stack([np.linalg.norm(v[:, (k + 1) % 3] - v[:, k], axis=1) for k in range(3)]), axis=0)

    def _cross(self):
        v = self.vertices
        return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])

    def select(self, mask):
        return Triangles(self.vertices[mask], self.normals[mask], self.bulge[mask])


def _normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def shape_triangles(shape, to_world=None):
    """World-space triangles of one Mitsuba shape, placed by the (4, 4) transform `to_world` of
    the instance that places it if any (``scene_order.Placed``); raises ValueError for shapes we
    cannot read."""
    tris = _shape_triangles(shape)
    return tris if to_world is None else _transformed(tris, to_world)


def _transformed(tris, M):
    """Triangles moved by the affine transform M (4, 4): points by M, normals by its inverse
    transpose (as Mitsuba moves an instance's normals); a mirroring M reverses the vertex order,
    so that the face normal stays on the side of the moved normals. The bulge grows by at most
    M's largest scale."""
    A = M[:3, :3]
    order = [0, 2, 1] if np.linalg.det(A) < 0 else [0, 1, 2]
    V = (tris.vertices @ A.T + M[:3, 3])[:, order]
    N = _normalize(tris.normals @ np.linalg.inv(A))[:, order]
    return Triangles(V, N, tris.bulge * np.linalg.svd(A, compute_uv=False).max())


def _shape_triangles(shape):
    if shape.is_mesh():
        V = np.asarray(shape.vertex_positions_buffer().numpy(), np.float64).reshape(-1, 3)
        F = np.asarray(shape.faces_buffer().numpy(), np.int64).reshape(-1, 3)
        tri = V[F]
        if shape.has_vertex_normals():
            N = np.asarray(shape.vertex_normals_buffer().numpy(), np.float64).reshape(-1, 3)[F]
        else:
            N = None
        if shape.has_flipped_normals():       # Mitsuba negates the face and shading normals
            tri, N = tri[:, ::-1], None if N is None else -N[:, ::-1]
        return _with_normals(tri, N, 0.0)
    kind = shape.class_name()
    local = {'Sphere': _unit_sphere, 'Disk': _unit_disk, 'Cylinder': _unit_cylinder}.get(kind)
    if local is None:
        raise ValueError(f"shape '{shape.id()}' of type {kind} cannot be turned into triangles "
                         "(supported: meshes, rectangle, cube, sphere, disk, cylinder)")
    P, N, F = local()
    M = np.array(mi.traverse(shape)['to_world'].matrix, np.float64).reshape(4, 4)
    Pw = P @ M[:3, :3].T + M[:3, 3]
    Nw = _normalize(N @ np.linalg.inv(M[:3, :3]))
    # Smallest radius of curvature of the transformed unit shape: its smallest axis scale (the
    # curved axes only: x, y for a cylinder; the disk is flat).
    scales = np.linalg.norm(M[:3, :3], axis=0)
    curvature = {'Sphere': 1.0 / scales.min(), 'Cylinder': 1.0 / scales[:2].min(), 'Disk': 0.0}[kind]
    tri, N = _oriented_like(shape, Pw[F], Nw[F])
    return _with_normals(tri, N, curvature)


def _oriented_like(shape, tri, N):
    """Triangles (n, 3, 3) and vertex normals of a tessellated analytic shape, each turned to the
    side of the normal Mitsuba gives the shape there (which ``flip_normals``, a mirroring
    ``to_world`` and each shape's own parametrisation decide). Mitsuba's normal is read with a ray
    from one edge length off each facet's centroid back along its face normal (farther than the
    facet's sagitta, so it meets the surface next to the facet from either side)."""
    facets = Triangles(tri, N, np.zeros(len(tri)))
    fn = facets.face_normals
    h = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1) + np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1)
    vec = lambda a: mi.Vector3f(*(to_device(mi.Float, a[:, k]) for k in range(3)))
    # (o, d, maxt): Ray3f's three-argument form takes a time, not a maxt
    ray = mi.Ray3f(mi.Ray3f(mi.Point3f(vec(facets.centroids + h[:, None] * fn)), vec(-fn)),
                   to_device(mi.Float, 2.0 * h))
    # (not shape.ray_intersect: a shapegroup's sphere fails there with an out-of-bounds gather)
    si = shape.compute_surface_interaction(ray, shape.ray_intersect_preliminary(ray))
    m = np.asarray(si.n.numpy(), np.float64).reshape(3, -1).T
    hit = np.asarray(si.is_valid().numpy(), bool)
    turn = hit & (np.einsum('ij,ij->i', fn, m) < 0)
    tri = np.where(turn[:, None, None], tri[:, ::-1], tri)
    N = np.where(turn[:, None, None], N[:, ::-1], N)
    away = hit[:, None] & (np.einsum('ikj,ij->ik', N, m) < 0)
    return tri, np.where(away[..., None], -N, N)


def _with_normals(tri, N, curvature):
    """Triangles with vertex normals N (None: the face normals) and the bulge of facets on a
    surface of largest curvature 1/R `curvature`: curvature e^2 / 4 for a facet of longest edge
    e (the sagitta of a chord of length e on a sphere of radius R is about e^2 / (8R))."""
    t = Triangles(tri, np.zeros_like(tri), np.zeros(len(tri)))
    t.bulge = float(curvature) * t.max_edge ** 2 / 4.0
    fn = t.face_normals
    if N is None:
        N = np.repeat(fn[:, None, :], 3, axis=1)
    else:
        N = _normalize(N)
        # All three vertex normals behind the face (a mesh under a mirroring to_world: Mitsuba
        # moves the vertices and the normals, not the winding) decide its front, as they decide
        # it for Mitsuba's BSDFs, which work in the shading frame: the winding is reversed.
        behind = (np.einsum('ikj,ij->ik', N, fn) < 0).all(axis=1) & np.isfinite(N).all(axis=(1, 2))
        tri, N = np.where(behind[:, None, None], tri[:, ::-1], tri), np.where(behind[:, None, None], N[:, ::-1], N)
        fn = np.where(behind[:, None], -fn, fn)
        # Vertex normals on the other side of the face (or zero) fall back to the face normal.
        bad = (np.einsum('ikj,ij->ik', N, fn) <= 0) | ~np.isfinite(N).all(axis=2)
        N = np.where(bad[..., None], fn[:, None, :], N)
    keep = t.areas > 0          # zero-area triangles reflect nothing
    return Triangles(tri[keep], N[keep], t.bulge[keep])


def _grid(nu, nv, f):
    """Tessellate a (u, v) in [0,1]^2 parametrisation f -> (points, normals) into triangles."""
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing='ij')
    P, N = f(u.ravel(), v.ravel())
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    # the cells at a pole or centre collapse one of their triangles to a segment: drop it here, where
    # its area is exactly 0 (after a transform, rounding would leave a sliver with a random normal)
    area2 = np.linalg.norm(np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]), axis=1)
    return P, N, F[area2 > 1e-9 * area2.max()]


def _unit_sphere():
    def f(u, v):
        phi, theta = 2 * np.pi * u, np.pi * v
        n = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
        return n, n
    return _grid(SPHERE_SEGMENTS, SPHERE_RINGS, f)


def _unit_disk():
    def f(u, v):
        phi, r = 2 * np.pi * u, v
        p = np.stack([r * np.cos(phi), r * np.sin(phi), 0 * r], -1)
        return p, np.tile([0.0, 0.0, 1.0], (len(u), 1))
    return _grid(DISK_SEGMENTS, DISK_RINGS, f)


def _unit_cylinder():
    def f(u, v):
        phi = 2 * np.pi * u
        n = np.stack([np.cos(phi), np.sin(phi), 0 * u], -1)
        return n + np.stack([0 * u, 0 * u, v], -1), n
    return _grid(CYLINDER_SEGMENTS, CYLINDER_RINGS, f)


def subdivide(tris, target_edge, budget):
    """Split triangles 1 -> 4 at their edge midpoints until each longest edge <= its target.

    target_edge(triangles, source) -> (N,) lengths in scene units (> 0), a function of each
    triangle alone (source: index of each triangle's input triangle), evaluated once per
    triangle: for the input and then for the children of each level. At most `budget` triangles
    come out: when a level would exceed it, the triangles furthest above their target are split
    first and the subdivision stops there. Vertex normals are interpolated linearly and
    renormalised. Returns (triangles, source index, whether the budget stopped the subdivision).
    """
    V, N, src = tris.vertices, tris.normals, np.arange(len(tris))
    excess = tris.max_edge / target_edge(tris, src)
    capped = False
    while True:
        split = excess > 1
        room = (budget - len(V)) // 3
        if split.sum() > room:
            capped = True
            split = np.zeros(len(V), bool)
            split[np.argsort(-excess)[:max(room, 0)]] = True
            split &= excess > 1
        if not split.any():
            break
        V4, N4 = _split4(V[split], N[split])
        src4 = np.tile(src[split], 4)
        V = np.concatenate([V[~split], V4])
        N = np.concatenate([N[~split], N4])
        kept = excess[~split]
        src = np.concatenate([src[~split], src4])
        if capped:
            break
        children = Triangles(V4, N4, tris.bulge[src4])
        excess = np.concatenate([kept, children.max_edge / target_edge(children, src4)])
    return Triangles(V, N, tris.bulge[src]), src, capped


def cut_through_edges(tris, lone, t_next, t_prev):
    """Cut each triangle in two along the segment between two of its edges.

    The segment runs from the point at t_next (N,) along the edge from vertex `lone` (N,) to the
    vertex after it (in winding order) to the point at t_prev along the edge from `lone` to the
    vertex before it. The lone vertex's side stays a triangle, the other side, a quadrilateral,
    becomes two, cut along its shorter diagonal; vertex normals are interpolated along the cut
    edges and renormalised, the winding is kept. Returns (Triangles, three per input triangle,
    piece-major; index of the input triangle each comes from).
    """
    n = len(tris)
    roll = (lone[:, None] + np.arange(3)) % 3                       # (a, b, c) in winding order
    Vr = np.take_along_axis(tris.vertices, roll[:, :, None], axis=1)
    Nr = np.take_along_axis(tris.normals, roll[:, :, None], axis=1)
    a, b, c = (Vr[:, k] for k in range(3))
    na, nb, nc = (Nr[:, k] for k in range(3))
    t_b, t_c = np.clip(t_next, 0.0, 1.0)[:, None], np.clip(t_prev, 0.0, 1.0)[:, None]
    P, nP = a + t_b * (b - a), _normalize(na + t_b * (nb - na))
    Q, nQ = a + t_c * (c - a), _normalize(na + t_c * (nc - na))
    # the lone vertex's triangle a P Q, and the quadrilateral P b c Q cut along P-c or b-Q
    short = (np.linalg.norm(P - c, axis=1) <= np.linalg.norm(b - Q, axis=1))[:, None, None]
    V_out = np.concatenate([np.stack([a, P, Q], 1),
                            np.where(short, np.stack([P, b, c], 1), np.stack([P, b, Q], 1)),
                            np.where(short, np.stack([P, c, Q], 1), np.stack([b, c, Q], 1))])
    N_out = np.concatenate([np.stack([na, nP, nQ], 1),
                            np.where(short, np.stack([nP, nb, nc], 1), np.stack([nP, nb, nQ], 1)),
                            np.where(short, np.stack([nP, nc, nQ], 1), np.stack([nb, nc, nQ], 1))])
    src = np.tile(np.arange(n), 3)
    return Triangles(V_out, N_out, tris.bulge[src]), src


def _split4(V, N):
    """The four midpoint children of each triangle (vertices and normals), child-major."""
    mV = 0.5 * (V[:, [0, 1, 2]] + V[:, [1, 2, 0]])          # midpoints of edges 01, 12, 20
    mN = _normalize(0.5 * (N[:, [0, 1, 2]] + N[:, [1, 2, 0]]))
    def children(P, M):
        return np.concatenate([np.stack(t, axis=1) for t in (
            (P[:, 0], M[:, 0], M[:, 2]), (M[:, 0], P[:, 1], M[:, 1]),
            (M[:, 2], M[:, 1], P[:, 2]), (M[:, 0], M[:, 1], M[:, 2]))])
    return children(V, mV), children(N, mN)


def orthonormal_frames(normals):
    """(V, 3, 3) right-handed orthonormal frames with rows (s, t, n) around unit vectors n (V, 3);
    s is built from the world axis least aligned with n, so it is never degenerate."""
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    helper = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    s = np.cross(helper, n)
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    return np.stack([s, np.cross(n, s), n], axis=1)


def stratified_barycentrics(count):
    """`count` fixed points spread over a triangle, as (k*k, 3) barycentric weights, k = round(sqrt(count)).

    Cell centres of a k x k grid on the unit square, mapped to the triangle by the area-preserving
    map (u, v) -> (1 - sqrt(u), v sqrt(u)), so each point stands for an equal share of the area.
    """
    k = max(1, int(round(np.sqrt(count))))
    g = (np.arange(k) + 0.5) / k
    u, v = np.meshgrid(g, g, indexing='ij')
    su = np.sqrt(u.ravel())
    b1, b2 = 1 - su, v.ravel() * su
    return np.stack([1 - b1 - b2, b1, b2], axis=1)
