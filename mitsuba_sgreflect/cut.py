"""Per-receiver cuts through the reflector tree: node estimate, error bound, traversal (ALGORITHM.md §5.2–6).

For a receiver x and an inner node N of the tree (``tree``), seen from x inside the cone of
directions toward its bounding box (axis a_b, half-angle beta_b):

- the **estimate** replaces the node's triangles by an SG visibility mask
  V(w) = c_N G(w; r_N, lambda_N) of the node's solid angle (r_N toward its centre, lambda_N from its
  positional covariance across the line of sight), and its radiance by the node's mean diffuse
  radiance and merged reflected lobes (``tree.node_lobes``); each of the four terms is then one
  closed-form SG inner product (the product with the receiver's lobe first, for glossy receivers);
- the **bound** [lo, hi] holds every member's value: the solid angle between
  A max(0, cos(angle(n_N, -a_b) + cone_N + beta_b)) / d_max^2 and A / d_min^2, the lobes between their
  values at the nearest and farthest angle the members' axes (within their cone) make with the
  direction cone, at the sharpness range's ends and the smallest stretch of the warped lobes (the
  exact extremes over azimuth, ``sg.stretched_sg_max`` / ``_min``), the reflectors' outgoing factor G1(n.r)/(n.r)
  between its values at the ends of the range of n.r over the normal cone (``_NodeView.outgoing``),
  and the radiance between the members' min and max.
  The receiver's smooth factors are taken at the node (as in the paper; visibility is ignored), and
  so are the reflector lobes' shape factor (``reflected_light.lobe_shape_factor``, of the merged
  lobe around the node normal toward the node's centre) and the receiver lobes' (``one_bounce.
  Receiver.lobe_shape``), which scale estimate and bound alike:
  the bound holds the members up to how much their shape factors differ from the node's.
  The estimate is clamped into the bound; the node's error is hi - lo (mean over RGB). A node
  whose bounding box lies behind the receiver's tangent plane brings no light (estimate and bound
  0): without this test a receiver on a floor or wall refined its own surface's tree, whose bound
  is unbounded around it, for nothing.

The cut refines, per receiver, the node it pops from a depth-first stack (the child with the
larger error on top) while that node's error exceeds both ``cut_error`` times the running
estimate of the receiver's total (Lightcuts' criterion, with the sum of all roots' estimates as
the start) and the floor its share of the ``max_cut`` budget sets, and that share has room for
its two children. The budget is split as the traversal descends, toward what a global priority
queue (refine the largest error first) would select: each subtree has a need (``_need``); where
the room left covers both children's needs, the child visited first may use all but its
sibling's need, else a part in proportion to its need, and the sibling gets whatever the first
one left. Where the room cannot meet the threshold, the threshold both children are refined to
is raised to the one the room can meet (``_raised``), so that a lower ``cut_error`` than the
budget allows changes little (measured, ``benchmarks/cut_knobs.py``: on the Cornell box
cut_error 0.002 -> 0.0005 was 2.6 % worse against brute force, 17 % at 24 x 24 with the trees
in ``scene_order``'s order, a strict xfail in the tests; a split in proportion to the needs
alone made it 13 % better but the default cut 45 % slower). Where the bounds are loose near the
receiver every subtree's need is its leaf count, the split gives each slightly less than that,
and nodes are accepted at the bottom while budget goes unused elsewhere (the ring's floor by its
foot: 259 of 1000 elements, an 8-leaf node 9x too bright accepted). Roots share the budget the
same way, in their order. (A single budget for the whole traversal was spent on the first
subtrees when the threshold asked for more than it held, and the rest accepted near the root: a
lower ``cut_error`` gave a worse image.)
Leaves are evaluated exactly by ``one_bounce``. The traversal (see ``tree_radiance``) vectorises
where a priority queue would not: all lanes step together, each on its own node.
"""
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from . import kernel_function, sg
from .reflected_light import COS_EPS, held_blend, outgoing_factor, shape_factor, transmission
from .visibility import raytrace, receiver as receiver_visibility

#: Shadow rays per node estimate (``raytrace``): toward its grandchildren's representatives
#: (``tree.visibility_members``).
VISIBILITY_TARGETS = 4
#: A node of at most this many triangles whose shadow rays are all blocked counts as hidden
#: (``_estimate_and_error``).
HIDDEN_NODE_LEAVES = 32
#: Upper bound of the solid angle for a receiver inside a node's bounding sphere: large but
#: finite, so that a zero factor next to it still gives 0 (inf x 0 would be NaN).
OMEGA_INSIDE = 1e30


def _mean(c):
    return (c.x + c.y + c.z) * (1.0 / 3.0)


