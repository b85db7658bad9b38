"""The reflector tree and the per-receiver cuts: invariants, the error bound, and agreement with
brute force (every triangle evaluated exactly), which the path-tracer tests check in turn."""
from pathlib import Path

import numpy as np
import pytest
import drjit as dr
import mitsuba as mi

from conftest import T, diffuse, plane_and_panel, rough_conductor, render, relative_l1, energy_ratio, sensor
from mitsuba_sgreflect import compare, tree as reflector_tree, one_bounce, cut, indirect_pass


def _soup(rng, sizes):
    """Random small triangles in several groups (meshes), each a patch of a wavy surface."""
    tris, groups = [], []
    for g, n in enumerate(sizes):
        c = rng.uniform(-1, 1, (n, 3)) * [1, 0.2, 1] + [3 * g, 0, 0]
        tris.append(c[:, None, :] + 0.05 * rng.normal(size=(n, 3, 3)))
        groups.append(np.full(n, g))
    return np.concatenate(tris), np.concatenate(groups)


def test_tree_invariants():
    rng = np.random.default_rng(3)
    V, groups = _soup(rng, [50, 300, 1000])
    tree = reflector_tree.build(V, groups, threshold=200, normal_scale=0.5)
    N = len(V)
    # every triangle in exactly one leaf (or loose, for the mesh below the threshold)
    assert sorted(tree.loose) == list(np.nonzero(groups == 0)[0])
    leaves = np.concatenate([tree.members(r) for r in tree.roots] + [tree.loose])
    assert np.array_equal(np.sort(leaves), np.arange(N))
    # balanced: each tree's depth is ceil(log2 n)
    for r, n in zip(tree.roots, (300, 1000)):
        sub = [e - N for e in range(N, N + tree.n_nodes) if set(tree.members(e)) <= set(tree.members(r))]
        assert tree.depth[sub].max() - tree.depth[r - N] + 1 == int(np.ceil(np.log2(n)))
        assert len(sub) == n - 1
    # parent pointers lead back from every inner child
    parent = tree.parents()
    for n in range(tree.n_nodes):
        for c in (tree.left[n], tree.right[n]):
            if c >= N:
                assert parent[c - N] == N + n
    # node statistics equal those recomputed from the node's triangles
    e1, e2 = V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]
    cross = np.cross(e1, e2)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / (2 * area[:, None])
    cen = V.mean(axis=1)
    for e in N + rng.choice(tree.n_nodes, 40, replace=False):
        m = tree.members(e)
        A = area[m]
        c = (A[:, None] * cen[m]).sum(0) / A.sum()
        assert np.isclose(tree.area[e], A.sum())
        assert np.allclose(tree.centre[e], c)
        assert np.allclose(tree.area_vector[e], (A[:, None] * normal[m]).sum(0))
        assert np.allclose(tree.box_lo[e], V[m].min(axis=(0, 1))) and np.allclose(tree.box_hi[e], V[m].max(axis=(0, 1)))
        # covariance of the area: centroid spread plus each triangle's own (1/12 sum of (v - y)(v - y)^T)
        d = V[m] - cen[m][:, None, :]
        own = np.einsum('nki,nkj->nij', d, d) / 12.0
        off = cen[m] - c
        cov = np.einsum('n,nij->ij', A, own + off[:, :, None] * off[:, None, :]) / A.sum()
        assert np.allclose(tree.covariance[e], cov, atol=1e-12)
        cos = normal[m] @ tree.normal[e]
        assert np.all(np.arccos(np.clip(cos, -1, 1)) <= tree.cone[e] + 1e-9)
        assert tree.representative[e] in m
        # the visibility targets lie in the node, one in each grandchild
        targets = tree.visibility_members()[e - N]
        assert set(targets) <= set(m)
        kids = [tree.left[e - N], tree.right[e - N]]
        grand = [g for k in kids for g in ((k, k) if k < N else (tree.left[k - N], tree.right[k - N]))]
        assert all(t in tree.members(g) for t, g in zip(targets, grand))


