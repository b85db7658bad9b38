"""The scene's shapes and emitters in an order that does not depend on how Mitsuba loaded them.

The shapes are those the scene renders: its top-level shapes, and for each ``instance`` the
shapes of its ``shapegroup`` placed by the instance's transform (``Placed``), which is what a
ray that hits an instance reports (``si.shape``, ``si.bsdf()``: the group's shape and its BSDF).

Mitsuba instantiates a scene's objects in parallel, so ``Scene.shapes()`` and
``Scene.emitters()`` come in a different order from one process to the next (measured: five
orders of the Cornell box's five shapes in six loads). The pre-render step numbers triangles,
trees and light slots in that order, and the cut shares its budget between the trees in their
order, so the same scene rendered in two processes differed by about 1 % over nearly every
pixel (the Cornell box's indirect rel L1 0.0186 in one, 0.0216 in the other). Sorting by what
the objects are (id, plugin, bounding box, size; for emitters also where their light comes from
seen from the scene's centre) makes the order a property of the scene.
"""
from dataclasses import dataclass
import logging
import re

import numpy as np
import drjit as dr
import mitsuba as mi

log = logging.getLogger("sgreflect")


@dataclass(frozen=True)
class Placed:
    """A shape where the scene renders it: to_world None for a top-level shape, else the (4, 4)
    transform of the instance that places this shape of its shapegroup."""
    shape: mi.Shape
    to_world: np.ndarray = None


def _bbox_key(bbox):
    return tuple(float(v) for v in bbox.min) + tuple(float(v) for v in bbox.max)


def _shapegroups(scene):
    """{shapegroup id: its shapes}, read from the scene's object hierarchy."""
    groups = {}
    for node, (parent, _) in mi.traverse(scene).hierarchy.items():
        if isinstance(node, mi.Shape) and isinstance(parent, mi.Shape) and parent.class_name() == "ShapeGroupPlugin":
            groups.setdefault(parent.id(), []).append(node)
    return groups


def _instanced(instance, groups):
    """The Placed shapes of one instance (none, with a warning, where its group cannot be read:
    Mitsuba's Python API names an instance's shapegroup only in its description)."""
    m = re.search(r'shapegroup\s*=\s*ShapeGroup\[\s*name\s*=\s*"([^"]*)"', str(instance))
    if m is None or m.group(1) not in groups:
        log.warning("sgreflect: instance '%s': its shapegroup's shapes could not be read; it receives light "
                    "but reflects none", instance.id())
        return []
    M = np.array(mi.traverse(instance)["to_world"].matrix, np.float64).reshape(4, 4)
    return [Placed(shape, M) for shape in groups[m.group(1)]]


def shapes(scene):
    """The scene's Placed shapes, sorted by id, plugin name, bounding box, primitive count, area
    and the instance's transform."""
    groups, placed = None, []
    for shape in scene.shapes():
        if shape.class_name() == "Instance":
            groups = _shapegroups(scene) if groups is None else groups
            placed += _instanced(shape, groups)
        else:
            placed.append(Placed(shape))
    return sorted(placed, key=lambda p: (p.shape.id(), p.shape.class_name(), _bbox_key(p.shape.bbox()),
                                         int(p.shape.primitive_count()), float(p.shape.surface_area()[0]),
                                         () if p.to_world is None else tuple(p.to_world.ravel())))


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