def _need(err, leaves, threshold):
    """Elements a subtree may need for its error to fall below threshold: sqrt(err / threshold),
    at least 1 and at most its leaf count (all its leaves for an infinite error or a zero
    threshold). Measured (indirect light against brute force on a band of 2e4 triangles and the
    Cornell box): err / threshold over-reserves for siblings with loose bounds (the band's default
    image 5x worse) and, as the floor of a threshold, leaves the budget unused; the square root
    does neither (children's bounds shrink faster than their parent's error is split)."""
    return dr.minimum(leaves, dr.maximum(1.0, dr.sqrt(err / dr.maximum(threshold, 1e-30))))


def _claim(err):
    """sqrt(err) for a finite error, 0 for an unbounded one (which claims all its leaves)."""
    return dr.sqrt(dr.select(dr.isfinite(err), err, 0.0))


def _raised(threshold, needs, claims, room):
    """The threshold, raised where `room` elements cannot meet the `needs` it sets (summed) to
    the one at which they meet the needs of errors whose claims (``_claim``) sum to `claims`."""
    t = dr.maximum(threshold, dr.square(claims / dr.maximum(room, 1.0)))
    return dr.select(needs > room, t, threshold)


def _share(room, need, need_rest, reserve):
    """Elements of `room` the next part may use: all but what the parts after it need where room
    suffices, else in proportion to its need; at least 1, leaving `reserve` (one per later part)."""
    share = dr.maximum(dr.floor(room * need / (need + need_rest)), room - need_rest)
    return dr.maximum(dr.minimum(share, room - reserve), 1.0)


def _pack(deadline, floor):
    """A pending level's deadline (saturated to [0, 65535]) and threshold floor (the top 16 bits
    of its float: rounded toward zero, so the floor only ever refines more) in one UInt32."""
    high = dr.reinterpret_array(mi.UInt32, mi.Float(floor)) & 0xFFFF0000
    return high | mi.UInt32(dr.clip(deadline, 0.0, 65535.0))


def _unpack(word):
    """(deadline, floor) from ``_pack``."""
    return mi.Float(word & 0xFFFF), dr.reinterpret_array(mi.Float, word & 0xFFFF0000)


@dataclass
class _NodeView:
    """One inner node seen from the receivers: directions, solid angle and its bounds."""
    r: mi.Vector3f          # unit direction from the receiver to the node's centre
    a_b: mi.Vector3f        # axis of the cone of directions toward the node's bounding box
    beta_b: mi.Float        # its half-angle (pi when the receiver is inside the bounding sphere)
    inside: mi.Bool         # the receiver is inside the bounding sphere: the upper bound is unbounded
    behind: mi.Bool         # the bounding box lies behind the receiver's tangent plane: no light
    front: mi.Bool          # the receiver is on the front side of the node's mean plane
    front_possible: mi.Bool
    back_possible: mi.Bool
    front_certain: mi.Bool
    back_certain: mi.Bool
    omega: mi.Float         # estimated solid angle |S . r| / d^2 (S = sum of A n)
    omega_hi: mi.Float
    omega_lo_front: mi.Float
    omega_lo_back: mi.Float
    mask_sharpness: mi.Float
    mask_scale: mi.Float    # c_N: the mask c_N G(w; r, lambda_N) integrates to omega
    cos_x: mi.Float         # receiver cosine n . r, clamped to >= 0, and its range over the cone
    cos_x_lo: mi.Float
    cos_x_hi: mi.Float
    w_hi: mi.Vector3f       # direction in the cone nearest the receiver's normal
    cos_normal: mi.Float    # node normal . (direction from the node's centre to the receiver)
    normal_angle: mi.Float  # angle between the node's normal and the box axis toward the receiver
    normal_spread: mi.Float  # bound on how far the members' (shading) normals and directions
                             # toward the receiver deviate from those two

    def outgoing(self, front, alpha, ggx):
        """Estimate, lower and upper bound of the reflectors' outgoing factor G1(n.r)/(n.r) toward
        the receiver on the front (True) or back side (``reflected_light.outgoing_factor``; it
        falls as n.r grows, so the bounds are its values at the ends of the range of n.r)."""
        angle = dr.select(front, self.normal_angle, dr.pi - self.normal_angle)
        factor = lambda cos: outgoing_factor(cos, alpha, ggx)
        return (factor(dr.select(front, self.cos_normal, -self.cos_normal)),
                factor(dr.cos(dr.maximum(angle - self.normal_spread, 0.0))),
                factor(dr.maximum(dr.cos(dr.minimum(angle + self.normal_spread, dr.pi)), COS_EPS)))


