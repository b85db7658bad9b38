"""Reflector tree: a binary tree over the triangles of each large mesh (ALGORITHM.md §5.1). numpy only.

Elements are numbered so that leaves and inner nodes share one index space: 0..N-1 are the
triangles (the leaves), N..N+M-1 the inner nodes. A mesh (a `group`) with at least `threshold`
triangles gets its own tree; the triangles of smaller meshes stay on their own ("loose").

Build: top-down and level by level. At every inner node, the principal axis of the area-weighted
covariance of the 6-D points (triangle centroid, face normal x `normal_scale`) is found, and the
node's triangles are split at the median of their projections on it (the first half has
ceil(n/2) triangles), so every tree is balanced with depth ceil(log2 n). A level costs one
segmented sort (numpy lexsort), so the build is O(N log^2 N) in numpy operations.

Node statistics are then combined bottom-up from the children (`combine`): area, area-weighted
centre, area vector sum(A n), bounding box, positional covariance (the triangles' own extent
included), normal cone (holding the face and shading normals), and the member nearest the centre
(the node's representative). Radiance and reflected lobes are aggregated the same way by
`node_radiance_range`, `node_radiant_vectors` and `node_lobes`.
"""
from dataclasses import dataclass

import numpy as np


@dataclass
class Tree:
    """A forest over N triangles. Per-element arrays have N + M rows; per-node arrays M rows."""
    n_triangles: int
    left: np.ndarray        # (M,) element index of each node's first child
    right: np.ndarray       # (M,) element index of its second child
    depth: np.ndarray       # (M,) depth of each node (roots: 0)
    roots: np.ndarray       # element indices of the tree roots
    loose: np.ndarray       # triangles not in any tree (their mesh has fewer than `threshold`)
    area: np.ndarray        # (E,) m^2
    centre: np.ndarray      # (E, 3) area-weighted mean centroid
    area_vector: np.ndarray  # (E, 3) sum of A n (face normals); |.|/area is the node's flatness
    normal: np.ndarray      # (E, 3) unit area vector (the mean normal)
    cone: np.ndarray        # (E,) half-angle (rad) of a cone about `normal` holding every face
                            # (and shading) normal
    box_lo: np.ndarray      # (E, 3)
    box_hi: np.ndarray      # (E, 3)
    covariance: np.ndarray  # (E, 3, 3) positional covariance of the area (m^2)
    representative: np.ndarray  # (E,) the member triangle whose centroid is nearest `centre`

    @property
    def n_nodes(self):
        return len(self.left)

    def parents(self):
        """(M,) element index of each inner node's parent (0 for the roots, which have none)."""
        parent = np.zeros(self.n_nodes, np.int64)
        for kids in (self.left, self.right):
            inner = kids >= self.n_triangles
            parent[kids[inner] - self.n_triangles] = self.n_triangles + np.nonzero(inner)[0]
        return parent

    def visibility_members(self):
        """(M, 4) triangles spread over each inner node, toward which its visibility is tested:
        the representatives of its grandchildren (a child that is a leaf stands for itself, twice)."""
        N = self.n_triangles
        rep = lambda e: np.where(e < N, e, self.representative[np.maximum(e, N)])
        kid = lambda e, side: np.where(e < N, e, side[np.maximum(e - N, 0)])
        return np.stack([rep(kid(c, side)) for c in (self.left, self.right) for side in (self.left, self.right)],
                        axis=1)

    def members(self, element):
        """Triangle indices under one element (recursive; for tests and checks)."""
        out, stack = [], [element]
        while stack:
            e = stack.pop()
            if e < self.n_triangles:
                out.append(e)
            else:
                stack += [self.left[e - self.n_triangles], self.right[e - self.n_triangles]]
        return np.array(sorted(out), np.int64)

    def leaf_spans(self):
        """(first, last) (E,) each: the positions of an element's first and last triangle when the
        trees' triangles are listed left child first, root after root (loose triangles: 0, 0).
        The elements of a cut partition these positions into intervals, which is how cuts are
        merged (``cut.merged_cut_radiance``)."""
        N = self.n_triangles
        count = np.ones(N + self.n_nodes, np.int64)
        for elem, kids in self.levels():
            count[elem] = count[kids].sum(axis=1)
        first = np.zeros(N + self.n_nodes, np.int64)
        first[self.roots] = np.cumsum(count[self.roots]) - count[self.roots]
        for elem, kids in reversed(list(self.levels())):
            first[kids[:, 0]] = first[elem]
            first[kids[:, 1]] = first[elem] + count[kids[:, 0]]
        last = first + count - 1
        last[self.loose] = 0
        return first, last

    def levels(self):
        """(elements (K,), children (K, 2)) of the inner nodes, one level at a time, deepest first,
        so that a node's children are always done before it."""
        for lvl in range(int(self.depth.max(initial=-1)), -1, -1):
            nodes = np.nonzero(self.depth == lvl)[0]
            yield self.n_triangles + nodes, np.stack([self.left[nodes], self.right[nodes]], axis=1)