def test_normal_cones_hold_the_shading_normals():
    """Given shading normals (up to 30 degrees off the faces), every node's cone holds its
    members' shading normals as well as their face normals (the cut bounds the reflectors'
    outgoing factor, taken with the shading normal, over it)."""
    rng = np.random.default_rng(4)
    V, groups = _soup(rng, [600])
    cross = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
    face = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    shading = face + 0.5 * rng.uniform(-1, 1, face.shape)
    shading /= np.linalg.norm(shading, axis=1, keepdims=True)
    tree = reflector_tree.build(V, groups, threshold=200, normal_scale=0.5, shading_normals=shading)
    plain = reflector_tree.build(V, groups, threshold=200, normal_scale=0.5)
    N = len(V)
    outside = 0
    for e in range(N, N + tree.n_nodes):
        m = tree.members(e)
        for normals in (face, shading):
            angle = np.arccos(np.clip(normals[m] @ tree.normal[e], -1, 1))
            assert np.all(angle <= tree.cone[e] + 1e-9)
        outside += np.any(np.arccos(np.clip(shading[m] @ plain.normal[e], -1, 1)) > plain.cone[e] + 1e-9)
    assert outside > 0.5 * tree.n_nodes      # the face-normal cones alone would not hold them


def test_node_radiance_ranges_and_lobes_aggregate_their_members():
    rng = np.random.default_rng(4)
    V, groups = _soup(rng, [400])
    tree = reflector_tree.build(V, groups, threshold=200, normal_scale=0.5)
    N, S = len(V), 2
    radiance = rng.uniform(0, 1, (N, 2, 3))
    lo, hi = reflector_tree.node_radiance_range(tree, radiance)
    axis = rng.normal(size=(N, S, 3)) * 0.1 + [0, 1, 0]
    axis /= np.linalg.norm(axis, axis=2, keepdims=True)
    sharp = rng.uniform(5, 500, (N, S))
    amp = rng.uniform(0, 2, (N, S, 3)) * (rng.uniform(size=(N, S, 1)) > 0.2)   # some members lack a lobe
    stretch, iso = rng.uniform(0.2, 1, (N, S)), rng.uniform(0.8, 1.2, (N, S))
    lobes = reflector_tree.node_lobes(tree, amp, axis, sharp, stretch, iso)
    for e in N + rng.choice(tree.n_nodes, 30, replace=False):
        m = tree.members(e)
        A = tree.area[m]
        assert np.allclose(lo[e], radiance[m].min(0)) and np.allclose(hi[e], radiance[m].max(0))
        for s in range(S):
            present = amp[m, s].max(axis=1) > 0
            energy = (A[:, None] * amp[m, s] * reflector_tree.sphere_integral(sharp[m, s])[:, None])[present].sum(0)
            merged = lobes.amplitude[e, s] * A.sum() * reflector_tree.sphere_integral(lobes.sharpness[e, s])
            assert np.allclose(merged, energy, rtol=1e-9)
            # the ranges hold the isotropic lobes' amplitudes (times iso) and the smallest stretch
            c = iso[m, s][:, None]
            assert np.allclose(lobes.amplitude_hi[e, s], (amp[m, s] * np.maximum(1, c)).max(0))
            assert np.allclose(lobes.amplitude_lo[e, s], (amp[m, s] * np.minimum(1, c)).min(0))
            assert np.isclose(lobes.sharpness_lo[e, s], sharp[m, s][present].min())
            assert np.isclose(lobes.sharpness_hi[e, s], sharp[m, s][present].max())
            assert np.isclose(lobes.stretch_lo[e, s], stretch[m, s][present].min())
            w = (A[:, None] * amp[m, s] * reflector_tree.sphere_integral(sharp[m, s])[:, None]).mean(1)
            assert np.isclose(lobes.stretch[e, s], (w * stretch[m, s]).sum() / w.sum())
            angle = np.arccos(np.clip(axis[m, s][present] @ lobes.axis[e, s], -1, 1))
            assert np.all(angle <= lobes.cone[e, s] + 1e-9)
            # members pointing apart make the merged lobe broader than the sharpest member
            assert lobes.sharpness[e, s] <= sharp[m, s][present].max() + 1e-9


BALL = {"type": "sphere", "center": [0.5, 0.35, 0.0], "radius": 0.35, "bsdf": rough_conductor(0.1, "ggx", "Ag")}


def _ball_scene(res):
    """A glossy tessellated sphere (a few thousand reflector triangles) beside a glossy panel."""
    s = plane_and_panel(rough_conductor(0.2, "ggx", "Au"), res=res)
    s["ball"] = BALL
    return mi.load_dict(s)


def _columns(a):
    a = np.array(a)
    return a.reshape(3, -1).T if a.ndim == 2 and a.shape[0] == 3 else a


