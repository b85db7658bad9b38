"""The indirect pass: one sample at each pixel centre, supersampling only where the image has edges.

The SG one-bounce light is smooth over a surface and costs a loop over every reflector per
sample, so sampling every pixel as often as Mitsuba's Monte Carlo direct pass would waste most
of the work. Instead each pixel is shaded once at its centre; pixels whose 4-neighbours see
another shape, a crease (normals apart by more than ~25 degrees) or the background are shaded
again on a k x k grid of sub-pixel positions (k^2 = ``edge_spp``) and averaged, the box-filtered
value of the pixel. Camera rays come from the sensor itself (``Sensor.sample_ray``), positions
relative to the film's crop window as in Mitsuba's own pipeline.

With ``cut_spacing`` > 1 (``SharedCutPass``) the pixel centres are shaded in three wavefronts:
the cut points select their cuts and keep them, the pixels whose grid triangle lies on their own
surface merge their corners' cuts, and the rest select their own (``cut_points``). The edge
samples always select their own.
"""
from dataclasses import dataclass
import logging

import numpy as np
import drjit as dr
import mitsuba as mi

from . import cut, cut_points
from .device_arrays import to_device

#: Neighbouring pixels whose normals differ by more than this (cosine) mark a crease.
CREASE_COS = 0.9

log = logging.getLogger("sgreflect")


def _rays(sensor, px, py, size):
    """Camera rays (and their weights) through film positions (px, py) in pixels."""
    pos = mi.Point2f(to_device(mi.Float, px) / size[0], to_device(mi.Float, py) / size[1])
    return sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))


def _shade(shade_fn, sensor, px, py, size, cuts=None):
    """Shade rays through film positions (px, py) in pixels: (radiance (n, 3), shape id, normal)."""
    ray, weight = _rays(sensor, px, py, size)
    L, shape, normal = shade_fn(ray, cuts)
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


def shape_mask(scene, shape_id):
    """(h, w) bool: the pixels whose centre sees the shape with id `shape_id` first (first sensor)."""
    target = mi.ShapePtr(next(s for s in scene.shapes() if s.id() == shape_id))
    return pixel_centres(lambda ray: dr.select(scene.ray_intersect(ray).shape == target, 1.0, 0.0),
                         scene.sensors()[0]) > 0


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


def render(shade_fn, sensor, edge_spp, shared=None):
    """The indirect image (h, w, 3) as numpy float32; non-finite pixels are reported and set to 0.

    shade_fn(ray, cuts) -> (Color3f radiance, UInt32 shape id, Vector3f normal) for a wavefront
    of rays, cuts being None (each ray selects its own cut), a ``cut.CutRecord`` or a
    ``cut.SharedCuts`` (see ``one_bounce.indirect``). shared: None, or a ``SharedCutPass`` that
    selects cuts only at cut points and merges them at the pixels between (``cut_points``).
    """
    w, h = (int(v) for v in sensor.film().crop_size())
    y, x = np.mgrid[0:h, 0:w]
    if shared is None or min(w, h) < 2:       # a grid needs two cut points per axis
        L, sid, n = _shade(shade_fn, sensor, x.ravel() + 0.5, y.ravel() + 0.5, (w, h))
        img = L.reshape(h, w, 3)
    else:
        img, sid, n = shared.render(shade_fn, sensor)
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
    bad = ~np.isfinite(img).all(axis=2)
    if bad.any():
        log.warning("sgreflect: the one-bounce light of %d of %d pixels is not finite and is set to 0 "
                    "(a numerical failure of the SG model: please report the scene)", bad.sum(), bad.size)
        img[bad] = 0.0
    return img.astype(np.float32)


@dataclass
class SharedCutPass:
    """Pixel centres shaded with cuts selected every ``spacing`` pixels (``cut_points``).

    surface_fn(ray) -> (UInt32 shape id, Vector3f normal, Point3f position) of the first hits;
    cap: the largest cut a receiver can select (elements); leaf_first: ``tree.leaf_spans``'s first."""
    surface_fn: object
    spacing: int
    cap: int
    leaf_first: np.ndarray

    def render(self, shade_fn, sensor):
        """(image (h, w, 3), shape id (h w,), normal (h w, 3)) at the pixel centres."""
        w, h = (int(v) for v in sensor.film().crop_size())
        size = (w, h)
        grid = cut_points.Grid.over(w, h, self.spacing)
        y, x = (a.ravel() for a in np.mgrid[0:h, 0:w])
        ray, _ = _rays(sensor, x + 0.5, y + 0.5, size)
        sid, n, p = self.surface_fn(ray)
        dr.eval(sid, n, p)
        sid = np.asarray(sid.numpy())
        n, p = (np.asarray(v.numpy(), np.float64).reshape(3, -1).T for v in (n, p))
        img = np.zeros((h * w, 3))

        # The cut points select their cuts and keep them.
        gx, gy = grid.points()
        record = cut.CutRecord(dr.zeros(mi.UInt32, grid.size * self.cap), dr.zeros(mi.UInt32, grid.size),
                               self.cap)
        L, _, _ = _shade(shade_fn, sensor, gx + 0.5, gy + 0.5, size, record)
        img[gy * w + gx] = L
        dr.eval(record.ids, record.size)
        ids = np.asarray(record.ids.numpy(), np.int64).reshape(grid.size, self.cap)
        counts = np.minimum(np.asarray(record.size.numpy(), np.int64), self.cap)

        # The other pixels: merged corner cuts where the three corners agree, else their own.
        rest = np.nonzero(~grid.is_point(w, h).ravel())[0]
        corners = grid.corners(x[rest], y[rest])
        g = gy * w + gx
        share = cut_points.usable(corners, sid[rest], n[rest], p[rest], sid[g], n[g], p[g], CREASE_COS)
        share &= (counts[corners] > 0).all(axis=1)      # a corner facing away from the camera has no cut
        if share.any():
            ids = cut_points.sort_by_leaf(ids, counts, self.leaf_first)
            shared = cut.SharedCuts(to_device(mi.UInt32, ids, np.uint32), to_device(mi.UInt32, counts, np.uint32),
                                    self.cap, [to_device(mi.UInt32, corners[share, k], np.uint32) for k in range(3)])
            q = rest[share]
            img[q], _, _ = _shade(shade_fn, sensor, x[q] + 0.5, y[q] + 0.5, size, shared)
        own = rest[~share]
        if len(own):
            img[own], _, _ = _shade(shade_fn, sensor, x[own] + 0.5, y[own] + 0.5, size)
        return img.reshape(h, w, 3), sid, n
