"""Exact visibility with Mitsuba's ray tracer: the reference mode of both visibility properties."""
import numpy as np
import drjit as dr
import mitsuba as mi


def lifted(point, normal, bulge, toward):
    """`point` on a facet moved `bulge` off it along `normal`, to the side of `toward` (Dr.Jit
    types): the end of a shadow ray on a tessellated curved surface, so that the analytic shape
    Mitsuba intersects does not shadow its own tessellation (``geometry.Triangles.bulge``)."""
    return point + normal * (dr.sign(dr.dot(toward - point, normal)) * bulge)


def fraction(scene, si, targets, active):
    """Fraction of the shadow rays from the receivers (si) to `targets` (a list of Point3f) that
    arrive unblocked (Float; 0 where not active)."""
    seen = mi.Float(0.0)
    for target in targets:
        seen += dr.select(active & ~scene.ray_test(si.spawn_ray_to(target), active), 1.0, 0.0)
    return seen * (1.0 / len(targets))


def unblocked(scene, points, normals, targets):
    """numpy (M,) bool: the segment from each point (M, 3; leaving its surface of normal `normals`
    on the side of the target) to each target (M, 3) is free."""
    it = dr.zeros(mi.Interaction3f, len(points))
    it.p = mi.Point3f(*np.asarray(points, np.float32).T)
    it.n = mi.Normal3f(*np.asarray(normals, np.float32).T)
    ray = it.spawn_ray_to(mi.Point3f(*np.asarray(targets, np.float32).T))
    return ~np.asarray(scene.ray_test(ray).numpy(), bool)