def _view(b, n, rec, active):
    g3 = lambda name: dr.gather(mi.Vector3f, b[name], n, active)
    centre, S = g3('node_centre'), g3('node_area_vector')
    normal, lo, hi = g3('node_normal'), g3('node_box_lo'), g3('node_box_hi')
    area = dr.gather(mi.Float, b['node_area'], n, active)
    cone = dr.gather(mi.Float, b['node_cone'], n, active)
    cov = [dr.gather(mi.Float, b['node_covariance'], 6 * n + k, active) for k in range(6)]
    x = rec.p

    d_vec = centre - x
    d2 = dr.maximum(dr.squared_norm(d_vec), 1e-20)
    r = d_vec * dr.rsqrt(d2)
    box_c, radius = 0.5 * (lo + hi), 0.5 * dr.norm(hi - lo)
    to_box = box_c - x
    d_b = dr.norm(to_box)
    a_b = to_box / dr.maximum(d_b, 1e-20)
    inside = d_b <= radius * 1.0001
    beta_b = dr.select(inside, dr.pi, dr.asin(dr.minimum(radius / dr.maximum(d_b, 1e-20), 1.0)))
    d_min = dr.maximum(dr.norm(x - dr.clip(x, lo, hi)), 1e-6 * (radius + d_b))
    # the box's farthest reach in front of the receiver's tangent plane; up to the rounding of the
    # coordinates, none (a receiver on a flat node's own plane sees none of it)
    reach = dr.dot(rec.n, to_box) + dr.dot(dr.abs(rec.n), 0.5 * (hi - lo))
    behind = reach <= 1e-6 * (radius + dr.max(dr.abs(x)))
    d_max = dr.norm(dr.maximum(dr.abs(x - lo), dr.abs(x - hi)))

    theta = sg.angle_between(normal, -a_b)            # node normal vs the direction node -> receiver
    spread = beta_b + cone
    half = 0.5 * dr.pi
    omega_lo = lambda angle: area * dr.maximum(dr.cos(dr.minimum(angle, dr.pi)), 0.0) / (d_max * d_max)

    # covariance across the line of sight -> sharpness of the mask (lambda_N = d^2 / sigma_perp^2)
    xx, yy, zz, xy, xz, yz = cov
    rSr = r.x * r.x * xx + r.y * r.y * yy + r.z * r.z * zz + 2.0 * (r.x * r.y * xy + r.x * r.z * xz + r.y * r.z * yz)
    sigma2 = dr.maximum(0.5 * (xx + yy + zz - rSr), 1e-12 * d2)
    lam_n = d2 / sigma2
    omega = dr.abs(dr.dot(S, r)) / d2
    mask_scale = omega * lam_n / (2.0 * dr.pi * (1.0 - dr.exp(-2.0 * lam_n)))

    delta_n = sg.angle_between(rec.n, a_b)
    step = dr.minimum(delta_n, beta_b)
    perp = rec.n - dr.dot(rec.n, a_b) * a_b
    perp_n = dr.norm(perp)
    turn = dr.select(perp_n > 1e-7, perp / dr.maximum(perp_n, 1e-7), 0.0)
    w_hi = dr.normalize(a_b * dr.cos(step) + turn * dr.sin(step))
    return _NodeView(
        r=r, a_b=a_b, beta_b=beta_b, inside=inside, behind=behind, front=dr.dot(normal, -r) > 0,
        front_possible=theta - spread < half, back_possible=theta + spread > half,
        front_certain=theta + spread < half, back_certain=theta - spread > half,
        omega=omega, omega_hi=dr.select(inside, OMEGA_INSIDE, area / (d_min * d_min)),
        omega_lo_front=omega_lo(theta + spread), omega_lo_back=omega_lo(dr.pi - theta + spread),
        mask_sharpness=lam_n, mask_scale=mask_scale,
        cos_x=dr.maximum(dr.dot(rec.n, r), 0.0),
        cos_x_lo=dr.maximum(dr.cos(dr.minimum(delta_n + beta_b, dr.pi)), 0.0),
        cos_x_hi=dr.cos(dr.maximum(delta_n - beta_b, 0.0)),
        w_hi=w_hi, cos_normal=-dr.dot(normal, r), normal_angle=theta, normal_spread=spread)


def _mask_integral(V, axis, sharpness, stretch=None):
    """Integral of the unit SG G(w; axis, sharpness), or of that SG stretched by `stretch`
    (``sg.WarpStretch``), against the node's visibility mask.

    Stretched: in the lobe's isotropic frame (w' = M^-1 w / |M^-1 w|, dw' = J dw with
    J = |M^-1 w|^-3) the mask becomes, near r, an SG around r' = M^-1 r / |M^-1 r| of the same
    peak and an integral J(r) times its own, so its sharpness is lambda_N / J(r)."""
    if stretch is None:
        return V.mask_scale * sg.sg_inner_product(axis, sharpness, V.r, V.mask_sharpness)
    pre = stretch.pre(V.r)
    inv_length = dr.rsqrt(dr.maximum(dr.squared_norm(pre), 1e-30))
    jacobian = inv_length * inv_length * inv_length
    lam = V.mask_sharpness / jacobian
    scale = V.mask_scale * sg.sg_sphere_integral(V.mask_sharpness) * jacobian / sg.sg_sphere_integral(lam)
    return scale * sg.sg_inner_product(axis, sharpness, pre * inv_length, lam)