class _NodesSeen:
    """The receivers at a scene's pixel centres (visibility off), the tree's inner nodes as they
    estimate and bound their light there (``cut.node_estimate``), and the exact sum of their
    triangles' light (``one_bounce.triangle_radiance``): channel means, one value per receiver.
    Each is evaluated for many elements at once, a lane per (element, receiver)."""

    def __init__(self, sc, res, **props):
        self.sc, self.res = sc, res
        integ = mi.load_dict({"type": "sgreflect", "direct": False, "receiver_visibility": "none", **props})
        integ.prepare(sc)
        self.data = data = integ.data
        self.N = data.stats["triangles"]
        self.left, self.right = np.array(data.buffers["node_left"]), np.array(data.buffers["node_right"])
        self.nodes = np.arange(self.N, self.N + data.stats["tree_nodes"])     # the inner nodes' element ids
        self.exact, = self._per_receiver(np.arange(self.N), lambda si, rec, on, t: [one_bounce.triangle_radiance(
            sc, si, data, rec, t, on, 3, "none")])

    def _per_receiver(self, elements, fn):
        """[(len(elements), receivers)] of each Color3f of fn(si, rec, active, element) -> list at
        every receiver, channel means."""
        y, x = (np.tile(a.ravel(), len(elements)) for a in np.mgrid[0:self.res, 0:self.res])
        ray, _ = indirect_pass._rays(self.sc.sensors()[0], x + 0.5, y + 0.5, (self.res, self.res))
        si = self.sc.ray_intersect(ray)
        rec, on = one_bounce.receiver(si, self.data.buffers, si.is_valid())
        values = fn(si, rec, on, mi.UInt32(np.repeat(elements, self.res ** 2).astype(np.uint32)))
        dr.eval(*values)
        return [_columns(v).mean(axis=1).reshape(len(elements), -1) for v in values]

    def members(self, e):
        out, stack = [], [e]
        while stack:
            q = stack.pop()
            if q < self.N:
                out.append(q)
            else:
                stack += [self.left[q - self.N], self.right[q - self.N]]
        return out

    def truths(self, nodes):
        """(len(nodes), receivers): the sum of the exact light of each node's triangles."""
        return np.stack([self.exact[self.members(e)].sum(axis=0) for e in nodes])

    def estimates(self, nodes):
        """(estimate, lower bound, upper bound), each (len(nodes), receivers), of inner nodes."""
        return self._per_receiver(nodes, lambda si, rec, on, e: cut.node_estimate(
            self.sc, si, self.data, rec, e, on, "none")[:3])


def test_error_bound_encloses_the_sum_over_the_node():
    """lo <= sum of the exact values of the node's triangles <= hi (bounds ignore visibility), and
    the bound is tight enough for the cut to stop: its width is at the median about the node's
    light. Measured over every node of at most 48 triangles at every receiver it lights: 1.06.
    Over the first 1500 such pairs in a random order of the nodes it was 2.08, and 4.59 when the
    stretched lobes were bounded over every azimuth and the solid angle by A / d_min^2, which made
    the cut about twice as long on the shipped scenes."""
    seen = _NodesSeen(_ball_scene(16), 16)
    assert seen.data.stats["tree_nodes"] > 1000
    nodes = np.array([e for e in seen.nodes if len(seen.members(e)) <= 48])
    truth = seen.truths(nodes)
    est, lo, hi = seen.estimates(nodes)
    assert np.all((lo <= est + 1e-7) & (est <= hi + 1e-7))
    lit = truth > 1e-6
    checked = int(lit.sum())
    inside = int((lit & (lo <= truth * 1.01) & (truth <= hi * 1.01)).sum())
    width = (hi - lo)[lit] / truth[lit]
    print(f"{len(nodes)} nodes, {checked} lit (node, receiver) pairs: {inside / checked:.4f} inside the bound, "
          f"median width {np.median(width):.2f}")
    assert checked > 1500
    assert inside / checked > 0.99
    assert np.median(width) < 2.0


@pytest.fixture(scope="module")
def ball():
    sc = _ball_scene(24)
    base = {"type": "sgreflect", "direct": False, "edge_spp": 1}
    brute = render(sc, {**base, "tree_threshold": 10 ** 9}, 1)
    return sc, base, brute


