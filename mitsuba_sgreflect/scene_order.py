"""The scene's shapes and emitters in an order that does not depend on how Mitsuba loaded them.

Mitsuba instantiates a scene's objects in parallel, so ``Scene.shapes()`` and
``Scene.emitters()`` come in a different order from one process to the next (measured: five
orders of the Cornell box's five shapes in six loads). The pre-render step numbers triangles,
trees and light slots in that order, and the cut shares its budget between the trees in their
order, so the same scene rendered in two processes differed by about 1 % over nearly every
pixel (the Cornell box's indirect rel L1 0.0186 in one, 0.0216 in the other). Sorting by what
the objects are (id, plugin, bounding box, size; for emitters also where their light comes from
seen from the scene's centre) makes the order a property of the scene.
"""
import numpy as np
import drjit as dr
import mitsuba as mi


def _bbox_key(bbox):
    return tuple(float(v) for v in bbox.min) + tuple(float(v) for v in bbox.max)


def shapes(scene):
    """``scene.shapes()`` sorted by id, plugin name, bounding box, primitive count and area."""
    return sorted(scene.shapes(), key=lambda s: (s.id(), s.class_name(), _bbox_key(s.bbox()),
                                                  int(s.primitive_count()), float(s.surface_area()[0])))


def emitters(scene):
    """``scene.emitters()`` sorted by id, plugin name, the bounding box of an area light's shape,
    and the position and direction of a light sample (sample value (0.5, 0.5)) taken from the
    scene's centre."""
    it = dr.zeros(mi.Interaction3f, 1)
    it.p = mi.Point3f(*(0.5 * (float(a) + float(b)) for a, b in zip(scene.bbox().min, scene.bbox().max)))
    it.n = mi.Normal3f(0.0, 0.0, 1.0)

    def key(e):
        shape = e.get_shape()
        ds, _ = e.sample_direction(it, mi.Point2f(0.5, 0.5))
        where = tuple(float(np.asarray(v)[0]) for v in (*ds.p, *ds.d))
        return (e.id(), e.class_name(), _bbox_key(shape.bbox()) if shape is not None else (),
                tuple(0.0 if not np.isfinite(v) else v for v in where))
    return sorted(scene.emitters(), key=key)
