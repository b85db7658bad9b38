"""The indirect pass: one sample at each pixel centre, supersampling only where the image has edges.

The SG one-bounce light is smooth over a surface and costs a loop over every reflector per
sample, so sampling every pixel as often as Mitsuba's Monte Carlo direct pass would waste most
of the work. Instead each pixel is shaded once at its centre; pixels whose 4-neighbours see
another shape, a crease (normals apart by more than ~25 degrees) or the background are shaded
again on a k x k grid of sub-pixel positions (k^2 = ``edge_spp``) and averaged, the box-filtered
value of the pixel. Camera rays come from the sensor itself (``Sensor.sample_ray``), positions
relative to the film's crop window as in Mitsuba's own pipeline.
"""
import numpy as np
import drjit as dr
import mitsuba as mi

from .device_arrays import to_device

#: Neighbouring pixels whose normals differ by more than this (cosine) mark a crease.
CREASE_COS = 0.9


def _rays(sensor, px, py, size):
    """Camera rays (and their weights) through film positions (px, py) in pixels."""
    pos = mi.Point2f(to_device(mi.Float, px) / size[0], to_device(mi.Float, py) / size[1])
    return sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))


def _shade(shade_fn, sensor, px, py, size):
    """Shade rays through film positions (px, py) in pixels: (radiance (n, 3), shape id, normal)."""
    ray, weight = _rays(sensor, px, py, size)
    L, shape, normal = shade_fn(ray)
    L = L * weight
    dr.eval(L, shape, normal)
    return (np.asarray(L.numpy(), np.float64).reshape(3, -1).T, np.asarray(shape.numpy()),
            np.asarray(normal.numpy(), np.float64).reshape(3, -1).T)


def pixel_centres(value_fn, sensor):
    """(h, w) numpy array of value_fn(ray) -> Float at every pixel centre."""
    w, h = (int(v) for v in sensor.film().crop_size())
    y, x = np.mgrid[0:h, 0:w]
    ray, _ = _rays(sensor, x.ravel() + 0.5, y.ravel() + 0.5, (w, h))
    return np.asarray(value_fn(ray).numpy(), np.float64).reshape(h, w)


def edge_pixels(shape, normal):
    """(h, w) bool: pixels whose 4-neighbourhood holds another shape id or a crease."""
    edge = np.zeros(shape.shape, bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        a, b = tuple(a), tuple(b)
        diff = (shape[a] != shape[b]) | (np.einsum('...j,...j->...', normal[a], normal[b]) < CREASE_COS)
        edge[a] |= diff
        edge[b] |= diff
    return edge


def render(shade_fn, sensor, edge_spp):
    """The indirect image (h, w, 3) as numpy float32.

    shade_fn(ray) -> (Color3f radiance, UInt32 shape id, Vector3f normal) for a wavefront of rays.
    """
    w, h = (int(v) for v in sensor.film().crop_size())
    y, x = np.mgrid[0:h, 0:w]
    L, sid, n = _shade(shade_fn, sensor, x.ravel() + 0.5, y.ravel() + 0.5, (w, h))
    img = L.reshape(h, w, 3)
    k = int(round(np.sqrt(max(edge_spp, 1))))
    edge = edge_pixels(sid.reshape(h, w), n.reshape(h, w, 3))
    if k > 1 and edge.any():
        ey, ex = np.nonzero(edge)
        g = (np.arange(k) + 0.5) / k
        oy, ox = (a.ravel() for a in np.meshgrid(g, g, indexing='ij'))
        px = (ex[:, None] + ox[None, :]).ravel()
        py = (ey[:, None] + oy[None, :]).ravel()
        Ls, _, _ = _shade(shade_fn, sensor, px, py, (w, h))
        img[ey, ex] = Ls.reshape(len(ex), k * k, 3).mean(axis=1)
    return img.astype(np.float32)