def test_tree_agrees_with_brute_force(ball):
    sc, base, brute = ball
    integ = mi.load_dict(base)
    img = render(sc, integ, 1)
    assert integ.data.stats["tree_roots"] >= 1 and integ.data.stats["loose_triangles"] < 10
    assert relative_l1(img, brute) < 3 * 0.01
    assert abs(energy_ratio(img, brute) - 1) < 0.03
    sizes = integ.cut_size_image(sc)
    assert sizes.max() <= 1000
    assert sizes[sizes > 0].mean() < 0.6 * integ.data.stats["triangles"]


def test_zero_cut_error_reproduces_brute_force():
    """cut_error 0 is brute force whatever max_cut and cut_spacing say (with the default max_cut
    it stopped at 1000 elements, deepest first: on a panel over a glossy floor 0.58 of the light).
    At 12 x 12: a cut of the whole tree per pixel is the suite's most expensive render."""
    sc = _ball_scene(12)
    base = {"type": "sgreflect", "direct": False, "edge_spp": 1}
    brute = render(sc, {**base, "tree_threshold": 10 ** 9}, 1)
    for knobs in ({"max_cut": 100000}, {"max_cut": 30, "cut_spacing": 4}):
        img = render(sc, {**base, "cut_error": 0.0, **knobs}, 1)
        assert relative_l1(img, brute) < 1e-4, knobs


def test_tighter_knobs_never_make_the_image_worse(ball):
    sc, base, brute = ball
    by_error = [relative_l1(render(sc, {**base, "cut_error": t}, 1), brute) for t in (0.2, 0.05, 0.01, 0.002)]
    by_size = [relative_l1(render(sc, {**base, "max_cut": n}, 1), brute) for n in (30, 150, 1000)]
    for errors in (by_error, by_size):
        assert all(b <= a * 1.05 + 1e-4 for a, b in zip(errors, errors[1:])), errors
    assert by_error[-1] < 0.5 * by_error[0]
    assert by_size[-1] < 0.5 * by_size[0]


def test_receivers_that_see_none_of_a_tree_stop_early(monkeypatch):
    """A black card stands between the ball and the floor's left part. A receiver that has found
    no light yet (below the dark floor, ``cut.DARK_FRACTION``) takes a small node whose shadow
    rays are all blocked as hidden (``cut.HIDDEN_NODE_LEAVES``) instead of refining it down to
    its triangles: the cuts there shrink, the image stays as close to brute force, and cut_error
    0 still reproduces it."""
    s = plane_and_panel(rough_conductor(0.2, "ggx", "Au"), res=16)
    s["ball"] = BALL
    s["card"] = {"type": "rectangle", "bsdf": diffuse(0.0),
                 "to_world": T().translate([-0.05, 1.0, 0.0]).rotate([0, 1, 0], 90).scale([2.0, 1.0, 1])}
    sc = mi.load_dict(s)
    base = {"type": "sgreflect", "direct": False, "edge_spp": 1}
    brute = render(sc, {**base, "tree_threshold": 10 ** 9}, 1)
    assert relative_l1(render(sc, {**base, "cut_error": 0.0, "max_cut": 100000}, 1), brute) < 1e-4
    runs = {}
    for rule in (True, False):
        if not rule:
            monkeypatch.setattr(cut, "HIDDEN_NODE_LEAVES", 0)
        integ = mi.load_dict(base)
        runs[rule] = render(sc, integ, 1), integ.cut_size_image(sc)
    img, sizes = runs[True]
    dark = (brute.mean(axis=2) == 0) & (sizes > 0)
    assert dark.sum() >= 10 and np.all(img.mean(axis=2)[dark] == 0)
    assert sizes[dark].mean() < 0.7 * runs[False][1][dark].mean()
    assert relative_l1(img, brute) < min(3 * 0.01, 1.1 * relative_l1(runs[False][0], brute))


