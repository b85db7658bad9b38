"""The indirect pass: one sample at each pixel centre, supersampling only where the image has edges.

The SG one-bounce light is smooth over a surface and costs a loop over every reflector per
sample, so sampling every pixel as often as Mitsuba's Monte Carlo direct pass would waste most
of the work. Instead each pixel is shaded once at its centre; pixels whose 4-neighbours see
another shape, a crease (normals apart by more than ~25 degrees) or the background get the mean
of a k x k grid of sub-pixel samples (k^2 = ``edge_spp``), the box-filtered value of the pixel.
So do the pixels where the light itself is not smooth (``sharp_light_pixels``: a caustic's
edge, the floor next to a reflector standing on it); their sub-samples are shaded.
A sub-sample only finds its first hit; its light is interpolated from the shaded pixel centres
around it on the same piece of surface, and only where there is none (a feature thinner than a
pixel, a surface seen at a grazing angle or strongly curved) is it shaded, one per cell of a
4 x 4 grid over the pixel (``_edge_samples``). So the sub-samples mostly measure each surface's
share of the pixel: at 16 of them the indirect image of the seminar's sharp triangle had 1.7x
the rel MSE it has at 64, nearly all of it on the triangle's outline. Camera rays come from the
sensor itself (``Sensor.sample_ray``), positions relative to the film's crop window as in
Mitsuba's own pipeline.

The film's reconstruction filter is applied last (``reconstruct``), as Mitsuba's film applies it
to samples spread over each pixel: a smooth pixel's value is spread to its neighbours with the
filter integrated over it, an edge pixel's sub-samples each with the filter's value at it, and
each pixel divides by the weight it received. A box filter (the
shipped scenes') leaves the image as it is; hdrfilm's default, a Gaussian of radius 2 px, spreads
a silhouette over its neighbours as it does in the direct pass and the path tracer.

With ``cut_spacing`` > 1 (``SharedCutPass``) the pixel centres are shaded in three wavefronts:
the cut points select their cuts and keep them, the pixels whose grid triangle lies on their own
surface merge their corners' cuts, and the rest select their own (``cut_points``). The edge
sub-samples that are shaded merge the cut points' cuts too, those of their grid triangle or of
the nearest cut points on their surface, and where there are none share cuts within their pixel
(``SharedCutPass.shade_lone``): on the Cornell box, whose side walls are seen at grazing angles
along their creases with the back wall, 9068 of them once selected a cut each, about 7.8 s of
the render's 14 s at 1 spp.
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
#: An edge sub-sample takes light from a pixel centre at most this many pixel footprints away
#: (``_edge_samples``; a footprint is a pixel's width across the line of sight at the sub-sample's
#: depth). The quad's centres lie within 1.24 px of a 4 x 4 grid's sub-samples; a surface seen
#: at a grazing angle spreads a pixel over more of itself, and there the sub-sample is shaded.
BORROW_REACH = 1.5
#: ... and whose normal is within this (cosine, about 8 degrees) of its own: the light on a glossy
#: curved surface changes with the normal (at 24 x 24 a cylinder's rel L1 0.166 -> 0.208 when the
#: crease's 25 degrees were allowed).
BORROW_COS = 0.99
#: A pixel where the one-bounce light at the pixel centres bends by more than this fraction of
#: its total light (``sharp_light_pixels``) is supersampled as an edge pixel, its sub-samples
#: shaded: the light's sharp edges (a caustic's, the floor's next to a reflector standing on it)
#: are not box-filtered by one centre.
SHARP_LIGHT = 0.1
#: ... with this many per axis of its sub-samples shaded (``_edge_samples``).
SHARP_PER_AXIS = 2
#: The bend is measured against at least this fraction of the image's median total light over
#: its lit pixels: in the dark, a bend of little light is no error worth shading.
SHARP_LIGHT_FLOOR = 0.1
#: The sub-samples of an edge pixel that no centre lights are shaded on at most this many per
#: axis: each cell of a SHADED_PER_AXIS^2 grid over the pixel shades one on each surface, and
#: the others there copy it. The rest of ``edge_spp`` only measures the surfaces' shares, which
#: is what a silhouette pixel needs most (``_edge_samples``).
SHADED_PER_AXIS = 4
#: A textured receiver's colours at a pixel centre are averaged over the centre and this many
#: sub-samples per axis of the pixel (``pixel_textures``).
TEXTURE_PER_AXIS = 8

#: Cut-point record entries (``cut.CutRecord``) held at once: 128 MiB on the device.
RECORD_ENTRIES = 1 << 24
#: Receivers that select cuts for the others of their group (``SharedCutPass.shade_lone``):
#: three, the corners of a triangle, as the merge takes (``cut.merged_cut_radiance``).
LONE_REPRESENTATIVES = 3

log = logging.getLogger("sgreflect")


def _rays(sensor, px, py, size):
    """Camera rays (and their weights) through film positions (px, py) in pixels."""
    pos = mi.Point2f(to_device(mi.Float, px) / size[0], to_device(mi.Float, py) / size[1])
    return sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))


def _footprint(sensor, px, py, size, points):
    """(n,) width of a pixel across the line of sight at `points` (n, 3), the first hits of the
    rays through film positions (px, py): the distance there between those rays and the rays
    one pixel to the right."""
    ray, _ = _rays(sensor, px, py, size)
    side, _ = _rays(sensor, px + 1.0, py, size)
    o, d = (np.asarray(v.numpy(), np.float64).reshape(3, -1).T for v in (ray.o, ray.d))
    o1, d1 = (np.asarray(v.numpy(), np.float64).reshape(3, -1).T for v in (side.o, side.d))
    t = np.einsum('ij,ij->i', points - o, d)
    return np.linalg.norm((o1 - o) + t[:, None] * (d1 - d), axis=1)


def _receivers(i, sid):
    """The pixels of indices i whose rays hit a surface (shape ids sid). A ray that hits nothing
    has no indirect light, and shading it anyway costs a receiver's time wherever it shares a
    SIMD packet with one: the packet's cut loop runs as long as its longest lane. On the GGX
    triangle the pixels between cut points that selected their own cuts were 683 receivers along
    the floor's far edge and the triangle's outline among 4434 of the sky; shading those 683 alone
    took 2.9 s instead of 5.8 s (1 spp, 128 x 128, of a 12 s render on a slow day)."""
    return i[sid[i] != 0xFFFFFFFF]


def _texture_rows(texture, i):
    """The rows i of receivers' texture factors (n, 6), or None where there are none."""
    return None if texture is None else texture[i]


