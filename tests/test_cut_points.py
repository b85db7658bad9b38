"""Cuts shared between pixels (``cut_spacing``): the grid, the leaf order, the merge of three cuts
(checked against a numpy merge of the recorded cuts), and the image against brute force."""
import numpy as np
import pytest
import drjit as dr
import mitsuba as mi

from conftest import render, relative_l1, energy_ratio
from mitsuba_sgreflect import cut, cut_points, indirect_pass, tree as reflector_tree
from mitsuba_sgreflect.device_arrays import to_device
from test_tree import _ball_scene, _soup


def test_grid_corners_hold_the_pixel():
    """Each pixel lies in the triangle of its three corners (barycentric weights in [0, 1])."""
    for w, h, spacing in ((17, 9, 4), (8, 8, 8), (5, 13, 3)):
        grid = cut_points.Grid.over(w, h, spacing)
        assert grid.xs[0] == 0 and grid.xs[-1] == w - 1 and np.all(np.diff(grid.xs) <= spacing)
        y, x = (a.ravel() for a in np.mgrid[0:h, 0:w])
        gx, gy = grid.points()
        c = grid.corners(x, y)
        P = np.stack([gx[c], gy[c]], axis=2).astype(float)      # (n, 3 corners, 2)
        T = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=2)
        b12 = np.linalg.solve(T, (np.stack([x, y], 1) - P[:, 0])[..., None])[..., 0]
        bary = np.concatenate([1 - b12.sum(1, keepdims=True), b12], axis=1)
        assert np.all(bary > -1e-9) and np.all(bary < 1 + 1e-9)
        assert grid.is_point(w, h).sum() == grid.size


def _random_cut(tree, rng):
    """A random cut of the forest (every leaf under exactly one element), as element ids."""
    N, out, stack = tree.n_triangles, [], list(tree.roots)
    while stack:
        e = stack.pop()
        if e >= N and rng.random() < 0.8:
            stack += [tree.left[e - N], tree.right[e - N]]
        else:
            out.append(e)
    return np.array(out)


def test_leaf_spans_number_each_nodes_members_contiguously():
    rng = np.random.default_rng(5)
    V, groups = _soup(rng, [20, 250, 400])
    tree = reflector_tree.build(V, groups, threshold=200, normal_scale=0.5)
    first, last = tree.leaf_spans()
    N = tree.n_triangles
    in_trees = np.setdiff1d(np.arange(N), tree.loose)
    assert np.array_equal(np.sort(first[in_trees]), np.arange(len(in_trees)))   # a numbering of the leaves
    for e in list(tree.roots) + list(N + rng.choice(tree.n_nodes, 50)):
        m = tree.members(e)
        assert last[e] - first[e] + 1 == len(m)
        assert np.array_equal(np.sort(first[m]), np.arange(first[e], last[e] + 1))
    # a cut sorted by first leaf is a partition of all positions
    for _ in range(5):
        c = _random_cut(tree, rng)
        ids = cut_points.sort_by_leaf(np.append(c, [0, 0])[None, :], np.array([len(c)]), first)[0, :len(c)]
        assert first[ids[0]] == 0 and last[ids[-1]] == len(in_trees) - 1
        assert np.array_equal(first[ids[1:]], last[ids[:-1]] + 1)