def test_dark_receivers_are_held_to_an_absolute_error(ball, monkeypatch):
    """A receiver darker than ``cut.DARK_FRACTION`` of the scene's typical one-bounce radiance
    is held to the absolute error of one that bright: against a floor of 1e-3 its cut shrinks,
    its light stays within a small fraction of that radiance of brute force's, and the image's
    rel L1 against brute force stays where it was."""
    sc, base, brute = ball
    fraction, runs = cut.DARK_FRACTION, {}
    for f in (fraction, 1e-3):
        monkeypatch.setattr(cut, "DARK_FRACTION", f)
        integ = mi.load_dict(base)
        runs[f] = render(sc, integ, 1), integ.cut_size_image(sc), integ.data.radiance_scale
    (img, sizes, scale), (img_low, sizes_low, _) = runs[fraction], runs[1e-3]
    dark = (brute.mean(axis=2) < fraction * scale) & (sizes > 0)
    off = np.abs(img - brute).mean(axis=2)[dark].max() / scale
    print(f"{dark.sum()} dark receivers: cut {sizes[dark].mean():.1f} against {sizes_low[dark].mean():.1f}, "
          f"largest error {off:.2e} of the typical radiance; rel L1 {relative_l1(img, brute):.5f} "
          f"against {relative_l1(img_low, brute):.5f}")
    assert dark.sum() >= 50
    assert sizes[dark].mean() < 0.9 * sizes_low[dark].mean()       # measured 0.72
    assert off < 3e-3                                              # measured 1.7e-3
    assert relative_l1(img, brute) <= 1.05 * relative_l1(img_low, brute) + 1e-4


@pytest.fixture(scope="module")
def cornell():
    scene = compare.load_scene(Path(__file__).resolve().parent.parent / "scenes" / "cornell_glossy.xml",
                               {"resx": 24, "resy": 24})
    base = {"type": "sgreflect", "direct": False, "edge_spp": 1, "max_triangles": 3000}
    return scene, base, render(scene, {**base, "tree_threshold": 10 ** 9}, spp=1)


def test_tree_agrees_with_brute_force_where_nodes_are_partly_hidden(cornell):
    # The Cornell box: the cube and the tilted panel hide parts of the walls' nodes from the floor
    # and from each other. Before nodes were tested with 4 shadow rays (and refined where the rays
    # disagree) one ray toward the representative gave rel L1 0.014 here.
    scene, base, brute = cornell
    tree = render(scene, base, spp=1)
    l1, e = relative_l1(tree, brute), energy_ratio(tree, brute)
    print(f"cornell, raytrace visibility: tree vs brute rel L1 {l1:.4f}, energy {e:.4f}")
    assert l1 < 1.2 * 0.01 and abs(e - 1) < 0.012


def test_a_budget_smaller_than_the_threshold_asks_for_is_shared(cornell):
    # Four trees (walls, each a receiver inside its own tree's bounds): at cut_error 0.002 and
    # below, max_cut binds. Spent depth first, the budget went to the first subtrees and the
    # rest was accepted near the root: 0.002 gave rel L1 0.122 against 0.016 at the default.
    scene, base, brute = cornell
    by_error = [relative_l1(render(scene, {**base, "cut_error": t}, spp=1), brute) for t in (0.01, 0.002)]
    by_size = [relative_l1(render(scene, {**base, "cut_error": 0.002, "max_cut": n}, spp=1), brute)
               for n in (30, 100, 300)]
    print("rel L1 by cut_error", by_error, "by max_cut", by_size)
    for errors in (by_error, by_size):
        assert all(b <= a * 1.05 + 1e-4 for a, b in zip(errors, errors[1:])), errors


def test_a_lower_cut_error_than_the_budget_allows_is_not_worse(cornell):
    scene, base, brute = cornell
    by_error = [relative_l1(render(scene, {**base, "cut_error": t}, spp=1), brute) for t in (0.002, 0.0005)]
    assert by_error[1] <= by_error[0] * 1.05 + 1e-4, by_error


def test_with_the_direct_light_in_the_image_the_cut_is_held_to_the_full_radiance(ball):
    """With ``direct`` on, the cut's threshold is cut_error times the receiver's direct plus
    one-bounce light (``direct_estimate``), as Lightcuts takes it against the pixel's total: on
    the lit floor the cuts shrink, and the image stays within cut_error of brute force relative
    to the full image. The image's indirect part is the image minus its direct pass (the same
    seeded Monte Carlo)."""
    sc, base, brute = ball
    integ = mi.load_dict({**base, "direct": True})
    img = render(sc, integ, 1)
    direct = render(sc, {**base, "direct": True, "indirect": False}, 1)
    sizes_full, sizes_indirect = integ.cut_size_image(sc), mi.load_dict(base).cut_size_image(sc)
    seen = sizes_indirect > 0
    assert sizes_full[seen].mean() < 0.8 * sizes_indirect[seen].mean()
    error = np.abs(img - direct - brute).sum() / (direct + brute).sum()
    print(f"cut sizes {sizes_full[seen].mean():.1f} against {sizes_indirect[seen].mean():.1f}; "
          f"rel L1 against brute force of the full image {error:.4f}")
    assert error < 0.01


