"""Cuts shared between pixels (ALGORITHM.md §6.3): selected at cut points, merged at the pixels between.

The paper selects cuts at the receiver mesh's vertices and gives each pixel the three cuts of
its triangle's corners. Mitsuba's receivers are often no meshes (``rectangle``, ``sphere``) or
meshes whose vertices have nothing to do with the image (a floor of two triangles, a statue of a
million), so the cut points here are the vertices of a regular mesh laid over the image: the
pixel centres every ``spacing`` pixels, the last row and column included. Each grid cell is split
along its diagonal into two triangles. A pixel whose triangle's three corners hit the same shape
as it does, with normals on the same side of a crease as its own and near its tangent plane, merges
their three cuts (``cut.merged_cut_radiance``: the finest common refinement, so a node any corner
refines is refined at the pixel) and evaluates that at its own receiver; every other pixel (a
silhouette, a crease, a depth step) selects its own cut.

Pixel coordinates: x to the right, y down, integer indices of pixel centres.
"""
from dataclasses import dataclass

import numpy as np

#: A corner further from the pixel's tangent plane than this fraction of its distance does not
#: either (a depth step on the same shape; a smooth curved surface stays below it).
PLANE_TOL = 0.3
#: A receiver whose grid triangle a silhouette, crease or depth step crosses may merge the cuts
#: of the three nearest cut points on its own piece of surface among the NEAR_POINTS x
#: NEAR_POINTS around its grid cell (``sharing_points``, `beyond`): one cell further on every side.
NEAR_POINTS = 4


def axis_points(n, spacing):
    """Pixel indices of the cut points along an axis of n pixels: 0, spacing, ..., and n - 1."""
    return np.unique(np.append(np.arange(0, n, spacing), n - 1))


