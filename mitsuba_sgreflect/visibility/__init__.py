"""Visibility for the one-bounce light: light -> reflector and reflector -> receiver.

- ``raytrace``: exact shadow rays with Mitsuba's ray tracer (the reference);
- ``vsm``: variance shadow maps from the lights, evaluated in the pre-render step;
- ``ism``: imperfect shadow maps of virtual point lights on the reflectors, looked up in the kernel;
- ``plan``: which of them a scene needs, from probe rays.
"""
import drjit as dr

from . import ism, raytrace

LIGHT_MODES = ("raytrace", "vsm", "none")
RECEIVER_MODES = ("raytrace", "ism", "none")


def receiver(scene, si, normal, buffers, element, targets, mode, active):
    """Visibility (Float in [0, 1]) of reflector element `element` (UInt32: triangle or tree node)
    from the receivers `si` with shading normal `normal`. mode 'raytrace' traces a shadow ray to
    each point of targets() (a list of Point3f), 'ism' looks the element up in the imperfect
    shadow maps, 'none' is 1."""
    if mode == 'none':
        return dr.select(active, 1.0, 0.0)
    if mode == 'raytrace':
        return raytrace.fraction(scene, si, targets(), active)
    return ism.visibility(buffers, element, si.p, normal, active)
