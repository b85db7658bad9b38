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
    ray = _leaving(points, normals).spawn_ray_to(mi.Point3f(*np.asarray(targets, np.float32).T))
    return ~np.asarray(scene.ray_test(ray).numpy(), bool)


def facing_hit(scene, points, normals, directions):
    """From each point (M, 3; leaving its surface of normal `normals` on the side of the
    direction) along each unit direction (M, 3), the first surface: numpy (M,) its distance, inf
    where the ray leaves the scene or meets the back of a surface (its geometric normal along the
    ray), and (M,) bool whether its BSDF reflects glossily (glossy or delta lobes)."""
    ray = _leaving(points, normals).spawn_ray(mi.Vector3f(*np.asarray(directions, np.float32).T))
    si = scene.ray_intersect(ray)
    facing = si.is_valid() & (dr.dot(si.n, ray.d) < 0)
    flags = si.bsdf().flags()
    glossy = mi.has_flag(flags, mi.BSDFFlags.Glossy) | mi.has_flag(flags, mi.BSDFFlags.Delta)
    distance = np.where(np.asarray(facing.numpy(), bool), np.asarray(si.t.numpy(), np.float64), np.inf)
    return distance, np.asarray(glossy.numpy(), bool)


def _leaving(points, normals):
    """Interactions at numpy points (M, 3) on surfaces of normals (M, 3), for Mitsuba to spawn
    rays from them that leave the surface without finding it again."""
    it = dr.zeros(mi.Interaction3f, len(points))
    it.p = mi.Point3f(*np.asarray(points, np.float32).T)
    it.n = mi.Normal3f(*np.asarray(normals, np.float32).T)
    return it
