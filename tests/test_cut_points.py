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


def test_receivers_whose_grid_triangle_fails_merge_the_nearest_cut_points_of_their_surface():
    """``sharing_points`` with `beyond`: a receiver whose grid triangle holds a cut point on
    another surface, or one without a cut, merges the three nearest cut points that lie on its
    surface and have cuts, among those at most one cell beyond its own cell's corners (checked by
    brute force over every cut point); one whose triangle holds keeps it, and without `beyond`
    the others get none."""
    rng = np.random.default_rng(3)
    grid = cut_points.Grid.over(23, 17, 4)
    gx, gy = grid.points()
    P, n = grid.size, 800
    point_sid = (rng.random(P) < 0.3).astype(np.uint32)          # shape 1 holes in the floor, shape 0
    has_cut = rng.random(P) < 0.9
    up = lambda k: np.tile([0.0, 0.0, 1.0], (k, 1))
    point_p = np.stack([gx, gy, np.zeros(P)], axis=1).astype(float)
    x, y = rng.uniform(0, 22, n), rng.uniform(0, 16, n)
    receiver = (np.zeros(n, np.uint32), up(n), np.stack([x, y, np.zeros(n)], axis=1))
    args = (grid, x, y, *receiver, point_sid, up(P), point_p, has_cut, 0.9)
    corners, ok = cut_points.sharing_points(*args, beyond=True)
    in_triangle, ok_triangle = cut_points.sharing_points(*args)
    good = (point_sid == 0) & has_cut
    cell_x = np.clip(np.searchsorted(grid.xs, x, 'right') - 1, 0, len(grid.xs) - 2)
    cell_y = np.clip(np.searchsorted(grid.ys, y, 'right') - 1, 0, len(grid.ys) - 2)
    ix, iy = np.searchsorted(grid.xs, gx), np.searchsorted(grid.ys, gy)
    assert 0.1 < ok_triangle.mean() < 0.5 and ok.mean() > 0.95
    for k in range(n):
        if ok_triangle[k]:
            assert ok[k] and np.array_equal(corners[k], in_triangle[k]) and good[corners[k]].all()
            continue
        near = (good & (ix >= cell_x[k] - 1) & (ix <= cell_x[k] + 2) & (iy >= cell_y[k] - 1)
                & (iy <= cell_y[k] + 2))
        dist = np.where(near, (gx - x[k]) ** 2 + (gy - y[k]) ** 2, np.inf)
        assert ok[k] == (near.sum() >= 3)
        if ok[k]:
            assert np.allclose(np.sort(dist[corners[k]]), np.sort(dist)[:3]) and len(set(corners[k])) == 3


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


def test_merge_is_the_finest_common_refinement(monkeypatch):
    """Record the cuts of 12x12 pixel centres; merge each pixel's with two others' on the device and
    compare with a numpy merge (per leaf position the smallest element holding it): with the
    refinement of too coarse merges off, the number of elements matches; with it on, a merge
    evaluates at least as many; and a cut merged with itself gives the pixel's own light exactly."""
    sc = _ball_scene(12)
    integ = mi.load_dict({"type": "sgreflect", "direct": False})
    integ.prepare(sc)
    data, n = integ.data, 144
    y, x = (a.ravel() for a in np.mgrid[0:12, 0:12])
    ray, _ = indirect_pass._rays(sc.sensors()[0], x + 0.5, y + 0.5, (12, 12))
    record = cut.CutRecord.empty(n, cut.record_capacity(1000, data.n_roots))
    own, _, _, valid, own_size = integ._shade_indirect(sc, ray, cuts=record)
    dr.eval(own, own_size)
    ids, size, levels, scales, _ = record.selected()
    valid = np.asarray(valid.numpy())
    assert np.array_equal(size[valid], np.asarray(own_size.numpy(), np.int64)[valid])
    ids = cut_points.sort_by_leaf(ids, size, data.leaf_first)
    first, last = data.leaf_first, np.asarray(data.buffers["elem_last_leaf"].numpy(), np.int64)

    def shade(rows):
        shared = cut.SharedCuts(to_device(mi.UInt32, ids, np.uint32), to_device(mi.UInt32, size, np.uint32),
                                to_device(mi.UInt32, levels, np.uint32), to_device(mi.Float, scales), ids.shape[1],
                                [to_device(mi.UInt32, r, np.uint32) for r in rows])
        L, _, _, _, count = integ._shade_indirect(sc, ray, cuts=shared)
        return np.asarray(L.numpy()).reshape(3, -1).T, np.asarray(count.numpy())

    me = np.arange(n)
    L_self, _ = shade([me, me, me])
    assert np.allclose(L_self[valid], np.asarray(own.numpy()).reshape(3, -1).T[valid], rtol=1e-5, atol=1e-9)

    rng = np.random.default_rng(2)
    cut_rows = np.nonzero(size > 0)[0]
    others = [rng.choice(cut_rows, n), rng.choice(cut_rows, n)]
    L_refined, count_refined = shade([me] + others)
    monkeypatch.setattr(cut, "MERGE_SLACK", float("inf"))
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
    assert np.all(count_refined >= count) and np.isfinite(L_refined).all() and (L_refined >= 0).all()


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
    ids, size, *_ = record.selected()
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
    """The ball scene at 32 x 32, and its one-bounce light by brute force and with a cut per pixel."""
    sc = _ball_scene(32)
    base = {"type": "sgreflect", "direct": False}
    return sc, base, render(sc, {**base, "tree_threshold": 10 ** 9}, 1), render(sc, {**base, "cut_spacing": 1}, 1)


