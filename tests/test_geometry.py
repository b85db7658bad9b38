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