def node_estimate(scene, si, data, rec, e, active, visibility):
    """Estimate, lower and upper bound (Color3f each) of the unoccluded light of inner node
    element e (the estimate clamped into the bound), the node's visibility (Float) and whether
    the upper bound is unbounded (Bool: the receiver is inside the node's bounding sphere)."""
    b, fx = data.buffers, data.effects
    n = e - data.n_triangles
    V = _view(b, n, rec, active)
    active = active & ~V.behind
    rep = dr.gather(mi.UInt32, b['node_representative'], n, active)
    normal = dr.gather(mi.Vector3f, b['node_normal'], n, active)
    est, lo_sum, hi_sum = mi.Color3f(0.0), mi.Color3f(0.0), mi.Color3f(0.0)
    diffuse_w = rec.diffuse_factor(V.r)
    H, H_hi = rec.glossy_factor(V.r), rec.glossy_factor(V.w_hi)
    # the receiver's glossy lobes over the direction cone, stretched (``tree.node_lobes``) or, in
    # the glossy -> glossy product, isotropic with their amplitudes times rec.lobe_iso
    delta_x = sg.angle_between(V.a_b, rec.lobe_axis)
    k = rec.lobe_stretch.s
    gx_hi = [sg.stretched_sg_max(lam, k, delta_x - V.beta_b) for lam in rec.lobe_sharpness]
    gx_lo = [sg.stretched_sg_min(lam, k, delta_x + V.beta_b) for lam in rec.lobe_sharpness]
    iso_hi, iso_lo = dr.maximum(rec.lobe_iso, 1.0), dr.minimum(rec.lobe_iso, 1.0)

    def add(estimate, lo, hi, on):
        nonlocal est, lo_sum, hi_sum
        est += dr.select(on, dr.clip(estimate, lo, hi), 0.0)
        lo_sum += dr.select(on, lo, 0.0)
        hi_sum += dr.select(on, hi, 0.0)

    if fx['diffuse_diffuse'] or fx['diffuse_glossy']:
        side = lambda name: [dr.gather(mi.Color3f, b[f'radiance_{name}{s}'], e, active) for s in ('', '_lo', '_hi')]
        (mf, lf, hf), (mb, lb, hb) = side('front'), side('back')
        eta = dr.gather(mi.Float, b['tri_diffuse_eta'], rep, active)
        Ld = dr.select(V.front, mf, mb) * transmission(dr.abs(dr.dot(V.r, normal)), eta)
        Ld_hi = dr.maximum(dr.select(V.front_possible, hf, 0.0), dr.select(V.back_possible, hb, 0.0))
        Ld_lo_omega = dr.select(V.front_certain, lf * V.omega_lo_front, 0.0) + \
            dr.select(V.back_certain, lb * V.omega_lo_back, 0.0)
        if fx['diffuse_diffuse']:
            f = diffuse_w * V.cos_x
            add(Ld * f * V.omega, diffuse_w * V.cos_x_lo * Ld_lo_omega, diffuse_w * V.cos_x_hi * Ld_hi * V.omega_hi,
                active & dr.any(rec.diffuse > 0))
        if fx['diffuse_glossy']:
            for lam, mu, hi_k, lo_k in zip(rec.lobe_sharpness, rec.lobe_amplitude, gx_hi, gx_lo):
                mask = _mask_integral(V, rec.lobe_axis, lam, rec.lobe_stretch)
                mu_r = mu * held_blend(rec.lobe_shape(V.r, lam, True), mask, lam)
                add(Ld * H * mu_r * mask, H * mu_r * lo_k * Ld_lo_omega, H_hi * mu_r * hi_k * Ld_hi * V.omega_hi,
                    active & dr.any(rec.specular > 0) & (mu > 0))

    if fx['glossy_diffuse'] or fx['glossy_glossy']:
        alpha = dr.gather(mi.Float, b['reflector_alpha'], rep, active)     # one material per tree
        # the receiver's isotropic lobes' shape factors toward the node, the same for every slot
        shape_x = [rec.lobe_shape(V.r, lam_x, False) for lam_x in rec.lobe_sharpness] if fx['glossy_glossy'] else []
        ggx = dr.gather(mi.Float, b['reflector_ggx'], rep, active) > 0

        def body(s, est, lo_sum, hi_sum):
            j = e * data.n_slots + s
            g = lambda T, name: dr.gather(T, b['lobe_' + name], j, active)
            A, A_lo, A_hi = g(mi.Color3f, 'amplitude'), g(mi.Color3f, 'amplitude_lo'), g(mi.Color3f, 'amplitude_hi')
            on = active & dr.any(A_hi > 0)
            axis = -g(mi.Vector3f, 'axis')             # as seen from the receiver
            lam, lam_lo, lam_hi = g(mi.Float, 'sharpness'), g(mi.Float, 'sharpness_lo'), g(mi.Float, 'sharpness_hi')
            front = dr.gather(mi.Float, b['slot_side'], s, active) > 0
            possible = dr.select(front, V.front_possible, V.back_possible)
            seen = dr.select(front, V.front, ~V.front)
            omega_lo = dr.select(front & V.front_certain, V.omega_lo_front,
                                 dr.select(~front & V.back_certain, V.omega_lo_back, 0.0))
            omega_hi = dr.select(possible, V.omega_hi, 0.0)
            out, out_lo, out_hi = V.outgoing(front, alpha, ggx)
            A, A_lo, A_hi = dr.select(seen, A * out, 0.0), A_lo * out_lo, A_hi * out_hi
            delta_r = sg.angle_between(V.a_b, axis)
            spread = V.beta_b + g(mi.Float, 'cone')
            stretch_lo = g(mi.Float, 'stretch_lo')
            stretch = sg.WarpStretch.of(axis, normal, g(mi.Float, 'stretch'))
            # the merged lobe's shape factor toward the node's centre (over the part of the lobe
            # the node's mask holds) scales estimate and bound alike
            shape = shape_factor(b, s, on, axis, dr.select(front, normal, -normal), lam, alpha, ggx)
            gr_hi = sg.stretched_sg_max(lam_lo, stretch_lo, delta_r - spread)
            gr_lo = sg.stretched_sg_min(lam_hi, stretch_lo, delta_r + spread)
            sums = [mi.Color3f(0.0), mi.Color3f(0.0), mi.Color3f(0.0)]

            def term(factor, estimate, lo, hi, on_t):
                for k, value in enumerate((dr.clip(estimate, lo, hi), lo, hi)):
                    sums[k] = sums[k] + dr.select(on_t, factor * value, 0.0)

            if fx['glossy_diffuse']:
                mask = _mask_integral(V, axis, lam, stretch)
                term(shape(V.r, stretch, mask), A * diffuse_w * V.cos_x * mask,
                     A_lo * diffuse_w * V.cos_x_lo * gr_lo * omega_lo, A_hi * diffuse_w * V.cos_x_hi * gr_hi * omega_hi,
                     on & dr.any(rec.diffuse > 0))
            if fx['glossy_glossy']:
                for lam_x, mu, hi_k, lo_k, R_x in zip(rec.lobe_sharpness, rec.lobe_amplitude, gx_hi, gx_lo, shape_x):
                    p, lam_p, log_mu = sg.sg_product(axis, lam, rec.lobe_axis, lam_x)
                    mask = dr.exp(log_mu) * _mask_integral(V, p, lam_p)
                    shapes = shape(V.r, None, mask) * held_blend(R_x, mask, lam_x)
                    term(shapes, A * H * mu * rec.lobe_iso * mask, A_lo * H * mu * iso_lo * lo_k * gr_lo * omega_lo,
                         A_hi * H_hi * mu * iso_hi * hi_k * gr_hi * omega_hi,
                         on & dr.any(rec.specular > 0) & (mu > 0))
            return s + 1, est + sums[0], lo_sum + sums[1], hi_sum + sums[2]
        _, est, lo_sum, hi_sum = dr.while_loop((mi.UInt32(0), est, lo_sum, hi_sum),
                                               lambda s, *rest: active & (s < data.n_slots), body,
                                               labels=('s', 'est', 'lo', 'hi'), label='sgreflect_node_slots')
    def targets():
        """Shadow rays toward the centroids of VISIBILITY_TARGETS triangles spread over the node."""
        g = lambda T, name, k: dr.gather(T, b[name], VISIBILITY_TARGETS * n + k, active)
        return [raytrace.lifted(g(mi.Point3f, 'node_vis_point', k), g(mi.Vector3f, 'node_vis_normal', k),
                                g(mi.Float, 'node_vis_bulge', k), si.p) for k in range(VISIBILITY_TARGETS)]
    vis = receiver_visibility(scene, si, rec.n, b, e, targets, visibility, active & dr.any(est > 0))
    return est, lo_sum, hi_sum, vis, V.inside & active