def test_merge_is_the_finest_common_refinement():
    """Record the cuts of 12x12 pixel centres; merge each pixel's with two others' on the device and
    compare with a numpy merge (per leaf position the smallest element holding it): the number of
    elements matches, and a cut merged with itself gives the pixel's own light exactly."""
    sc = _ball_scene(12)
    integ = mi.load_dict({"type": "sgreflect", "direct": False})
    integ.prepare(sc)
    data, n = integ.data, 144
    y, x = (a.ravel() for a in np.mgrid[0:12, 0:12])
    ray, _ = indirect_pass._rays(sc.sensors()[0], x + 0.5, y + 0.5, (12, 12))
    record = cut.CutRecord.empty(n, cut.record_capacity(1000, data.n_roots))
    own, _, _, valid, own_size = integ._shade_indirect(sc, ray, cuts=record)
    dr.eval(own, own_size)
    ids, size, _ = record.selected()
    valid = np.asarray(valid.numpy())
    assert np.array_equal(size[valid], np.asarray(own_size.numpy(), np.int64)[valid])
    ids = cut_points.sort_by_leaf(ids, size, data.leaf_first)
    first, last = data.leaf_first, np.asarray(data.buffers["elem_last_leaf"].numpy(), np.int64)

    def shade(rows):
        shared = cut.SharedCuts(to_device(mi.UInt32, ids, np.uint32), to_device(mi.UInt32, size, np.uint32), ids.shape[1],
                                [to_device(mi.UInt32, r, np.uint32) for r in rows])
        L, _, _, _, count = integ._shade_indirect(sc, ray, cuts=shared)
        return np.asarray(L.numpy()).reshape(3, -1).T, np.asarray(count.numpy())

    me = np.arange(n)
    L_self, _ = shade([me, me, me])
    assert np.allclose(L_self[valid], np.asarray(own.numpy()).reshape(3, -1).T[valid], rtol=1e-5, atol=1e-9)

    rng = np.random.default_rng(2)
    cut_rows = np.nonzero(size > 0)[0]
    others = [rng.choice(cut_rows, n), rng.choice(cut_rows, n)]
    L_mix, count = shade([me] + others)
    n_loose = data.stats["loose_triangles"]
    positions = last[data.buffers["roots"].numpy()].max() + 1
    for k in np.nonzero(valid & (size > 0))[0]:
        finest = np.full(positions, -1)
        for row in (k, others[0][k], others[1][k]):
            for e in ids[row, :size[row]]:
                span = slice(first[e], last[e] + 1)
                better = (finest[span] < 0) | (last[e] - first[e] < last[finest[span]] - first[finest[span]])
                finest[span] = np.where(better, e, finest[span])
        assert count[k] == n_loose + len(np.unique(finest)), k
    assert np.isfinite(L_mix).all() and (L_mix >= 0).all()


@pytest.mark.parametrize("max_cut", [8, 40])
def test_a_cut_the_budget_binds_covers_every_leaf_once_within_the_budget(max_cut):
    """At cut_error 0.0005 the budget binds and the traversal ends above its first level: the cut
    recovered from the record (what every level holds, filtered to the level it ended at) still
    holds every leaf position exactly once, has the size the traversal counted, and fits max_cut."""
    sc = _ball_scene(8)
    integ = mi.load_dict({"type": "sgreflect", "direct": False, "cut_error": 0.0005, "max_cut": max_cut})
    integ.prepare(sc)
    data, n = integ.data, 64
    y, x = (a.ravel() for a in np.mgrid[0:8, 0:8])
    ray, _ = indirect_pass._rays(sc.sensors()[0], x + 0.5, y + 0.5, (8, 8))
    record = cut.CutRecord.empty(n, cut.record_capacity(max_cut, data.n_roots))
    _, _, _, valid, own_size = integ._shade_indirect(sc, ray, cuts=record)
    ids, size, _ = record.selected()
    valid = np.asarray(valid.numpy()) & (size > 0)
    assert valid.sum() > n // 4 and (record.level.numpy()[valid] > 0).mean() > 0.5
    assert np.array_equal(size[valid], np.asarray(own_size.numpy(), np.int64)[valid] - data.stats["loose_triangles"])
    assert size.max() <= max_cut
    first, last = data.leaf_first, np.asarray(data.buffers["elem_last_leaf"].numpy(), np.int64)
    positions = last[data.buffers["roots"].numpy()].max() + 1
    for k in np.nonzero(valid)[0]:
        c = ids[k, :size[k]]
        hits = np.zeros(positions, int)
        for e in c:
            hits[first[e]:last[e] + 1] += 1
        assert (hits == 1).all(), k


@pytest.fixture(scope="module")
def ball():
    sc = _ball_scene(32)
    base = {"type": "sgreflect", "direct": False}
    return sc, base, render(sc, {**base, "tree_threshold": 10 ** 9}, 1)


@pytest.mark.parametrize("spacing", [4, 8])
def test_shared_cuts_agree_with_brute_force(ball, spacing):
    """Cuts every 4 or 8 pixels, merged between: within 2 x cut_error of brute force (rel L1)
    and no further from it than per-pixel cuts allow (1.5 x their error + 0.2 %)."""
    sc, base, brute = ball
    own = render(sc, base, 1)
    shared = render(sc, {**base, "cut_spacing": spacing}, 1)
    l1_own, l1 = relative_l1(own, brute), relative_l1(shared, brute)
    print(f"cut_spacing {spacing}: rel L1 vs brute {l1:.4f} (per pixel {l1_own:.4f}), "
          f"energy {energy_ratio(shared, brute):.4f}")
    assert np.isfinite(shared).all() and (shared >= 0).all()
    assert l1 < 2 * 0.01 and l1 < 1.5 * l1_own + 0.002
    assert abs(energy_ratio(shared, brute) - 1) < 0.02


def test_cut_spacing_is_checked():
    with pytest.raises(Exception, match="cut_spacing"):
        mi.load_dict({"type": "sgreflect", "cut_spacing": 0})