def _box_under_a_ceiling():
    """A diffuse box (one mesh of 12 triangles) lit from above, its top bright and its sides
    dim, and a diffuse ceiling 1.4 above it that the camera sees from below."""
    return mi.load_dict({
        "type": "scene",
        "sensor": sensor(12, origin=(0, 0.2, 2.0), target=(0, 1.5, 0), fov=40),
        "box": {"type": "cube", "bsdf": diffuse([0.8, 0.8, 0.8]), "to_world": T().scale(0.1)},
        "ceiling": {"type": "rectangle", "bsdf": diffuse([0.5, 0.5, 0.5]),
                    "to_world": T().translate([0, 1.5, 0]).rotate([1, 0, 0], 90).scale(2.0)},
        "light": {"type": "point", "position": [0.3, 0.6, 0.2], "intensity": {"type": "rgb", "value": 2.0}}})


def test_a_grazing_glossy_receiver_takes_its_lobes_shape_factor_where_the_node_holds_its_lobe():
    """A GGX 0.1 floor seen at grazing, lit by a diffuse panel (diffuse -> glossy): its lobe is
    stretched and its shape factor grows by orders of magnitude within 20 degrees of its axis.
    A node's estimate takes the factor at the peak of the lobe times the node's mask
    (``cut._product_peak``), as a triangle takes it at the lobe's peak over the triangle; taken
    at the node's centre it counted the tail's factor for the whole node. Every node's estimate
    at every receiver against the exact sum of its triangles, summed by node size: measured
    +0.043 / +0.065 / +0.032 for nodes of 2 / 3-8 / 9-64 triangles (at the centre +0.096 /
    +0.254 / +2.82). On the Cornell box's silver panel at 64 x 64, nodes of 2 / 5-8 / 9-16
    triangles: +0.007 / -0.008 / -0.012, at the centre +0.17 / +0.36 / +0.88."""
    s = plane_and_panel(diffuse([0.7, 0.7, 0.7]), res=16, floor=rough_conductor(0.1, "ggx"))
    s["sensor"] = sensor(16, origin=(0, 0.6, 3.0), target=(0, 0.0, 0.0), fov=20)
    seen = _NodesSeen(mi.load_dict(s), 16, effects="diffuse_glossy", tree_threshold=8)
    size = np.array([len(seen.members(e)) for e in seen.nodes])
    truth = seen.truths(seen.nodes)
    est = seen.estimates(seen.nodes)[0]
    bias = [(est[m] - truth[m]).sum() / truth[m].sum() for m in (size == 2, (size >= 3) & (size <= 8),
                                                                  (size >= 9) & (size <= 64))]
    print("bias by node size (2, 3-8, 9-64 triangles):", np.round(bias, 4))
    assert np.all(np.abs(bias) < 0.1)


def test_a_node_of_differently_lit_faces_weighs_them_by_their_projected_area():
    """A node's diffuse light is the sum over its members of radiance x projected solid angle,
    to first order the node's radiance-weighted area vector (``tree.node_radiant_vectors``)
    toward the receiver. The node's mean radiance times its projected solid angle weighs the
    members by area instead: seen from above, a box's bright top counted as dim as its sides,
    and the whole box, whose area vector is 0, brought nothing. Every inner node of the box's
    tree at every receiver it lights, against the exact sum of its triangles: measured, the
    error weighted by the light 0.049 (0.22 by the mean radiance), its 75th percentile 0.072
    (0.31)."""
    seen = _NodesSeen(_box_under_a_ceiling(), 12, tree_threshold=8, effects="diffuse_diffuse")
    truth = seen.truths(seen.nodes)
    est = seen.estimates(seen.nodes)[0]
    lit = truth > 1e-3 * truth.max(axis=1, keepdims=True)
    error, light = np.abs(est - truth)[lit], truth[lit]
    print(f"{len(light)} (node, receiver) pairs: error weighted by the light {error.sum() / light.sum():.4f}, "
          f"75th percentile of the relative error {np.percentile(error / light, 75):.4f}")
    assert len(light) > 1000
    assert error.sum() / light.sum() < 0.1
    assert np.percentile(error / light, 75) < 0.15