def build(vertices, groups, threshold, normal_scale, shading_normals=None):
    """Build the forest. vertices: (N, 3, 3) world-space triangles; groups: (N,) mesh id of each;
    normal_scale: length (m) that a unit normal counts for in the 6-D split points;
    shading_normals: (N, 3) unit shading normals at the centroids, which the normal cones then
    hold as well (default: the face normals)."""
    N = len(vertices)
    e1, e2 = vertices[:, 1] - vertices[:, 0], vertices[:, 2] - vertices[:, 0]
    cross = np.cross(e1, e2)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / np.maximum(2.0 * area, 1e-300)[:, None]
    centroid = vertices.mean(axis=1)
    points = np.concatenate([centroid, normal_scale * normal], axis=1)
    weight = np.maximum(area, 1e-30)

    ids, counts = np.unique(groups, return_counts=True)
    big = np.isin(groups, ids[counts >= max(threshold, 2)])   # a tree root is never a leaf
    loose = np.nonzero(~big)[0]
    order = np.nonzero(big)[0]
    order = order[np.argsort(groups[order], kind='stable')]
    _, starts = np.unique(groups[order], return_index=True)
    bounds = np.append(starts, len(order))

    left, right, depth = [], [], []
    # Current level: segments [s, e) of `order`, each an inner node (size >= 2) with its id.
    seg_s, seg_e = bounds[:-1], bounds[1:]
    roots = list(N + np.arange(len(seg_s)))
    n_nodes, level = len(seg_s), 0
    while len(seg_s):
        axis = _principal_axes(points, weight, order, seg_s, seg_e)
        seg_of = np.repeat(np.arange(len(seg_s)), seg_e - seg_s)
        idx = _ranges(seg_s, seg_e)
        tri = order[idx]
        proj = np.einsum('ij,ij->i', points[tri], axis[seg_of])
        order[idx] = tri[np.lexsort((proj, seg_of))]
        mid = seg_s + (seg_e - seg_s + 1) // 2
        child_ranges = [(seg_s, mid), (mid, seg_e)]
        next_s, next_e, child_elem = [], [], []
        for s, e in child_ranges:
            leaf = e - s == 1
            elem = np.empty(len(s), np.int64)
            elem[leaf] = order[s[leaf]]
            k = int((~leaf).sum())
            elem[~leaf] = N + n_nodes + np.arange(k)
            n_nodes += k
            next_s.append(s[~leaf])
            next_e.append(e[~leaf])
            child_elem.append(elem)
        left.append(child_elem[0])
        right.append(child_elem[1])
        depth.append(np.full(len(seg_s), level))
        # Node ids were handed out left children first, then right ones: keep that order.
        seg_s, seg_e = np.concatenate(next_s), np.concatenate(next_e)
        level += 1
    cat = lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt)
    tree = Tree(n_triangles=N, left=cat(left, np.int64), right=cat(right, np.int64),
                depth=cat(depth, np.int64), roots=np.array(roots, np.int64), loose=loose,
                **_leaf_statistics(vertices, centroid, normal, area, n_nodes))
    if shading_normals is not None:     # a leaf's cone about its face normal holds its shading normal
        cos = np.clip(np.einsum('ij,ij->i', normal, shading_normals), -1.0, 1.0)
        tree.cone[:N] = np.arccos(cos)
    combine(tree)
    return tree