@pytest.mark.parametrize("spacing", [4, 8])
def test_shared_cuts_agree_with_brute_force(ball, spacing):
    """Cuts every 4 or 8 pixels, merged between (and refined where too coarse): within 2 x
    cut_error of brute force (rel L1) and no further from it than per-pixel cuts allow (1.5 x
    their error + 0.2 %). Unrefined, at 8 on this 32 x 32 image the merge missed part of what the
    pixels between need (rel L1 0.0112 against 0.0061 refined; at 4 0.0059 against 0.0046)."""
    sc, base, brute, own = ball
    shared = render(sc, {**base, "cut_spacing": spacing}, 1)
    l1_own, l1 = relative_l1(own, brute), relative_l1(shared, brute)
    print(f"cut_spacing {spacing}: rel L1 vs brute {l1:.4f} (per pixel {l1_own:.4f}), "
          f"energy {energy_ratio(shared, brute):.4f}")
    assert np.isfinite(shared).all() and (shared >= 0).all()
    assert l1 < 2 * 0.01 and l1 < 1.5 * l1_own + 0.002
    assert abs(energy_ratio(shared, brute) - 1) < 0.02


def test_merged_cuts_refine_where_they_are_too_coarse(monkeypatch):
    """A Beckmann 0.15 floor under a diffuse panel standing on it, 24 x 24: the panel's mirror
    image moves several pixels between cut points, so the corners' cuts refine the panel where
    their lobes fall and not where the pixel's does. Refined where their nodes' bounds exceed
    MERGE_SLACK thresholds, the merged cuts are within 1 % of brute force (measured 0.0099);
    unrefined they were 0.0388 from it, 4 x further than refined. The pixels where the light is
    sharp (``indirect_pass.sharp_light_pixels``) are not supersampled here: which they are
    follows from each render's own light at the centres, and 26 of 576 differed between the cut
    and brute force."""
    from conftest import plane_and_panel, diffuse, rough_conductor
    monkeypatch.setattr(indirect_pass, "SHARP_LIGHT", 1e30)
    sc = mi.load_dict(plane_and_panel(diffuse([0.7, 0.7, 0.7]), res=24, floor=rough_conductor(0.15)))
    base = {"type": "sgreflect", "direct": False}
    brute = render(sc, {**base, "cut_error": 0.0}, 1)
    shared = render(sc, base, 1)
    monkeypatch.setattr(cut, "MERGE_SLACK", float("inf"))
    unrefined = render(sc, base, 1)
    l1, l1_plain = relative_l1(shared, brute), relative_l1(unrefined, brute)
    print(f"merged cuts vs brute force: rel L1 {l1:.4f} refined, {l1_plain:.4f} unrefined")
    assert np.isfinite(shared).all() and (shared >= 0).all()
    assert l1 < 0.01 and l1_plain > 2 * l1


def test_cut_spacing_is_checked():
    with pytest.raises(Exception, match="cut_spacing"):
        mi.load_dict({"type": "sgreflect", "cut_spacing": 0})