def _estimate_and_error(scene, si, data, rec, e, active, visibility, take_hidden):
    """(estimate, error): the error is the bound's width, hi - lo, averaged over RGB (the bound
    holds for an unoccluded node), infinite where the bound is unbounded. A node whose shadow rays
    disagree is partly hidden, which the bound cannot see: its error is at least its unoccluded
    estimate, so that the cut refines it where the light it brings matters. Where `take_hidden`
    (Bool: the receiver has found no light yet, its running estimate and so its threshold 0, and
    ``cut_error`` > 0), a node of at most HIDDEN_NODE_LEAVES triangles whose shadow rays are all
    blocked counts as hidden, as a triangle does whose rays all are: 0 with no error. Without
    that, a receiver in the shadow of a reflector's own body refined every node it could see down
    to its triangles to prove the 0 (the ring's far floor: about 440 elements per receiver).
    Taken at any receiver, the rule lost light where a node is partly hidden: 2.4x brute force's
    rel L1 on a ball beside a card."""
    def node(si, rec, e, active):       # a function of its own in the kernel (``kernel_function``)
        est, lo, hi, vis, unbounded = node_estimate(scene, si, data, rec, e, active, visibility)
        err = _mean(hi - lo)
        err = dr.select(unbounded & (err > 0), dr.inf, err)
        hidden = mi.Bool(False)
        if visibility == 'raytrace':
            err = dr.select((vis > 0) & (vis < 1), dr.maximum(err, _mean(est)), err)
            hidden = (vis == 0) & dr.any(est > 0)
            hidden &= _leaf_count(data.buffers, e, active & hidden) <= HIDDEN_NODE_LEAVES
        est *= vis
        return dr.select(dr.isfinite(est), est, 0.0), dr.select(dr.isfinite(err), err, dr.inf), hidden
    est, err, hidden = kernel_function.call(node, si, rec, e, active=active)
    return est, dr.select(hidden & take_hidden, 0.0, err)