def _shade(shade_fn, sensor, px, py, size, cuts=None, texture=None):
    """Radiance (n, 3) of rays through film positions (px, py) in pixels; texture: None, or the
    receivers' texture factors (n, 6) (``pixel_textures``)."""
    ray, weight = _rays(sensor, px, py, size)
    if texture is not None:
        texture = tuple(mi.Color3f(*(to_device(mi.Float, texture[:, k]) for k in range(j, j + 3))) for j in (0, 3))
    L = shade_fn(ray, cuts, texture) * weight
    dr.eval(L)
    return np.asarray(L.numpy(), np.float64).reshape(3, -1).T


def _surfaces(surface_fn, sensor, px, py, size):
    """(shape id (n,), normal (n, 3), position (n, 3), and any further 3-vectors surface_fn gives,
    each (n, 3)) of the first hits through film positions (px, py)."""
    ray, _ = _rays(sensor, px, py, size)
    sid, *vectors = surface_fn(ray)
    dr.eval(sid, *vectors)
    return (np.asarray(sid.numpy()), *(np.asarray(v.numpy(), np.float64).reshape(3, -1).T for v in vectors))


def pixel_textures(texture_fn, sensor, sid, n, p):
    """(h w, 6): the texture factors (diffuse, specular; ``one_bounce.receiver_texture``) of each
    pixel centre's receiver averaged over the centre and a TEXTURE_PER_AXIS^2 grid of sub-samples
    over the pixel, those on the centre's piece of surface (``cut_points.same_surface``): the
    box-filtered colour of a pixel shaded once at its centre (a checker's edge across it).
    texture_fn(ray) -> (shape id, normal, position, Color3f, Color3f) of the first hits, one ray
    cast; sid, n, p: the centres' first hits (h w,), (h w, 3)."""
    w, h = (int(v) for v in sensor.film().crop_size())
    y, x = (a.ravel() for a in np.mgrid[0:h, 0:w])
    g = (np.arange(TEXTURE_PER_AXIS) + 0.5) / TEXTURE_PER_AXIS
    oy, ox = (np.concatenate([[0.5], a.ravel()]) for a in np.meshgrid(g, g, indexing='ij'))
    total, weight = np.zeros((h * w, 6)), np.zeros(h * w)
    for dx, dy in zip(ox, oy):
        s_sid, s_n, s_p, d, s = _surfaces(texture_fn, sensor, x + dx, y + dy, (w, h))
        on = cut_points.same_surface(s_sid, s_n, s_p, sid, n, p, CREASE_COS) | ((dx == 0.5) & (dy == 0.5))
        total[on] += np.concatenate([d, s], axis=1)[on]
        weight += on
    return total / np.maximum(weight, 1.0)[:, None]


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