def _ranges(starts, ends):
    """Concatenation of arange(s, e) for every pair, vectorised."""
    lengths = ends - starts
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return np.arange(lengths.sum()) + offsets


def _principal_axes(points, weight, order, seg_s, seg_e):
    """Principal eigenvector of the weighted covariance of the 6-D points of each segment."""
    by_start = np.argsort(seg_s)
    if np.any(by_start != np.arange(len(seg_s))):      # reduceat needs increasing segments
        axes = np.empty((len(seg_s), points.shape[1]))
        axes[by_start] = _principal_axes(points, weight, order, seg_s[by_start], seg_e[by_start])
        return axes
    p = points[order]
    w = weight[order]
    idx = np.stack([seg_s, seg_e], axis=1).ravel()
    pad = lambda a: np.concatenate([a, np.zeros((1,) + a.shape[1:])])
    seg_sum = lambda a: np.add.reduceat(pad(a), idx, axis=0)[::2]
    W = seg_sum(w)
    mean = seg_sum(w[:, None] * p) / W[:, None]
    seg_of = np.repeat(np.arange(len(seg_s)), seg_e - seg_s)
    q = np.zeros_like(p)
    members = _ranges(seg_s, seg_e)
    q[members] = p[members] - mean[seg_of]
    cov = seg_sum(w[:, None, None] * q[:, :, None] * q[:, None, :]) / W[:, None, None]
    return np.linalg.eigh(cov)[1][:, :, -1]


def _leaf_statistics(vertices, centroid, normal, area, n_nodes):
    """Per-element arrays with the triangles' own statistics in the first N rows."""
    N = len(vertices)
    E = N + n_nodes
    def rows(leaf_values, fill=0.0):
        out = np.full((E,) + leaf_values.shape[1:], fill, dtype=leaf_values.dtype)
        out[:N] = leaf_values
        return out
    d = vertices - centroid[:, None, :]
    tri_cov = np.einsum('nki,nkj->nij', d, d) / 12.0      # covariance of a uniform triangle
    return dict(area=rows(area), centre=rows(centroid), area_vector=rows(normal * area[:, None]),
                normal=rows(normal), cone=rows(np.zeros(N)), box_lo=rows(vertices.min(axis=1)),
                box_hi=rows(vertices.max(axis=1)), covariance=rows(tri_cov),
                representative=rows(np.arange(N)))


def merge_cones(axis, child_axes, child_angles):
    """Half-angle of a cone about `axis` (K, 3) that holds the child cones (K, C, 3), (K, C)."""
    cos = np.clip(np.einsum('kj,kcj->kc', axis, child_axes), -1.0, 1.0)
    return np.minimum(np.max(np.arccos(cos) + child_angles, axis=1), np.pi)


def combine(tree):
    """Fill the inner nodes' statistics from their children, level by level from the bottom."""
    for e, ch in tree.levels():
        A = tree.area[ch]
        tree.area[e] = A.sum(axis=1)
        tree.centre[e] = np.einsum('kc,kcj->kj', A, tree.centre[ch]) / tree.area[e][:, None]
        tree.area_vector[e] = tree.area_vector[ch].sum(axis=1)
        length = np.linalg.norm(tree.area_vector[e], axis=1)
        tree.normal[e] = np.where(length[:, None] > 1e-12 * tree.area[e][:, None],
                                  tree.area_vector[e] / np.maximum(length, 1e-300)[:, None],
                                  tree.normal[ch[:, 0]])
        tree.cone[e] = merge_cones(tree.normal[e], tree.normal[ch], tree.cone[ch])
        tree.box_lo[e] = tree.box_lo[ch].min(axis=1)
        tree.box_hi[e] = tree.box_hi[ch].max(axis=1)
        off = tree.centre[ch] - tree.centre[e][:, None, :]
        tree.covariance[e] = np.einsum('kc,kcij->kij', A, tree.covariance[ch]
                                       + off[..., :, None] * off[..., None, :]) / tree.area[e][:, None, None]
        rep = tree.representative[ch]
        dist = np.linalg.norm(tree.centre[rep] - tree.centre[e][:, None, :], axis=2)
        tree.representative[e] = rep[np.arange(len(e)), np.argmin(dist, axis=1)]