def _leaf_count(b, e, active):
    """Triangles under element e (Float)."""
    return mi.Float(dr.gather(mi.UInt32, b['elem_last_leaf'], e, active) -
                    dr.gather(mi.UInt32, b['elem_first_leaf'], e, active) + 1)


def _element(scene, si, data, rec, e, active, leaf, visibility, take_hidden):
    """(value, error) of element e: exact for a leaf (error 0), the node estimate otherwise."""
    N = data.n_triangles
    return dr.if_stmt((e,), active & (e < N),
                      lambda e: (leaf(e, active & (e < N)), mi.Float(0.0)),
                      lambda e: _estimate_and_error(scene, si, data, rec, e, active & (e >= N), visibility,
                                                    take_hidden))


@dataclass
class CutRecord:
    """Where ``tree_radiance`` writes each lane's cut: lane k's elements go to
    ids[k cap : k cap + size[k]], in traversal order (at most cap of them)."""
    ids: mi.UInt32
    size: mi.UInt32
    cap: int


def tree_radiance(scene, si, data, rec, L, leaf, active, cut_error, max_cut, visibility, record=None):
    """Add to L (Color3f, the loose triangles' light) the light of a cut through every tree.

    leaf(t, active) -> Color3f is the exact light of triangle t. Returns (L, elements in the cut).
    With a ``CutRecord``, each lane also writes the elements of its cut there.

    The depth-first traversal keeps its path in bits: a bit per level (UInt32: trees up to 32
    levels, 4e9 triangles) records that the other child of the path's node at that level is still
    to be visited (and which one it is); going back up follows parent pointers. Per pending level,
    what the pending child inherits, the budget deadline (the cut size by which the parent's
    subtree must be done) and the threshold floor, is packed into one of 32 UInt32 registers
    (``_pack``; a Dr.Jit local array instead made LLVM take tens of minutes to compile the ISM
    kernel). A pending child's estimate is computed again when it is visited. Each step traces
    the leaf code once and the node code twice, which keeps the kernel (and its compile time)
    small.
    """
    b = data.buffers
    n_roots = dr.opaque(mi.UInt32, data.n_roots)
    N = data.n_triangles
    lane = dr.arange(mi.UInt32, dr.width(rec.p))

    def nothing_yet(L_est):
        """Where the running estimate is 0 (``_estimate_and_error``'s take_hidden)."""
        return (cut_error > 0) & (_mean(L_est) <= 0)

    def estimate(e, act, L_est):
        return _estimate_and_error(scene, si, data, rec, e, act, visibility, nothing_yet(L_est))

    def element(e, act, L_est):
        return _element(scene, si, data, rec, e, act, leaf, visibility, nothing_yet(L_est))

    def put(e, count, act):
        """Write element e into the lane's cut record at position `count`."""
        if record is not None:
            k = mi.UInt32(count)
            dr.scatter(record.ids, e, lane * record.cap + k, act & (k < record.cap))

    def child(e, which, act):
        n = e - N
        return dr.select(which, dr.gather(mi.UInt32, b['node_right'], n, act),
                         dr.gather(mi.UInt32, b['node_left'], n, act))

    def root_terms(err, n):
        """A root's part of `rest`: [claim, leaves if its error is finite, leaves if not]."""
        bounded = dr.isfinite(err)
        return [_claim(err), dr.select(bounded, n, 0.0), dr.select(bounded, 0.0, n)]

    def roots_body(r, total, rest):
        root = dr.gather(mi.UInt32, b['roots'], r, active)
        v, err = estimate(root, active, total)
        return r + 1, total + v, [a + c for a, c in zip(rest, root_terms(err, _leaf_count(b, root, active)))]
    _, L_est, rest = dr.while_loop((mi.UInt32(0), L, [mi.Float(0.0)] * 3),
                                   lambda r, *_: active & (r < n_roots), roots_body)

    def tree_body(r, L, L_est, count, rest, levels):
        pending_roots = mi.Float(n_roots - r - 1)       # each still counts as one element of the cut
        zero = dr.select(active, mi.UInt32(0), mi.UInt32(0))

        def children(e, refine, L, L_est, count):
            """Evaluate both children of e (a 2-step loop, so the leaf and node code is traced once):
            leaves go straight into L; returns (child, value, error) of each."""
            def body(k, c, cv, ce, L, L_est, count):
                kid = child(e, k == 1, refine)
                v, err = element(kid, refine, L_est)
                is_leaf = refine & (kid < N)
                put(kid, count, is_leaf)
                first = k == 0
                c = [dr.select(first, kid, c[0]), dr.select(first, c[1], kid)]
                cv = [dr.select(first, v, cv[0]), dr.select(first, cv[1], v)]
                ce = [dr.select(first, err, ce[0]), dr.select(first, ce[1], err)]
                return (k + 1, c, cv, ce, L + dr.select(is_leaf, v, 0.0), L_est + dr.select(refine, v, 0.0),
                        count + dr.select(is_leaf, 1.0, 0.0))
            state = (mi.UInt32(0), [zero, zero], [mi.Color3f(0.0)] * 2, [mi.Float(0.0)] * 2, L, L_est, count)
            return dr.while_loop(state, lambda k, *rest: refine & (k < 2), body, label='sgreflect_cut_children')[1:]

        def step(e, v, err, known, level, pending, second, done, L, L_est, count, deadline, floor, rest, levels):
            on = active & ~done
            need = on & ~known                      # a pending child (or the root) just reached: estimate it
            v_new, err_new = estimate(e, need, L_est)
            v, err = dr.select(need, v_new, v), dr.select(need, err_new, err)
            threshold = cut_error * _mean(L_est)
            # a root's share of the budget, against the need of the roots still to come (at least
            # one element each), and its floor: the threshold the room left can meet for them all
            at_root = need & (level == 0)
            root_leaves = _leaf_count(b, e, at_root)
            rest = [dr.select(at_root, a - c, a) for a, c in zip(rest, root_terms(err, root_leaves))]
            rest_need = rest[2] + dr.minimum(rest[1], rest[0] / dr.sqrt(dr.maximum(threshold, 1e-30)))
            rest_need = dr.maximum(rest_need, pending_roots)
            root_need = _need(err, root_leaves, threshold)
            root_share = _share(max_cut - count, root_need, rest_need, pending_roots)
            deadline = dr.select(at_root, count + root_share, deadline)
            floor = dr.select(at_root, _raised(threshold, root_need + rest_need, _claim(err) + rest[0], max_cut - count),
                              floor)
            refine = on & (err > dr.maximum(threshold, floor)) & (count + 2.0 <= deadline)
            accept = on & ~refine
            put(e, count, accept)
            L += dr.select(accept, v, 0.0)
            count += dr.select(accept, 1.0, 0.0)
            L_est -= dr.select(refine, v, 0.0)
            kids, vals, errs, L, L_est, count = children(e, refine, L, L_est, count)
            inner = [refine & (c >= N) for c in kids]
            # go down to the inner child with the larger error; the other one waits
            both = inner[0] & inner[1]
            take_right = (both & (errs[1] > errs[0])) | (~inner[0] & inner[1])
            down = inner[0] | inner[1]
            # both children are refined to the threshold the room left can meet (never below this
            # node's floor); the child taken first gets its share of the room, the pending one
            # inherits this node's deadline (and with it whatever the first one leaves)
            room = deadline - count
            kid_leaves = [_leaf_count(b, c, both) for c in kids]
            t = _raised(threshold, _need(errs[0], kid_leaves[0], threshold) + _need(errs[1], kid_leaves[1], threshold),
                        _claim(errs[0]) + _claim(errs[1]), room)
            t = dr.maximum(floor, t)
            needs = [_need(ek, n, t) for n, ek in zip(kid_leaves, errs)]
            first_share = _share(room, dr.select(take_right, needs[1], needs[0]),
                                 dr.select(take_right, needs[0], needs[1]), 1.0)
            levels = [dr.select(both & (level == k), _pack(deadline, t), w) for k, w in enumerate(levels)]
            deadline = dr.select(both, count + first_share, deadline)
            floor = dr.select(down, t, floor)
            bit = mi.UInt32(1) << level
            pending = dr.select(both, pending | bit, pending)
            second = dr.select(both, dr.select(take_right, second & ~bit, second | bit), second)
            e = dr.select(down, dr.select(take_right, kids[1], kids[0]), e)
            v = dr.select(down, dr.select(take_right, vals[1], vals[0]), v)
            err = dr.select(down, dr.select(take_right, errs[1], errs[0]), err)
            level = dr.select(down, level + 1, level)

            # otherwise go back up to the deepest level with a pending child, and take it
            up = on & ~down
            done |= up & (pending == 0)
            up &= pending != 0
            target = 31 - dr.lzcnt(pending)

            def climb(e, level):
                return dr.gather(mi.UInt32, b['node_parent'], e - N, up), level - 1
            e, level = dr.while_loop((e, level), lambda e, level: up & (level > target), climb,
                                     label='sgreflect_cut_climb')
            bit = mi.UInt32(1) << target
            e = dr.select(up, child(e, (second & bit) != 0, up), e)
            pending = dr.select(up, pending & ~bit, pending)
            level = dr.select(up, target + 1, level)
            word = levels[0]
            for k in range(1, len(levels)):
                word = dr.select(target == k, levels[k], word)
            stored = _unpack(word)
            deadline, floor = dr.select(up, stored[0], deadline), dr.select(up, stored[1], floor)
            return e, v, err, ~up, level, pending, second, done, L, L_est, count, deadline, floor, rest, levels

        root = dr.gather(mi.UInt32, b['roots'], r, active)
        state = dr.while_loop((root, mi.Color3f(0.0), mi.Float(0.0), ~active, zero, zero, zero, ~active,
                               L, L_est, count, mi.Float(0.0), mi.Float(0.0), rest, levels),
                              lambda *s: active & ~s[7], step, label='sgreflect_cut')
        return (r + 1, *state[8:11], *state[13:])

    levels = [mi.UInt32(0)] * 32        # per pending level: what its pending child inherits (_pack)
    _, L, _, count, *_ = dr.while_loop((mi.UInt32(0), L, L_est, mi.Float(0.0), rest, levels),
                                      lambda r, *_: active & (r < n_roots), tree_body, label="sgreflect_trees")
    if record is not None:
        dr.scatter(record.size, mi.UInt32(count), lane, active)
    return L, count


