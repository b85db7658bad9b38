"""Reflector triangles of Mitsuba's shapes: their area and the side they face, against the shapes' own
analytic normals (``flip_normals`` included): a one-sided BSDF reflects only on that side."""
import numpy as np
import pytest

import mitsuba as mi

from mitsuba_sgreflect import geometry

ROTATE = mi.ScalarTransform4f().translate([0.3, -0.2, 0.5]).rotate([0.6, 0.8, 0.0], 50)


def _expected_normals(kind, centroids):
    """Outward (unflipped) normals of the analytic shapes below at points near their surface."""
    to_local = np.array(ROTATE.inverse().matrix, np.float64)
    local = centroids @ to_local[:3, :3].T + to_local[:3, 3]
    if kind == 'sphere':
        n = local
    elif kind == 'disk':
        n = np.tile([0.0, 0.0, 1.0], (len(local), 1))
    else:                                   # cylinder around the local z axis
        n = local * [1.0, 1.0, 0.0]
    n = n @ np.array(ROTATE.matrix, np.float64)[:3, :3].T
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize('flip', [False, True])
@pytest.mark.parametrize('kind', ['sphere', 'disk', 'cylinder'])
def test_analytic_shapes_face_mitsubas_side(kind, flip):
    shape = mi.load_dict({'type': kind, 'to_world': ROTATE, 'flip_normals': flip})
    tris = geometry.shape_triangles(shape)
    want = _expected_normals(kind, tris.centroids) * (-1.0 if flip else 1.0)
    face = np.einsum('ij,ij->i', tris.face_normals, want)
    shading = np.einsum('ikj,ij->ik', tris.normals, want)
    assert face.min() > 0.95, (kind, flip, face.min())
    assert shading.min() > 0.9, (kind, flip, shading.min())
    assert tris.areas.sum() == pytest.approx(shape.surface_area()[0], rel=0.01)


@pytest.mark.parametrize('kind', ['rectangle', 'cube'])
def test_flipped_meshes_turn_their_triangles(kind):
    plain = geometry.shape_triangles(mi.load_dict({'type': kind, 'to_world': ROTATE}))
    flipped = geometry.shape_triangles(mi.load_dict({'type': kind, 'to_world': ROTATE, 'flip_normals': True}))
    assert np.allclose(flipped.face_normals, -plain.face_normals, atol=1e-6)
    assert np.allclose(flipped.shading_normals, -plain.shading_normals, atol=1e-6)


def test_cut_through_edges_keeps_area_and_winding_and_cuts_where_asked():
    rng = np.random.default_rng(3)
    n = 400
    V = rng.normal(size=(n, 3, 3))
    V[:50, 2] = V[:50, 0] + 1e-3 * (V[:50, 1] - V[:50, 0]) + 1e-4 * rng.normal(size=(50, 3))   # slivers
    face = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
    face /= np.linalg.norm(face, axis=1, keepdims=True)
    normals = geometry._normalize(np.repeat(face[:, None], 3, axis=1) + 0.3 * rng.normal(size=(n, 3, 3)))
    tris = geometry.Triangles(V, normals, np.zeros(n))
    lone = rng.integers(0, 3, n)
    t_next, t_prev = rng.uniform(size=n), rng.uniform(size=n)
    t_next[:20] = 0.0
    t_prev[20:40] = 1.0
    pieces, src = geometry.cut_through_edges(tris, lone, t_next, t_prev)
    assert len(pieces) == 3 * n and np.array_equal(np.bincount(src), np.full(n, 3))
    assert np.allclose(np.bincount(src, pieces.areas, minlength=n), tris.areas, rtol=1e-9, atol=1e-15)
    big = pieces.areas > 1e-9 * tris.areas[src]
    assert np.einsum('ij,ij->i', pieces.face_normals, face[src])[big].min() > 0.999      # winding kept
    assert np.allclose(np.linalg.norm(pieces.normals, axis=2), 1.0)
    # the lone vertex's piece is the corner triangle of the two edge points: area t_next t_prev
    a = V[np.arange(n), lone]
    P = a + t_next[:, None] * (V[np.arange(n), (lone + 1) % 3] - a)
    Q = a + t_prev[:, None] * (V[np.arange(n), (lone + 2) % 3] - a)
    assert np.allclose(pieces.vertices[:n], np.stack([a, P, Q], axis=1))
    assert np.allclose(pieces.areas[:n], t_next * t_prev * tris.areas, rtol=1e-6, atol=1e-15)