def node_radiance_range(tree, radiance):
    """Smallest and largest per-triangle values (N, ...) over each element's members: two
    (E, ...) arrays whose first N rows are the triangles' own values."""
    E = len(tree.area)
    lo, hi = (np.zeros((E,) + radiance.shape[1:]) for _ in range(2))
    lo[:tree.n_triangles] = hi[:tree.n_triangles] = radiance
    for e, ch in tree.levels():
        lo[e] = lo[ch].min(axis=1)
        hi[e] = hi[ch].max(axis=1)
    return lo, hi


def node_radiant_vectors(tree, radiance):
    """(E, 2, 3, 3): per element and side (front, back), the sum over its triangles of L A n per
    colour channel (rows), L the triangle's diffuse radiance on that side (radiance: (N, 2, 3)),
    A its area and n its face normal on that side (the back's is -n). Its dot product with the
    unit direction from the element toward a receiver, over the distance squared, is the diffuse
    light per steradian the receiver gets from it to first order: each member weighted by its
    projected area, where the mean radiance times the projected solid angle weights them by
    area (a box's bright top seen from above counted as dim as its sides)."""
    N, E = tree.n_triangles, len(tree.area)
    sides = np.array([1.0, -1.0])[None, :, None, None]
    out = np.zeros((E, 2, 3, 3))
    out[:N] = radiance[:, :, :, None] * tree.area_vector[:N, None, None, :] * sides
    for e, ch in tree.levels():
        out[e] = out[ch].sum(axis=1)
    return out


@dataclass
class NodeLobes:
    """Per element and lobe slot (E, S, ...): the reflected-radiance lobes of the members merged
    into one SG (mean radiance over the element's area), and the ranges that bound the members.

    A member without a lobe in a slot counts as amplitude 0 (so amplitude_lo is 0 there)."""
    axis: np.ndarray          # (E, S, 3) unit, away from the reflector
    sharpness: np.ndarray     # (E, S)
    amplitude: np.ndarray     # (E, S, 3) radiance at the peak of the merged lobe
    amplitude_lo: np.ndarray  # (E, S, 3) smallest member peak radiance
    amplitude_hi: np.ndarray  # (E, S, 3) largest member peak radiance
    sharpness_lo: np.ndarray  # (E, S) over members with a lobe (inf where none)
    sharpness_hi: np.ndarray  # (E, S)
    stretch: np.ndarray       # (E, S) the members' energy-weighted mean stretch s (``sg.WarpStretch``)
    stretch_lo: np.ndarray    # (E, S) smallest member stretch s (1 where none)
    stretch_hi: np.ndarray    # (E, S) largest member stretch s (0 where none)
    cone: np.ndarray          # (E, S) half-angle of a cone about `axis` holding every member axis


def sphere_integral(lam):
    """Integral of a unit SG over the sphere, 2 pi (1 - exp(-2 lam)) / lam (numpy)."""
    lam = np.maximum(lam, 1e-8)
    return 2 * np.pi * -np.expm1(-2 * lam) / lam


def mean_cosine(lam):
    """Mean cosine to the axis of the normalised SG (von Mises-Fisher) of sharpness lam: coth - 1/lam."""
    lam = np.maximum(lam, 1e-6)
    small = lam < 1e-2
    big = lam > 20
    mid = np.clip(lam, 1e-2, 20)
    return np.where(small, lam / 3, np.where(big, 1 - 1 / lam, 1 / np.tanh(mid) - 1 / mid))


def sharpness_from_mean_cosine(r):
    """Inverse of `mean_cosine` (Banerjee et al.'s approximation r (3 - r^2) / (1 - r^2))."""
    r = np.clip(r, 1e-6, 1 - 1e-9)
    return r * (3 - r * r) / (1 - r * r)