@dataclass
class SharedCuts:
    """Cuts selected at other receivers (the cut points of ``cut_points``), merged per lane.

    ids: cut point k's elements at ids[k cap : k cap + size[k]], sorted by their first leaf
    position (``tree.leaf_spans``); rows: three UInt32 per lane, the cut points it merges."""
    ids: mi.UInt32
    size: mi.UInt32
    cap: int
    rows: list


def merged_cut_radiance(scene, si, data, rec, L, leaf, active, visibility, shared):
    """Add to L the light of the finest common refinement of three cuts, evaluated at each lane's
    own receiver. Returns (L, elements evaluated).

    Each cut partitions the trees' leaf positions into intervals (one per element). Walking the
    three sorted lists together, the three current elements all hold the next position and are
    nested (they lie on one path of the tree): the smallest of them is the next piece of the
    common refinement, and every list whose current element ends where it ends moves on. A node
    any of the three cuts refines is thus refined here too."""
    b = data.buffers
    begin = [r * shared.cap for r in shared.rows]
    end = [p + dr.gather(mi.UInt32, shared.size, r, active) for p, r in zip(begin, shared.rows)]

    def current(ptr, k, act):
        """(element, its first and last leaf position) at list k's position ptr."""
        on = act & (ptr < end[k])
        e = dr.gather(mi.UInt32, shared.ids, ptr, on)
        return e, dr.gather(mi.UInt32, b['elem_first_leaf'], e, on), dr.gather(mi.UInt32, b['elem_last_leaf'], e, on)

    def body(ptr, e, first, last, L, count):
        span = [lk - fk for fk, lk in zip(first, last)]
        pick_0 = (span[0] <= span[1]) & (span[0] <= span[2])
        pick_1 = ~pick_0 & (span[1] <= span[2])
        pick = dr.select(pick_0, e[0], dr.select(pick_1, e[1], e[2]))
        pick_last = dr.select(pick_0, last[0], dr.select(pick_1, last[1], last[2]))
        v, _ = _element(scene, si, data, rec, pick, active, leaf, visibility, mi.Bool(False))
        ptr, e, first, last = list(ptr), list(e), list(first), list(last)
        for k in range(3):
            move = last[k] == pick_last
            ptr[k] = dr.select(move, ptr[k] + 1, ptr[k])
            nxt = current(ptr[k], k, active & move)
            e[k], first[k], last[k] = (dr.select(move, a, c) for a, c in zip(nxt, (e[k], first[k], last[k])))
        return ptr, e, first, last, L + v, count + 1.0

    heads = [current(begin[k], k, active) for k in range(3)]
    state = (begin, *[[h[i] for h in heads] for i in range(3)], L, mi.Float(0.0))
    going = lambda ptr, *rest: active & (ptr[0] < end[0]) & (ptr[1] < end[1]) & (ptr[2] < end[2])
    _, _, _, _, L, count = dr.while_loop(state, going, body, label='sgreflect_merged_cut')
    return L, count