def _neighbour_pairs():
    """Index pairs (a, b) of every two 4-neighbouring pixels of an (h, w, ...) array."""
    for axis in (0, 1):
        a, b = [slice(None)] * 2, [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        yield tuple(a), tuple(b)


def _same_surface(shape, normal, a, b):
    """Whether the pixel centres a and b (``_neighbour_pairs``) see the same shape, not across a crease."""
    return (shape[a] == shape[b]) & (np.einsum('...j,...j->...', normal[a], normal[b]) >= CREASE_COS)


def edge_pixels(shape, normal):
    """(h, w) bool: pixels whose 4-neighbourhood holds another shape id (the background,
    0xFFFFFFFF, included) or a crease."""
    edge = np.zeros(shape.shape, bool)
    for a, b in _neighbour_pairs():
        diff = ~_same_surface(shape, normal, a, b) & ((shape[a] != 0xFFFFFFFF) | (shape[b] != 0xFFFFFFFF))
        edge[a] |= diff
        edge[b] |= diff
    return edge


def sharp_light_pixels(light, total, shape, normal, texture=None):
    """(h, w) bool: pixels where the one-bounce light `light` (h, w, 3) at the centres bends by
    more than SHARP_LIGHT times the mean `total` light (h, w, 3: direct plus one-bounce) of the
    three centres (at least SHARP_LIGHT_FLOOR times the image's median), colour channels
    averaged: |L(i - 1) - 2 L(i) + L(i + 1)| along a row or a column, the three centres on one
    surface. That is a caustic's or an indirect shadow's sharp edge, or the light
    next to a contact, which the centre alone does not box-filter; the centre of a pixel the
    light crosses linearly is its box-filtered value. texture: None, or the centres' texture
    factors (h, w, 6) (``pixel_textures``): both lights are divided by the colour factor (the
    diffuse one where the diffuse colour is textured, else the specular one), so that a
    texture's edge, whose pixel mean the centre already holds, is not taken for the light's."""
    L, T = light.mean(axis=2), total.mean(axis=2)
    if texture is not None:
        diffuse, specular = texture[..., :3].mean(axis=2), texture[..., 3:].mean(axis=2)
        colour = np.maximum(np.where(np.abs(diffuse - 1.0) > 1e-6, diffuse, specular), 1e-3)
        L, T = L / colour, T / colour
    floor = SHARP_LIGHT_FLOOR * np.median(T[T > 0]) if (T > 0).any() else 0.0
    sharp = np.zeros(shape.shape, bool)
    for axis in (0, 1):
        m, a, b = [[slice(None)] * 2 for _ in range(3)]
        m[axis], a[axis], b[axis] = slice(1, -1), slice(None, -2), slice(2, None)
        m, a, b = tuple(m), tuple(a), tuple(b)
        sharp[m] |= (_same_surface(shape, normal, m, a) & _same_surface(shape, normal, m, b)
                     & (np.abs(L[a] - 2.0 * L[m] + L[b]) > SHARP_LIGHT * np.maximum((T[a] + T[m] + T[b]) / 3.0, floor)))
    return sharp


def render(shade_fn, surface_fn, sensor, edge_spp, shared=None, texture_fn=None, direct=None):
    """The indirect image (h, w, 3) as numpy float32; non-finite pixels are reported and set to 0.

    shade_fn(ray, cuts, texture) -> Color3f radiance for a wavefront of rays, cuts being None
    (each ray selects its own cut), a ``cut.CutRecord`` or a ``cut.SharedCuts`` (see
    ``one_bounce.indirect``), texture None (the receivers' colours at their points) or the
    factors on them (``one_bounce.receiver``);
    surface_fn(ray) -> (UInt32 shape id, Vector3f normal, Point3f position) of the first hits
    (0xFFFFFFFF, zeros where a ray hits nothing). shared: None, or a ``SharedCutPass`` that
    selects cuts only at cut points and merges them at the pixels between (``cut_points``).
    texture_fn: None (no textured receiver), or texture_fn(ray) -> surface_fn's values and the
    factors on the colours of the rays' first hits (``one_bounce.receiver_texture``): the pixel
    centres are then shaded with them averaged over each pixel (``pixel_textures``).
    direct: None, or the direct image (h, w, 3) the one-bounce light is added to; the bend
    that makes a pixel supersampled is measured against their sum (``sharp_light_pixels``).
    """
    w, h = (int(v) for v in sensor.film().crop_size())
    y, x = (a.ravel() for a in np.mgrid[0:h, 0:w])
    sid, n, p = _surfaces(surface_fn, sensor, x + 0.5, y + 0.5, (w, h))
    tex = None if texture_fn is None else pixel_textures(texture_fn, sensor, sid, n, p)
    points = None                               # the cut points' cuts (``SharedCutPass``)
    if shared is None or min(w, h) < 2:       # a grid needs two cut points per axis
        L = np.zeros((h * w, 3))
        hit = _receivers(np.arange(h * w), sid)
        L[hit] = _shade(shade_fn, sensor, x[hit] + 0.5, y[hit] + 0.5, (w, h), texture=_texture_rows(tex, hit))
    else:
        L, points = shared.render(shade_fn, sensor, sid, n, p, tex)
    centres = (L.reshape(h, w, 3), sid.reshape(h, w), n.reshape(h, w, 3), p.reshape(h, w, 3))
    img = centres[0].copy()
    k = int(round(np.sqrt(max(edge_spp, 1))))
    tex_image = None if tex is None else tex.reshape(h, w, 6)
    total = img if direct is None else img + direct
    sharp = sharp_light_pixels(img, total, centres[1], centres[2], tex_image)
    edge = edge_pixels(centres[1], centres[2]) | sharp
    sub_samples = None                          # (edge, samples) for ``reconstruct``
    if k > 1 and edge.any():
        values, px, py = _edge_samples(shade_fn, surface_fn, sensor, centres, edge, sharp, k, shared, points,
                                       None if tex is None else (texture_fn, tex_image))
        img[edge] = values.mean(axis=1)         # a non-finite sub-sample is reported with its pixel below
        sub_samples = (edge, (np.where(np.isfinite(values), values, 0.0).reshape(-1, 3), px, py, k))
    bad = ~np.isfinite(img).all(axis=2)
    if bad.any():
        log.warning("sgreflect: the one-bounce light of %d of %d pixels is not finite and is set to 0 "
                    "(a numerical failure of the SG model: please report the scene)", bad.sum(), bad.size)
        img[bad] = 0.0
    return reconstruct(img, sensor.film().rfilter(), *(sub_samples or ())).astype(np.float32)


#: Points per pixel of the midpoint rule that integrates the reconstruction filter over a pixel.
FILTER_POINTS = 32


def _filter(rfilter, x):
    """The filter's value (numpy) at offsets x (numpy, pixels)."""
    values = rfilter.eval(mi.Float(np.ravel(x).astype(np.float32))).numpy()
    return np.asarray(values, np.float64).reshape(np.shape(x))


def filter_weights(rfilter):
    """(2 r + 1,) weights of a Mitsuba reconstruction filter for the pixel offsets -r .. r: the
    filter integrated over each pixel (midpoint rule), r the pixels its radius reaches beyond
    the centre pixel (0 for the box filter)."""
    r = int(np.ceil(rfilter.radius() - 0.5 - 1e-6))
    t = np.arange(-r, r + 1)[:, None] + (np.arange(FILTER_POINTS) + 0.5) / FILTER_POINTS - 0.5
    return _filter(rfilter, t).mean(axis=1)


def _convolve(img, weights):
    """img (h, w, c) convolved with the separable kernel `weights` along both axes, zero outside."""
    r = len(weights) // 2
    for axis in (0, 1):
        n = img.shape[axis]
        pad = [(0, 0)] * img.ndim
        pad[axis] = (r, r)
        padded = np.pad(img, pad)
        img = sum(wk * np.take(padded, np.arange(k, k + n), axis=axis) for k, wk in enumerate(weights))
    return img


def reconstruct(img, rfilter, edge=None, samples=None):
    """The film's pixel values (h, w, c) from box-filtered ones `img`, as Mitsuba's film makes
    them from samples spread uniformly over each pixel: a pixel outside `edge` (h, w bool)
    spreads its value to its neighbours with the filter integrated over it (``filter_weights``:
    the light is smooth there); a pixel in `edge` spreads each of its k x k sub-samples
    (samples = (values (m, c), film positions px, py (m,) in pixels, k)) with the filter's value
    at it, weight 1/k^2; each pixel divides by the weight it received. A box filter returns img."""
    weights = filter_weights(rfilter)
    if len(weights) == 1:
        return img
    h, w = img.shape[:2]
    smooth = np.ones((h, w, 1)) if edge is None else (~edge)[..., None].astype(np.float64)
    acc = _convolve(img * smooth, weights)
    norm = _convolve(smooth, weights)[..., 0]
    if samples is not None:
        values, px, py, k = samples
        ix, iy = np.floor(px).astype(np.int64), np.floor(py).astype(np.int64)
        reach = range(-int(np.ceil(rfilter.radius())), int(np.ceil(rfilter.radius())) + 1)
        wx = [_filter(rfilter, ix + dx + 0.5 - px) / (k * k) for dx in reach]
        for dy in reach:
            cy = iy + dy
            wy = _filter(rfilter, cy + 0.5 - py)
            for dx, wx_d in zip(reach, wx):
                cx = ix + dx
                wgt = wy * wx_d
                on = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h) & (wgt != 0)
                np.add.at(acc, (cy[on], cx[on]), wgt[on, None] * values[on])
                np.add.at(norm, (cy[on], cx[on]), wgt[on])
    out = img.copy()
    held = np.abs(norm) > 1e-12
    out[held] = acc[held] / norm[held, None]
    return out