@dataclass
class Grid:
    """The cut points of a w x h image: xs x ys pixel centres, numbered row by row."""
    xs: np.ndarray
    ys: np.ndarray

    @classmethod
    def over(cls, w, h, spacing):
        return cls(axis_points(w, spacing), axis_points(h, spacing))

    @property
    def size(self):
        return len(self.xs) * len(self.ys)

    def points(self):
        """(size,) x and y pixel indices of the cut points."""
        y, x = np.meshgrid(self.ys, self.xs, indexing='ij')
        return x.ravel(), y.ravel()

    def is_point(self, w, h):
        """(h, w) bool: the pixels that are cut points."""
        out = np.zeros((h, w), bool)
        out[np.ix_(self.ys, self.xs)] = True
        return out

    def corners(self, x, y):
        """(n, 3) cut-point indices of the triangle of the grid cell holding pixels (x, y)."""
        i = np.clip(np.searchsorted(self.xs, x, 'right') - 1, 0, len(self.xs) - 2)
        j = np.clip(np.searchsorted(self.ys, y, 'right') - 1, 0, len(self.ys) - 2)
        fx = (x - self.xs[i]) / (self.xs[i + 1] - self.xs[i])
        fy = (y - self.ys[j]) / (self.ys[j + 1] - self.ys[j])
        nx = len(self.xs)
        c00, c10, c01, c11 = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
        lower = fx + fy <= 1.0
        return np.stack([np.where(lower, c00, c11), c10, c01], axis=1)

    def near_points(self, x, y):
        """((n, NEAR_POINTS^2) indices of the cut points around the grid cell holding pixels
        (x, y), -1 past the grid's border; their squared distances from the pixels, in pixels^2)."""
        reach = np.arange(NEAR_POINTS) - (NEAR_POINTS // 2 - 1)
        i = np.clip(np.searchsorted(self.xs, x, 'right') - 1, 0, len(self.xs) - 2)[:, None] + reach[None, :]
        j = np.clip(np.searchsorted(self.ys, y, 'right') - 1, 0, len(self.ys) - 2)[:, None] + reach[None, :]
        inside = ((i >= 0) & (i < len(self.xs)))[:, None, :] & ((j >= 0) & (j < len(self.ys)))[:, :, None]
        i, j = np.clip(i, 0, len(self.xs) - 1), np.clip(j, 0, len(self.ys) - 1)
        dist = (self.xs[i] - x[:, None])[:, None, :] ** 2 + (self.ys[j] - y[:, None])[:, :, None] ** 2
        ids = np.where(inside, j[:, :, None] * len(self.xs) + i[:, None, :], -1)
        return ids.reshape(len(x), -1), dist.reshape(len(x), -1)


def same_surface(shape, normal, position, other_shape, other_normal, other_position, crease_cos):
    """(n,) bool: the points (shape id, normal, position each, (n,) / (n, 3)) and the others lie
    on one smooth piece of surface: same shape (not the background, 0xFFFFFFFF), normals within
    crease_cos (cosine), each other point near the point's tangent plane (no depth step)."""
    d = other_position - position
    return ((shape != 0xFFFFFFFF) & (other_shape == shape)
            & (np.einsum('ij,ij->i', other_normal, normal) >= crease_cos)
            & (np.abs(np.einsum('ij,ij->i', d, normal)) <= PLANE_TOL * np.linalg.norm(d, axis=1)))


def usable(corner_ids, shape, normal, position, corner_shape, corner_normal, corner_position, crease_cos):
    """(n,) bool: the pixels (shape id, normal, position each) whose three corners may share their
    cut: all three on the pixel's own piece of surface (``same_surface``)."""
    ok = np.ones(len(shape), bool)
    for k in range(3):
        c = corner_ids[:, k]
        ok &= same_surface(shape, normal, position, corner_shape[c], corner_normal[c], corner_position[c],
                           crease_cos)
    return ok


def sharing_points(grid, x, y, shape, normal, position, point_shape, point_normal, point_position, has_cut,
                   crease_cos, beyond=False):
    """(corner ids (n, 3), ok (n,)): the three cut points whose cuts the receivers at pixel
    coordinates (x, y) merge (shape id, normal, position of their first hits each; the cut
    points': point_*, and has_cut (P,) bool, whether a point kept its cut). Their grid
    triangle's (``Grid.corners``) where its three corners lie on the receiver's own piece of
    surface (``same_surface``) and have cuts; else, `beyond`, the three nearest such cut points
    around its cell (``Grid.near_points``: next to a silhouette or a contact line, its own
    surface's cut points beyond its triangle). ok: False where there are not three."""
    corners = grid.corners(x, y)
    ok = (usable(corners, shape, normal, position, point_shape, point_normal, point_position, crease_cos)
          & has_cut[corners].all(axis=1))
    rest = np.nonzero(~ok)[0] if beyond else []
    if len(rest):
        ids, dist = grid.near_points(x[rest], y[rest])
        c, r = np.maximum(ids.ravel(), 0), np.repeat(rest, ids.shape[1])
        fit = (ids.ravel() >= 0) & has_cut[c] & same_surface(shape[r], normal[r], position[r], point_shape[c],
                                                             point_normal[c], point_position[c], crease_cos)
        dist = np.where(fit.reshape(ids.shape), dist, np.inf)
        nearest = np.argsort(dist, axis=1, kind='stable')[:, :3]
        corners[rest] = np.take_along_axis(ids, nearest, axis=1)
        ok[rest] = np.isfinite(np.take_along_axis(dist, nearest[:, 2:], axis=1)[:, 0])
    return corners, ok


def sort_by_leaf(ids, size, leaf_first):
    """Each row of ids (P, cap) sorted by the elements' first leaf position, its first size[k]
    entries (the cut) first; what follows is padding."""
    cap = ids.shape[1]
    key = leaf_first[ids].astype(np.float64)
    key[np.arange(cap)[None, :] >= size[:, None]] = np.inf
    return np.take_along_axis(ids, np.argsort(key, axis=1, kind='stable'), axis=1)