def test_edge_sub_samples_share_cuts_and_agree_with_brute_force(monkeypatch):
    """The shaded sub-samples of an edge pixel merge the cuts of three cut points of their surface,
    their grid triangle's or the nearest, else share the cuts of three of them
    (``SharedCutPass.shade_lone``): on the Cornell box at 24 x 24 (nearly every pixel an edge
    pixel, the side walls seen at grazing angles), its edge pixels are as close to brute force
    as with a cut selected at every sub-sample (1.2 x its rel L1 + 0.2 %)."""
    from pathlib import Path
    from mitsuba_sgreflect import compare
    scene = compare.load_scene(Path(__file__).resolve().parent.parent / "scenes" / "cornell_glossy.xml",
                               {"resx": 24, "resy": 24})
    base = {"type": "sgreflect", "direct": False, "max_triangles": 3000}
    brute = render(scene, {**base, "tree_threshold": 10 ** 9}, 1)
    merged = []
    merge = indirect_pass.SharedCutPass._merge

    def counted(*args):
        merged.append(len(args[3]))
        return merge(*args)
    monkeypatch.setattr(indirect_pass.SharedCutPass, "_merge", staticmethod(counted))
    shared = render(scene, base, 1)
    edge_merges = sum(merged[1:])                   # the first merge is the pixel centres'
    monkeypatch.setattr(indirect_pass.SharedCutPass, "shade_lone",
                        lambda self, shade_fn, sensor, px, py, size, *rest: indirect_pass._shade(shade_fn, sensor, px,
                                                                                                 py, size))
    own = render(scene, base, 1)
    integ = mi.load_dict(base)
    integ.prepare(scene)
    sid, normal, _ = indirect_pass._surfaces(lambda ray: integ._surface(scene, ray), scene.sensors()[0],
                                             *(a.ravel() + 0.5 for a in np.mgrid[0:24, 0:24][::-1]), (24, 24))
    edge = indirect_pass.edge_pixels(sid.reshape(24, 24), normal.reshape(24, 24, 3))
    l1, l1_own = relative_l1(shared[edge], brute[edge]), relative_l1(own[edge], brute[edge])
    print(f"{edge.sum()} edge pixels, {edge_merges} sub-samples merged shared cuts: rel L1 vs brute {l1:.4f} "
          f"(a cut at every shaded sub-sample {l1_own:.4f})")
    assert edge_merges > 100
    assert np.isfinite(shared).all() and (shared >= 0).all()
    assert l1 < 1.2 * l1_own + 0.002


def test_lone_receivers_merge_the_cuts_of_their_own_groups_representatives(monkeypatch):
    """``_shade_groups``'s bookkeeping: a group of more than three selects cuts at its first, middle
    and last receivers, its others merge exactly those three where all three lie on their own
    piece of surface, and the rest (small groups, a representative on another surface) select
    their own."""
    monkeypatch.setattr(indirect_pass.SharedCutPass, "_select", lambda self, fn, sensor, px, py, size, texture=None: (
        np.zeros((len(px), 3)), indirect_pass.SelectedCuts(np.arange(len(px), dtype=np.uint32)[:, None],
                                                           np.ones(len(px), np.int64), np.zeros(len(px), np.uint32),
                                                           np.ones(len(px)))))
    used = {}

    def merge(fn, sensor, px, py, size, cuts, rows, texture=None):
        used.update({int(x): sorted(int(v) for v in cuts.ids[r, 0]) for x, r in zip(px, rows)})
        return np.zeros((len(px), 3))
    monkeypatch.setattr(indirect_pass.SharedCutPass, "_merge", staticmethod(merge))
    own = []
    monkeypatch.setattr(indirect_pass, "_shade", lambda fn, sensor, px, py, size, cuts=None, texture=None: (
        own.extend(int(x) for x in px), np.zeros((len(px), 3)))[1])
    # receivers 0..11 on the plane z = 0: group 7 holds 0, 2, 4, 6, 8 (8 on a crease: its normal is
    # 45 degrees off), group 3 holds 1, 3, 5, 7, 9, 11, group 5 holds 10
    group = np.array([7, 3, 7, 3, 7, 3, 7, 3, 7, 3, 5, 3])
    m = len(group)
    px = np.arange(m, dtype=np.float64)
    n = np.tile([0.0, 0.0, 1.0], (m, 1))
    n[8] = [0.0, np.sqrt(0.5), np.sqrt(0.5)]
    p = np.stack([px * 0.01, np.zeros(m), np.zeros(m)], axis=1)
    indirect_pass.SharedCutPass(4, 8, np.zeros(1, np.int64))._shade_groups(
        None, None, px, px, (16, 16), group, np.zeros(m, np.uint32), n, p)
    # representatives in the order _select saw them: group 3's (1, 5, 11), then group 7's (0, 4, 8),
    # of which 8 lies across the crease from 2 and 6
    assert used == {3: [0, 1, 2], 7: [0, 1, 2], 9: [0, 1, 2]}
    assert sorted(own) == [2, 6, 10]