def node_lobes(tree, amplitude, axis, sharpness, stretch, iso):
    """Merge per-triangle lobes (N, S, 3), (N, S, 3), (N, S) into every element.

    The merged lobe keeps the members' total energy (area x amplitude x sphere integral, per
    channel); its axis and sharpness come from the energy-weighted mean resultant vector of
    the members' normalised lobes, so that a node whose members point apart gets a broader lobe.
    The ranges hold the members' lobes as the leaves evaluate them: stretched by stretch (N, S)
    (``sg.WarpStretch``; bounded with the sharpness and stretch ranges, ``sg.stretched_sg_max`` /
    ``_min`` and ``sg.stretched_sg_range``), and isotropic with the amplitude times
    iso (N, S)."""
    N, E, S = tree.n_triangles, len(tree.area), amplitude.shape[1]
    present = amplitude.max(axis=2) > 0
    energy = np.zeros((E, S, 3))
    energy[:N] = amplitude * (tree.area[:N, None] * sphere_integral(sharpness))[:, :, None]
    weight = energy.mean(axis=2)
    resultant = np.zeros((E, S, 3))
    resultant[:N] = np.where(present[:, :, None], axis * (weight[:N] * mean_cosine(sharpness))[:, :, None], 0.0)
    out = NodeLobes(axis=np.zeros((E, S, 3)), sharpness=np.zeros((E, S)), amplitude=np.zeros((E, S, 3)),
                    amplitude_lo=np.zeros((E, S, 3)), amplitude_hi=np.zeros((E, S, 3)),
                    sharpness_lo=np.full((E, S), np.inf), sharpness_hi=np.zeros((E, S)),
                    stretch=np.ones((E, S)), stretch_lo=np.ones((E, S)), stretch_hi=np.zeros((E, S)),
                    cone=np.zeros((E, S)))
    out.axis[:N] = axis
    out.sharpness[:N] = np.where(present, sharpness, 0.0)
    out.amplitude[:N] = np.where(present[:, :, None], amplitude, 0.0)
    out.amplitude_lo[:N] = out.amplitude[:N] * np.minimum(1.0, iso)[:, :, None]
    out.amplitude_hi[:N] = out.amplitude[:N] * np.maximum(1.0, iso)[:, :, None]
    out.sharpness_lo[:N] = np.where(present, sharpness, np.inf)
    out.sharpness_hi[:N] = np.where(present, sharpness, 0.0)
    out.stretch[:N] = out.stretch_lo[:N] = np.where(present, stretch, 1.0)
    out.stretch_hi[:N] = np.where(present, stretch, 0.0)
    stretch_sum = np.zeros((E, S))
    stretch_sum[:N] = weight[:N] * out.stretch[:N]
    for e, ch in tree.levels():
        energy[e] = energy[ch].sum(axis=1)
        weight[e] = weight[ch].sum(axis=1)
        resultant[e] = resultant[ch].sum(axis=1)
        out.amplitude_lo[e] = out.amplitude_lo[ch].min(axis=1)
        out.amplitude_hi[e] = out.amplitude_hi[ch].max(axis=1)
        out.sharpness_lo[e] = out.sharpness_lo[ch].min(axis=1)
        out.sharpness_hi[e] = out.sharpness_hi[ch].max(axis=1)
        out.stretch_lo[e] = out.stretch_lo[ch].min(axis=1)
        out.stretch_hi[e] = out.stretch_hi[ch].max(axis=1)
        stretch_sum[e] = stretch_sum[ch].sum(axis=1)
        out.stretch[e] = np.where(weight[e] > 0, stretch_sum[e] / np.maximum(weight[e], 1e-300), 1.0)
        length = np.linalg.norm(resultant[e], axis=2)
        ax = resultant[e] / np.maximum(length, 1e-300)[:, :, None]
        out.axis[e] = ax
        # children without a lobe in a slot do not widen its cone
        child_cone = np.where(weight[ch] > 0, out.cone[ch], -np.inf)
        cone = np.zeros((len(e), S))
        for s in range(S):
            cone[:, s] = merge_cones(ax[:, s], out.axis[ch][:, :, s], child_cone[:, :, s])
        out.cone[e] = np.where(weight[e] > 0, np.maximum(cone, 0.0), 0.0)
        lam = sharpness_from_mean_cosine(length / np.maximum(weight[e], 1e-300))
        lam = np.minimum(lam, out.sharpness_hi[e])
        out.sharpness[e] = np.where(weight[e] > 0, lam, 0.0)
        out.amplitude[e] = np.where(weight[e][:, :, None] > 0, energy[e] / (tree.area[e][:, None, None]
                                    * sphere_integral(np.maximum(lam, 1e-8))[:, :, None]), 0.0)
    return out