def _edge_samples(shade_fn, surface_fn, sensor, centres, edge, sharp, k, shared=None, points=None, textures=None):
    """(values (m, k^2, 3), film positions px, py (m k^2,) in pixels): the k x k sub-samples of
    each of the m `edge` pixels (their mean is the pixel's box-filtered light).

    A sub-sample's light is the bilinear interpolation of the four pixel centres around it, over
    those on its own piece of surface (``cut_points.same_surface``; the weights renormalised): the
    light is smooth over a surface and the centres are shaded already, so what a silhouette pixel
    needs is the share of each surface, which the sub-samples' first hits give. Centres further
    than BORROW_REACH pixel footprints from the sub-sample, or whose normals are further from its
    own than BORROW_COS, do not count (a surface seen at a grazing angle, where one pixel spans
    much of it: the ceiling of a box at its crease with the back wall got 1.5x its light; a
    curved glossy surface). The sub-samples with no such centre around them (a feature thinner
    than a pixel, a grazing or strongly curved surface) are shaded on a SHADED_PER_AXIS^2 grid
    of cells over the pixel: the mean position of a cell's such sub-samples is shaded and those
    on its surface copy it; one on another surface is shaded itself (with 8 x 8 sub-samples the
    Cornell box's indirect pass took 48 s shading each of them, 26 s so, at the same error). The
    mean position, not the cell's first such sub-sample: that one lies off their middle toward
    the pixel's corner, which put the shaded floor pixels next to the GGX triangle's contact up
    to 16 % off.
    With a ``SharedCutPass`` the shaded points merge the cut points' cuts where they may, or
    share cuts within their pixel (``SharedCutPass.shade_lone``; points: the ``PointCuts`` of its
    ``render``).
    centres: (light (h, w, 3), shape id (h, w), normal (h, w, 3), position (h, w, 3)) at the
    pixel centres; sharp: (h, w) bool, the pixels around whose centres the light is not smooth
    (``sharp_light_pixels``): their sub-samples are all shaded so, and no sub-sample takes light
    from their centres. textures: None (no textured receiver), or (``render``'s texture_fn, the
    centres' texture factors (h, w, 6)): the shaded points in a sharp pixel on its centre's
    surface take the pixel's mean colour, as its centre does, the others their own."""
    light, sid, n, p = centres
    h, w = sid.shape
    ey, ex = np.nonzero(edge)
    g = (np.arange(k) + 0.5) / k
    oy, ox = (a.ravel() for a in np.meshgrid(g, g, indexing='ij'))
    px, py = (ex[:, None] + ox[None, :]).ravel(), (ey[:, None] + oy[None, :]).ravel()
    s_sid, s_n, s_p = _surfaces(surface_fn, sensor, px, py, (w, h))
    reach = BORROW_REACH * _footprint(sensor, px, py, (w, h), s_p)
    x0, y0 = np.floor(px - 0.5).astype(np.int64), np.floor(py - 0.5).astype(np.int64)
    fx, fy = px - 0.5 - x0, py - 0.5 - y0
    value, weight = np.zeros((len(px), 3)), np.zeros(len(px))
    for dx in (0, 1):
        for dy in (0, 1):
            cx, cy = np.clip(x0 + dx, 0, w - 1), np.clip(y0 + dy, 0, h - 1)
            wgt = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy)
            near = np.linalg.norm(p[cy, cx] - s_p, axis=1) <= reach
            wgt = wgt * near * ~sharp[cy, cx] * cut_points.same_surface(s_sid, s_n, s_p, sid[cy, cx], n[cy, cx],
                                                                        p[cy, cx], BORROW_COS)
            value += wgt[:, None] * light[cy, cx]
            weight += wgt
    held = weight > 0
    value[held] /= weight[held, None]
    held &= ~np.repeat(sharp[ey, ex], k * k)
    lone = _receivers(np.nonzero(~held)[0], s_sid)
    if len(lone):
        # in each cell of a c x c grid over the pixel (c: SHADED_PER_AXIS, SHARP_PER_AXIS in a
        # sharp pixel) the mean position of its lone sub-samples is shaded, and those on its
        # surface copy it; the others are shaded themselves
        j, pixel = lone % (k * k), lone // (k * k)
        c = np.minimum(k, np.where(sharp[ey, ex], SHARP_PER_AXIS, SHADED_PER_AXIS))[pixel]
        S = SHADED_PER_AXIS
        cells, cell = np.unique(pixel * S * S + (j // k * c // k) * S + (j % k * c // k), return_inverse=True)
        count = np.bincount(cell)
        cx, cy = (np.bincount(cell, weights=v[lone]) / count for v in (px, py))
        c_sid, c_n, c_p = _surfaces(surface_fn, sensor, cx, cy, (w, h))
        copies = cut_points.same_surface(s_sid[lone], s_n[lone], s_p[lone], c_sid[cell], c_n[cell], c_p[cell],
                                         BORROW_COS)
        used = np.unique(cell[copies])
        own = lone[~copies]
        at = lambda a, b: np.concatenate([a[used], b[own]])
        qx, qy, q_sid, q_n, q_p = at(cx, px), at(cy, py), at(c_sid, s_sid), at(c_n, s_n), at(c_p, s_p)
        q_pixel = np.concatenate([cells[used] // (S * S), pixel[~copies]])
        q_tex = None if textures is None else _sub_sample_textures(textures, sensor, qx, qy, q_pixel,
                                                                   (ey, ex), sharp, (q_sid, q_n, q_p), centres)
        if shared is None:
            shaded = _shade(shade_fn, sensor, qx, qy, (w, h), texture=q_tex)
        else:
            group = q_pixel.astype(np.int64) << 32 | q_sid
            shaded = shared.shade_lone(shade_fn, sensor, qx, qy, (w, h), group, q_sid, q_n, q_p, points, q_tex)
        cell_light = np.zeros((len(cells), 3))
        cell_light[used] = shaded[:len(used)]
        value[lone[copies]] = cell_light[cell[copies]]
        value[own] = shaded[len(used):]
    return value.reshape(len(ex), k * k, 3), px, py


def _sub_sample_textures(textures, sensor, qx, qy, q_pixel, edge_yx, sharp, hits, centres):
    """(m, 6): the texture factors of m shaded sub-samples (film positions qx, qy, in the edge
    pixels q_pixel, indices into edge_yx = (rows, columns)): their own, or in a `sharp` pixel on
    its centre's piece of surface (hits: their shape ids, normals, positions) the pixel's mean
    (textures: ``_edge_samples``'s)."""
    texture_fn, tex = textures
    w, h = (int(v) for v in sensor.film().crop_size())
    *_, d, s = _surfaces(texture_fn, sensor, qx, qy, (w, h))
    own = np.concatenate([d, s], axis=1)
    y, x = edge_yx[0][q_pixel], edge_yx[1][q_pixel]
    _, sid, n, p = centres
    mean = sharp[y, x] & cut_points.same_surface(*hits, sid[y, x], n[y, x], p[y, x], CREASE_COS)
    own[mean] = tex[y[mean], x[mean]]
    return own


@dataclass
class SelectedCuts:
    """Cuts selected at n receivers (``SharedCutPass._select``): ids (n, width), sorted by leaf
    position (``cut_points.sort_by_leaf``); counts (n,) (0: the cut visited more than its
    record's capacity and is lost, or there is no receiver); levels (n,), the levels they took
    (``cut.CutRecord``) and scales (n,), the estimates their thresholds were taken against."""
    ids: np.ndarray
    counts: np.ndarray
    levels: np.ndarray
    scales: np.ndarray


@dataclass
class PointCuts:
    """The cut points' cuts of a ``SharedCutPass.render``, and their first hits (shape ids (P,),
    normals, positions (P, 3)), for receivers between them that are no pixel centres."""
    grid: cut_points.Grid
    cuts: SelectedCuts
    sid: np.ndarray
    n: np.ndarray
    p: np.ndarray


@dataclass
class SharedCutPass:
    """Pixel centres shaded with cuts selected every ``spacing`` pixels (``cut_points``).

    cap: the entries of a cut point's record (``cut.record_capacity``); leaf_first: ``tree.leaf_spans``'s first."""
    spacing: int
    cap: int
    leaf_first: np.ndarray

    def render(self, shade_fn, sensor, sid, n, p, texture=None):
        """Light (h w, 3) at the pixel centres, row by row, whose first hits have shape ids sid
        (h w,), normals n and positions p (h w, 3), and the ``PointCuts``; texture: None or their
        receivers' texture factors (h w, 6) (``pixel_textures``)."""
        w, h = (int(v) for v in sensor.film().crop_size())
        size = (w, h)
        grid = cut_points.Grid.over(w, h, self.spacing)
        y, x = (a.ravel() for a in np.mgrid[0:h, 0:w])
        img = np.zeros((h * w, 3))

        # The cut points select their cuts and keep them.
        gx, gy = grid.points()
        g = gy * w + gx
        img[g], cuts = self._select(shade_fn, sensor, gx + 0.5, gy + 0.5, size, _texture_rows(texture, g))

        # The other pixels: merged corner cuts where the three corners agree, else their own.
        rest = np.nonzero(~grid.is_point(w, h).ravel())[0]
        corners, share = cut_points.sharing_points(grid, x[rest], y[rest], sid[rest], n[rest], p[rest], sid[g], n[g],
                                                   p[g], cuts.counts > 0, CREASE_COS)
        q = rest[share]
        img[q] = self._merge(shade_fn, sensor, x[q] + 0.5, y[q] + 0.5, size, cuts, corners[share],
                             _texture_rows(texture, q))
        own = _receivers(rest[~share], sid)
        if len(own):
            img[own] = _shade(shade_fn, sensor, x[own] + 0.5, y[own] + 0.5, size, texture=_texture_rows(texture, own))
        return img, PointCuts(grid, cuts, sid[g], n[g], p[g])

    def shade_lone(self, shade_fn, sensor, px, py, size, group, sid, n, p, points, texture=None):
        """Light (m, 3) at receivers that are no pixel centres (film positions px, py; shape ids,
        normals, positions of their first hits sid, n, p; texture: see ``_shade``). Those whose
        grid triangle's three cut points lie on their own piece of surface merge the cut points'
        cuts (points: the ``PointCuts`` of ``render``), as the pixel centres between them do, and
        so do those with three other cut points of their surface near (``cut_points.sharing_points``;
        on the ring the sub-samples of its sharp pixels, next to its contact with the floor,
        selected three cuts each, and the render took 7 % longer); the others share cuts within each
        `group` (``_shade_groups``). A pixel centre that merged cut points beyond its triangle
        put the ring's indirect rel MSE 17 % up, where its sub-samples' changed it by 1 %."""
        light = np.zeros((len(px), 3))
        corners, near = cut_points.sharing_points(points.grid, px - 0.5, py - 0.5, sid, n, p, points.sid, points.n,
                                                  points.p, points.cuts.counts > 0, CREASE_COS, beyond=True)
        light[near] = self._merge(shade_fn, sensor, px[near], py[near], size, points.cuts, corners[near],
                                  _texture_rows(texture, near))
        far = ~near
        if far.any():
            light[far] = self._shade_groups(shade_fn, sensor, px[far], py[far], size, group[far], sid[far], n[far],
                                            p[far], _texture_rows(texture, far))
        return light

    def _shade_groups(self, shade_fn, sensor, px, py, size, group, sid, n, p, texture=None):
        """Light (m, 3) at receivers (as ``shade_lone``) close together within each `group`
        (int keys: the shaded sub-samples of one edge pixel on one shape). A group of more than
        LONE_REPRESENTATIVES receivers selects cuts at that many of them, spread over it (the
        first, the middle and the last in their order), and the others merge those cuts where all
        of them lie on their own piece of surface (``cut_points.same_surface``), as the pixels
        between cut points do; the rest select their own."""
        m, R = len(px), LONE_REPRESENTATIVES
        light = np.zeros((m, 3))
        _, of, count = np.unique(group, return_inverse=True, return_counts=True)   # of: each one's group
        order = np.argsort(of, kind='stable')       # group by group, each in its receivers' order
        start = np.cumsum(count) - count
        big = count > R
        reps = order[start[big, None] + np.round(np.linspace(0.0, 1.0, R)[None, :] * (count[big, None] - 1))
                     .astype(np.int64)].ravel()
        light[reps], cuts = self._select(shade_fn, sensor, px[reps], py[reps], size, _texture_rows(texture, reps))
        block = np.full(len(count), -1)
        block[big] = np.arange(big.sum())           # a big group's representatives: reps[R b : R b + R]
        rows = block[of][:, None] * R + np.arange(R)[None, :]
        is_rep = np.zeros(m, bool)
        is_rep[reps] = True
        c = np.nonzero(~is_rep & (block[of] >= 0))[0]
        ok = cut_points.usable(rows[c], sid[c], n[c], p[c], sid[reps], n[reps], p[reps], BORROW_COS)
        q = c[ok & (cuts.counts[rows[c]] > 0).all(axis=1)]
        light[q] = self._merge(shade_fn, sensor, px[q], py[q], size, cuts, rows[q], _texture_rows(texture, q))
        own = np.setdiff1d(np.nonzero(~is_rep)[0], q)
        if len(own):
            light[own] = _shade(shade_fn, sensor, px[own], py[own], size, texture=_texture_rows(texture, own))
        return light

    def _select(self, shade_fn, sensor, px, py, size, texture=None):
        """Light (n, 3) at film positions (px, py) (receivers' texture factors `texture`, see
        ``_shade``), each receiver selecting its own cut and
        keeping it, RECORD_ENTRIES record entries at a time, and their ``SelectedCuts``."""
        chunk = max(1, RECORD_ENTRIES // self.cap)
        light, parts = np.zeros((len(px), 3)), []
        for k in range(0, len(px), chunk):
            c = slice(k, k + chunk)
            record = cut.CutRecord.empty(len(px[c]), self.cap)
            light[c] = _shade(shade_fn, sensor, px[c], py[c], size, record, _texture_rows(texture, c))
            parts.append(record.selected())
        if not parts:
            return light, SelectedCuts(np.zeros((0, 1), np.uint32), np.zeros(0, np.int64), np.zeros(0, np.uint32),
                                       np.zeros(0))
        width = max(p[0].shape[1] for p in parts)
        ids = np.concatenate([np.pad(p[0], ((0, 0), (0, width - p[0].shape[1]))) for p in parts])
        counts, levels, scales = (np.concatenate([p[k] for p in parts]) for k in (1, 2, 3))
        lost = sum(p[4] for p in parts)
        if lost:
            log.info("sgreflect: %d of %d receivers whose cuts others share visited more than %d elements; the "
                     "receivers that would share them select their own", lost, len(px), self.cap)
        return light, SelectedCuts(cut_points.sort_by_leaf(ids, counts, self.leaf_first), counts, levels, scales)

    @staticmethod
    def _merge(shade_fn, sensor, px, py, size, cuts, rows, texture=None):
        """Light (n, 3) at film positions (px, py) (texture: see ``_shade``), each receiver
        evaluating the finest common refinement of the three cuts rows (n, 3) of ``_select``'s
        ``SelectedCuts``, refined where it is too coarse for it (``cut.merged_cut_radiance``)."""
        light = np.zeros((len(px), 3))
        if len(px):
            # lanes in order of their largest cut: the merge loop runs as long as the longest lane
            # of each SIMD packet, so lanes of like length share packets
            order = np.argsort(cuts.counts[rows].max(axis=1), kind='stable')
            mine = rows[order]
            u32 = lambda a: to_device(mi.UInt32, a, np.uint32)
            shared = cut.SharedCuts(u32(cuts.ids), u32(cuts.counts), u32(cuts.levels), to_device(mi.Float, cuts.scales),
                                    cuts.ids.shape[1], [u32(mine[:, k]) for k in range(3)])
            light[order] = _shade(shade_fn, sensor, px[order], py[order], size, shared,
                                  _texture_rows(texture, order))
        return light
