"""Per-receiver cuts through the reflector tree: node estimate, error bound, traversal (ALGORITHM.md §5.2–6).

For a receiver x and an inner node N of the tree (``tree``), seen from x inside the cone of
directions toward its bounding box (axis a_b, half-angle beta_b):

- the **estimate** replaces the node's triangles by an SG visibility mask
  V(w) = c_N G(w; r_N, lambda_N) of the node's solid angle (r_N toward its centre, lambda_N from its
  positional covariance across the line of sight), its diffuse light by the members' radiance
  weighted by their projected areas toward x (``tree.node_radiant_vectors``: sum L A n . (x - c)
  / d^3 per side, the mask then normalised to 1), and its glossy light by the merged reflected
  lobes (``tree.node_lobes``) over the mask of the node's solid angle; each of the four terms is
  then one closed-form SG inner product (the product with the receiver's lobe first, for glossy
  receivers);
- the **bound** [lo, hi] holds every member's value: the solid angle between
  A max(0, cos(angle(n_N, -a_b) + cone_N + beta_b)) / d_max^2 and A cos(max(0, angle(n_N, -a_b) -
  cone_N - beta_b)) / d_min^2 (a member's solid angle is at most its area times its largest
  cosine toward x over its nearest distance squared); the isotropic lobes (glossy -> glossy)
  between their values at the nearest and farthest angle the members' axes (within their cone)
  make with the direction cone, at the sharpness range's ends; the stretched (warped) lobes
  within both the extremes over azimuth at those angles (``sg.stretched_sg_max`` / ``_min``) and
  their range over the direction cone in the node's frame, which holds the members' frames
  turned by up to ``sg.frame_turn`` (``sg.stretched_sg_range``: the azimuth-free bound is up to
  (1/s)^3 loose for a lobe stretched by s, and does not tighten as the node shrinks); the
  reflectors' outgoing factor G1(n.r)/(n.r)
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

The cut refines a node while its error exceeds ``cut_error`` times the running estimate of the
receiver's total (Lightcuts' criterion, with the sum of all roots' estimates as the start; where
the image holds the direct light too, the receiver's direct light is added, ``direct_estimate``,
as Lightcuts takes the pixel's total; the estimate is taken at least DARK_FRACTION of the
scene's typical one-bounce radiance) and holds at most ``max_cut`` elements. Where the budget
binds, a global priority queue (refine the largest error first) would stop at a cut whose
elements' errors all lie below a threshold higher than cut_error's; a per-lane heap does not
vectorise. The traversal here is depth first (the
child with the larger error first) and selects, in one pass, the cuts of LEVELS nested
thresholds, cut_error x estimate and the powers of two above it (``_levels_refined``): at level
j a node is refined where its error exceeds that threshold and all its ancestors are refined at
j, so each level's cut refines the next one's. It refines at the lowest level whose cut has room
for two more elements, counting one for each subtree still to be visited inside that level's
cut; where it has none, it goes up to the lowest level that has (the top level accepts where
even it has none), and never comes down. Every element it visits is added to the light and size
of each level whose cut holds it; the receiver's light is that of the level it ended at. So the
cut is a largest-error-first cut up to a factor 2 in the threshold, and as the powers of two are
the same for every cut_error, a cut_error lower than the budget allows selects the same
threshold, up to how the running estimate differs along the way (measured,
``benchmarks/cut_knobs.py``: the Cornell box's image at cut_error 0.0005 is as close to brute
force as at 0.002, where the depth-first split of the budget by estimated need, before, made it
40 % worse; with thresholds cut_error x 2^j instead, 0.01 -> 0.002 on a band of 2e4 triangles at
max_cut 300 was 21 % worse, as the two grids interleave). What it costs: the visits at the levels
below the one it ends at (up to 7 times max_cut, ``record_capacity``).
Leaves are evaluated exactly by ``one_bounce``. The traversal (see ``tree_radiance``) vectorises
where a priority queue would not: all lanes step together, each on its own node.
"""
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from . import kernel_function, sg
from .reflected_light import COS_EPS, held_blend, outgoing_factor, shape_factor, transmission
from .visibility import raytrace, receiver as receiver_visibility

#: Shadow rays per node estimate (``raytrace``): toward its grandchildren's representatives
#: (``tree.visibility_members``).
VISIBILITY_TARGETS = 4
#: A node of at most this many triangles whose shadow rays are all blocked counts as hidden
#: (``_estimate_and_error``).
HIDDEN_NODE_LEAVES = 32
#: Upper bound of the solid angle for a receiver inside a node's bounding box: large but
#: finite, so that a zero factor next to it still gives 0 (inf x 0 would be NaN).
OMEGA_INSIDE = 1e30
#: A receiver darker than this fraction of the scene's typical one-bounce radiance
#: (``scene_data._radiance_scale``) is held to the absolute error of one that bright: its light
#: is not worth a cut of max_cut elements (a band's dark floor spent it on 1e-9 of light). At
#: 1e-3 the ring's floor in its shadow (the truth there 0, the receivers' own light a few 1e-6
#: of the scale) still took up to 900 elements per receiver, two fifths of the ring's cut work;
#: 0.03 cut the ring's whole by 22 % (the mean cut 272 -> 213 elements at the pixel centres)
#: with every shipped scene's image as close to the path tracer as before (rel MSE equal to
#: 3 digits); at 0.3 the Cornell box's rel MSE rose 1.3 %, at 1 by 26 % (README, "the cut's
#: knobs"). Below it a receiver also takes small nodes whose shadow rays are all blocked as
#: hidden (``_estimate_and_error``).
DARK_FRACTION = 0.03
#: The cut is selected at once at this many nested thresholds (at most 15: a level is kept in 4
#: bits): cut_error x the running estimate, then 2^k x the estimate for the 14 powers of two
#: above cut_error, the same grid for every cut_error (``_levels_refined``); the image takes the
#: lowest level whose cut fits ``max_cut``.
LEVELS = 15


def _mean(c):
    return (c.x + c.y + c.z) * (1.0 / 3.0)


def _levels_refined(err, scale, cut_error, power):
    """Levels (UInt32, 0 .. LEVELS) at which a node of error `err` is refined, for a receiver whose
    estimate is `scale`: level 0's threshold is cut_error x scale, level j's 2^j power x scale,
    with power = 2^k <= cut_error < 2^(k + 1) (``_grid_power``; all levels for an unbounded error,
    none for 0). The grid of powers of two is the same for every cut_error, so where the budget
    binds a lower cut_error can select the same threshold, never a coarser one."""
    grid = power * scale
    q = dr.select(err > cut_error * scale, mi.UInt32(1), mi.UInt32(0))
    for j in range(1, LEVELS):
        q += dr.select(err > grid * float(2 ** j), mi.UInt32(1), mi.UInt32(0))
    return q


def _threshold(level, cut_error, power):
    """The threshold factor (of the receiver's estimate) at which level `level` (UInt32) refines a
    node (``_levels_refined``): cut_error at level 0, 2^level power above."""
    return dr.select(level == 0, cut_error, power * dr.exp2(mi.Float(level)))


def _grid_power(cut_error):
    """The largest power of two at most cut_error (0 for 0): the base of ``_levels_refined``'s grid."""
    return dr.exp2(dr.floor(dr.log2(cut_error)))


def _pick(values, k):
    """values[k] for a per-lane index k (UInt32) into a Python list."""
    out = values[0]
    for j in range(1, len(values)):
        out = dr.select(k == j, values[j], out)
    return out


def _store(words, depth, q, on):
    """Write the 4-bit value q for path depth `depth` into `words` (8 depths per UInt32)."""
    shift = (depth & 7) << 2
    mask = ~(mi.UInt32(0xF) << shift)
    return [dr.select(on & ((depth >> 3) == i), (w & mask) | (q << shift), w) for i, w in enumerate(words)]


def _load(words, depth):
    """The 4-bit value ``_store`` wrote for `depth`."""
    return (_pick(words, depth >> 3) >> ((depth & 7) << 2)) & 0xF


@dataclass
class _NodeView:
    """One inner node seen from the receivers: directions, solid angle and its bounds."""
    r: mi.Vector3f          # unit direction from the receiver to the node's centre
    d2: mi.Float            # the centre's distance squared
    a_b: mi.Vector3f        # axis of the cone of directions toward the node's bounding box
    beta_b: mi.Float        # its half-angle (pi when the receiver is inside the bounding sphere)
    inside: mi.Bool         # the receiver is inside the bounding box: the upper bound is unbounded
    behind: mi.Bool         # the bounding box lies behind the receiver's tangent plane: no light
    front: mi.Bool          # the receiver is on the front side of the node's mean plane
    front_possible: mi.Bool
    back_possible: mi.Bool
    front_certain: mi.Bool
    back_certain: mi.Bool
    omega: mi.Float         # estimated solid angle |S . r| / d^2 (S = sum of A n)
    omega_hi_front: mi.Float
    omega_hi_back: mi.Float
    omega_lo_front: mi.Float
    omega_lo_back: mi.Float
    mask_sharpness: mi.Float
    mask_scale: mi.Float    # c_N: the mask c_N G(w; r, lambda_N) integrates to 1
    cos_x: mi.Float         # receiver cosine n . r, clamped to >= 0, and its range over the cone
    cos_x_lo: mi.Float
    cos_x_hi: mi.Float
    w_hi: mi.Vector3f       # direction in the cone nearest the receiver's normal
    cos_normal: mi.Float    # node normal . (direction from the node's centre to the receiver)
    normal_angle: mi.Float  # angle between the node's normal and the box axis toward the receiver
    normal_spread: mi.Float  # bound on how far the members' (shading) normals and directions
                             # toward the receiver deviate from those two
    normal_cone: mi.Float   # half-angle of the cone about the node's normal holding the members'
                            # (shading) normals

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
    beta_b = dr.select(d_b <= radius * 1.0001, dr.pi, dr.asin(dr.minimum(radius / dr.maximum(d_b, 1e-20), 1.0)))
    gap, gap_floor = dr.norm(x - dr.clip(x, lo, hi)), 1e-6 * (radius + d_b)
    inside = gap <= gap_floor
    d_min = dr.maximum(gap, gap_floor)
    # the box's farthest reach in front of the receiver's tangent plane; up to the rounding of the
    # coordinates, none (a receiver on a flat node's own plane sees none of it)
    reach = dr.dot(rec.n, to_box) + dr.dot(dr.abs(rec.n), 0.5 * (hi - lo))
    behind = reach <= 1e-6 * (radius + dr.max(dr.abs(x)))
    d_max = dr.norm(dr.maximum(dr.abs(x - lo), dr.abs(x - hi)))

    theta = sg.angle_between(normal, -a_b)            # node normal vs the direction node -> receiver
    spread = beta_b + cone
    half = 0.5 * dr.pi
    omega_lo = lambda angle: area * dr.maximum(dr.cos(dr.minimum(angle, dr.pi)), 0.0) / (d_max * d_max)
    omega_hi = lambda angle: dr.select(inside, OMEGA_INSIDE,
                                       area * dr.cos(dr.clip(angle, 0.0, half)) / (d_min * d_min))

    # covariance across the line of sight -> sharpness of the mask (lambda_N = d^2 / sigma_perp^2)
    xx, yy, zz, xy, xz, yz = cov
    rSr = r.x * r.x * xx + r.y * r.y * yy + r.z * r.z * zz + 2.0 * (r.x * r.y * xy + r.x * r.z * xz + r.y * r.z * yz)
    sigma2 = dr.maximum(0.5 * (xx + yy + zz - rSr), 1e-12 * d2)
    lam_n = d2 / sigma2
    omega = dr.abs(dr.dot(S, r)) / d2
    mask_scale = lam_n / (2.0 * dr.pi * (1.0 - dr.exp(-2.0 * lam_n)))

    delta_n = sg.angle_between(rec.n, a_b)
    step = dr.minimum(delta_n, beta_b)
    perp = rec.n - dr.dot(rec.n, a_b) * a_b
    perp_n = dr.norm(perp)
    turn = dr.select(perp_n > 1e-7, perp / dr.maximum(perp_n, 1e-7), 0.0)
    w_hi = dr.normalize(a_b * dr.cos(step) + turn * dr.sin(step))
    return _NodeView(
        r=r, d2=d2, a_b=a_b, beta_b=beta_b, inside=inside, behind=behind, front=dr.dot(normal, -r) > 0,
        front_possible=theta - spread < half, back_possible=theta + spread > half,
        front_certain=theta + spread < half, back_certain=theta - spread > half,
        omega=omega, omega_hi_front=omega_hi(theta - spread), omega_hi_back=omega_hi(dr.pi - theta - spread),
        omega_lo_front=omega_lo(theta + spread), omega_lo_back=omega_lo(dr.pi - theta + spread),
        mask_sharpness=lam_n, mask_scale=mask_scale,
        cos_x=dr.maximum(dr.dot(rec.n, r), 0.0),
        cos_x_lo=dr.maximum(dr.cos(dr.minimum(delta_n + beta_b, dr.pi)), 0.0),
        cos_x_hi=dr.cos(dr.maximum(delta_n - beta_b, 0.0)),
        w_hi=w_hi, cos_normal=-dr.dot(normal, r), normal_angle=theta, normal_spread=spread, normal_cone=cone)


def _mask_in_lobe_frame(V, stretch):
    """The node's visibility mask in the isotropic frame of a lobe stretched by `stretch`
    (``sg.WarpStretch``): there (w' = M^-1 w / |M^-1 w|, dw' = J dw with J = |M^-1 w|^-3) it
    becomes, near r, an SG around r' = M^-1 r / |M^-1 r| of the same peak and an integral J(r)
    times its own, so of sharpness lambda_N / J(r). Returns (r', lambda_N / J(r), J(r))."""
    pre = stretch.pre(V.r)
    inv_length = dr.rsqrt(dr.maximum(dr.squared_norm(pre), 1e-30))
    jacobian = inv_length * inv_length * inv_length
    return pre * inv_length, V.mask_sharpness / jacobian, jacobian


def _mask_integral(V, axis, sharpness, frame=None):
    """Integral of the unit SG G(w; axis, sharpness), or of that SG stretched into the lobe's
    isotropic frame `frame` (``_mask_in_lobe_frame``), against the node's visibility mask
    normalised to integrate to 1 (times the node's solid angle it is the integral over the
    node)."""
    if frame is None:
        return V.mask_scale * sg.sg_inner_product(axis, sharpness, V.r, V.mask_sharpness)
    r, lam, jacobian = frame
    scale = V.mask_scale * sg.sg_sphere_integral(V.mask_sharpness) * jacobian / sg.sg_sphere_integral(lam)
    return scale * sg.sg_inner_product(axis, sharpness, r, lam)


def _product_peak(axis, sharpness, frame, stretch):
    """The peak direction of the lobe G(w; axis, sharpness) stretched by `stretch`
    (``sg.WarpStretch``) times the node's visibility mask: the axis of their product in the
    lobe's isotropic frame `frame` (``_mask_in_lobe_frame``), mapped back."""
    r, lam, _ = frame
    return dr.normalize(stretch.post(dr.normalize(sharpness * axis + lam * r)))


def node_estimate(scene, si, data, rec, e, active, visibility):
    """Estimate, lower and upper bound (Color3f each) of the unoccluded light of inner node
    element e (the estimate clamped into the bound), the node's visibility (Float) and whether
    the upper bound is unbounded (Bool: the receiver is inside the node's bounding box)."""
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

    gx_stretched = [sg.stretched_sg_range(lam, lam, k, k, rec.lobe_stretch, rec.lobe_axis, V.a_b, V.beta_b)
                    for lam in rec.lobe_sharpness] if fx['diffuse_glossy'] else []
    gx_iso = [(sg.sg_at_angle(lam, delta_x + V.beta_b), sg.sg_at_angle(lam, delta_x - V.beta_b))
              for lam in rec.lobe_sharpness] if fx['glossy_glossy'] else []
    x_iso_hi, x_iso_lo = dr.maximum(rec.lobe_iso, 1.0), dr.minimum(rec.lobe_iso, 1.0)

    def add(estimate, lo, hi, on):
        nonlocal est, lo_sum, hi_sum
        est += dr.select(on, dr.clip(estimate, lo, hi), 0.0)
        lo_sum += dr.select(on, lo, 0.0)
        hi_sum += dr.select(on, hi, 0.0)

    if fx['diffuse_diffuse'] or fx['diffuse_glossy']:
        side = lambda name: [dr.gather(mi.Color3f, b[f'radiance_{name}{s}'], e, active) for s in ('_lo', '_hi')]
        (lf, hf), (lb, hb) = side('front'), side('back')
        eta = dr.gather(mi.Float, b['tri_diffuse_eta'], rep, active)
        # the members' diffuse light per steradian toward the receiver, each weighted by its
        # projected area (``tree.node_radiant_vectors``)
        projected = lambda name: [dr.maximum(dr.dot(dr.gather(mi.Vector3f, b[f'node_radiant_{name}{c}'], n, active),
                                                    -V.r), 0.0) for c in range(3)]
        Ld_omega = (mi.Color3f(projected('front')) + mi.Color3f(projected('back'))) / V.d2 \
            * transmission(dr.abs(dr.dot(V.r, normal)), eta)
        Ld_hi_omega = dr.maximum(dr.select(V.front_possible, hf * V.omega_hi_front, 0.0),
                                 dr.select(V.back_possible, hb * V.omega_hi_back, 0.0))
        Ld_lo_omega = dr.select(V.front_certain, lf * V.omega_lo_front, 0.0) + \
            dr.select(V.back_certain, lb * V.omega_lo_back, 0.0)
        if fx['diffuse_diffuse']:
            f = diffuse_w * V.cos_x
            add(Ld_omega * f, diffuse_w * V.cos_x_lo * Ld_lo_omega, diffuse_w * V.cos_x_hi * Ld_hi_omega,
                active & dr.any(rec.diffuse > 0))
        if fx['diffuse_glossy']:
            frame = _mask_in_lobe_frame(V, rec.lobe_stretch)
            for lam, mu, (lo_k, hi_k) in zip(rec.lobe_sharpness, rec.lobe_amplitude, gx_stretched):
                # the shape factor where the node holds the lobe, as a triangle takes it at the
                # lobe's peak over it: at the node's centre, on a receiver seen at grazing (whose
                # factor grows by orders of magnitude within 20 degrees of its axis) nodes of
                # 2-16 triangles brought 17-88 % more than their triangles
                mask = _mask_integral(V, rec.lobe_axis, lam, frame)
                peak = _product_peak(rec.lobe_axis, lam, frame, rec.lobe_stretch)
                mu_r = mu * held_blend(rec.lobe_shape(peak, lam, True), V.omega * mask, lam)
                add(Ld_omega * H * mu_r * mask, H * mu_r * lo_k * Ld_lo_omega, H_hi * mu_r * hi_k * Ld_hi_omega,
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
            omega_hi = dr.select(possible, dr.select(front, V.omega_hi_front, V.omega_hi_back), 0.0)
            out, out_lo, out_hi = V.outgoing(front, alpha, ggx)
            A, A_lo, A_hi = dr.select(seen, A * out, 0.0), A_lo * out_lo, A_hi * out_hi
            delta_r = sg.angle_between(V.a_b, axis)
            cone = g(mi.Float, 'cone')
            spread = V.beta_b + cone
            stretch_lo = g(mi.Float, 'stretch_lo')
            stretch_hi = dr.maximum(g(mi.Float, 'stretch_hi'), stretch_lo)      # 0 where no member has the lobe
            stretch = sg.WarpStretch.of(axis, normal, g(mi.Float, 'stretch'))
            # the merged lobe's shape factor toward the node's centre (over the part of the lobe
            # the node's mask holds) scales estimate and bound alike
            shape = shape_factor(b, s, on, axis, dr.select(front, normal, -normal), lam, alpha, ggx)
            # the members' lobes over the direction cone: stretched (glossy -> diffuse) in the
            # node's frame, which holds the members' frames turned by up to sg.frame_turn;
            # isotropic (glossy -> glossy)
            gr_lo, gr_hi = sg.stretched_sg_range(lam_lo, lam_hi, stretch_lo, stretch_hi, stretch, axis, V.a_b,
                                                 V.beta_b, cone, sg.frame_turn(axis, normal, cone, V.normal_cone))
            gi_lo, gi_hi = sg.sg_at_angle(lam_hi, delta_r + spread), sg.sg_at_angle(lam_lo, delta_r - spread)
            sums = [mi.Color3f(0.0), mi.Color3f(0.0), mi.Color3f(0.0)]

            def term(factor, estimate, lo, hi, on_t):
                for k, value in enumerate((dr.clip(estimate, lo, hi), lo, hi)):
                    sums[k] = sums[k] + dr.select(on_t, factor * value, 0.0)

            if fx['glossy_diffuse']:
                mask = V.omega * _mask_integral(V, axis, lam, _mask_in_lobe_frame(V, stretch))
                term(shape(V.r, stretch, mask), A * diffuse_w * V.cos_x * mask,
                     A_lo * diffuse_w * V.cos_x_lo * gr_lo * omega_lo, A_hi * diffuse_w * V.cos_x_hi * gr_hi * omega_hi,
                     on & dr.any(rec.diffuse > 0))
            if fx['glossy_glossy']:
                for lam_x, mu, (lo_k, hi_k), R_x in zip(rec.lobe_sharpness, rec.lobe_amplitude, gx_iso, shape_x):
                    p, lam_p, log_mu = sg.sg_product(axis, lam, rec.lobe_axis, lam_x)
                    mask = dr.exp(log_mu) * V.omega * _mask_integral(V, p, lam_p)
                    shapes = shape(V.r, None, mask) * held_blend(R_x, mask, lam_x)
                    term(shapes, A * H * mu * rec.lobe_iso * mask, A_lo * H * mu * x_iso_lo * lo_k * gi_lo * omega_lo,
                         A_hi * H_hi * mu * x_iso_hi * hi_k * gi_hi * omega_hi,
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
    (Bool: the receiver's light so far, its direct light included, is below the dark floor,
    DARK_FRACTION of the scene's typical one-bounce radiance, and ``cut_error`` > 0), a node of
    at most HIDDEN_NODE_LEAVES triangles whose shadow rays are all blocked counts as hidden, as a
    triangle does whose rays all are: 0 with no error. Without that, a receiver in the shadow of
    a reflector's own body refined every node it could see down to its triangles to prove the 0
    (the ring's far floor: about 440 elements per receiver). Taken at any receiver, the rule
    lost light where a node is partly hidden: 2.4x brute force's rel L1 on a ball beside a card.
    Taken only where the receiver had found no light at all (the estimate 0), it left the ring's
    floor in its shadow refining after the first 4e-7 of light (cuts of 400+ elements there;
    with the floor, the ring's mean cut 213 -> 193 elements, the image the same)."""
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


def record_capacity(max_cut, n_roots):
    """Entries a lane's ``CutRecord`` holds: what it visits at every level, four times its largest
    cut and 4096 more (measured on a band of 2e4 triangles: up to 5.7 times max_cut 1000 and
    7.4 times max_cut 300, where the traversal ends 8 to 10 levels above its first)."""
    return 4 * (max(max_cut, n_roots) + 1) + 4096


@dataclass
class CutRecord:
    """Where ``tree_radiance`` writes what each lane visits, to recover its cut (``selected``).

    Lane k writes its visited elements to ids[k cap : k cap + size[k]] (at most cap of them), each
    with the levels (``LEVELS``) whose cut holds it, lo | hi << 8 for levels lo .. hi - 1, in
    `levels`; `level` is the level the lane's image took, `scale` the estimate its thresholds
    were taken against at the end (its light, mean over RGB, plus its direct light, at least
    the dark floor)."""
    ids: mi.UInt32
    levels: mi.UInt32
    size: mi.UInt32
    level: mi.UInt32
    scale: mi.Float
    cap: int

    @classmethod
    def empty(cls, lanes, cap):
        return cls(dr.zeros(mi.UInt32, lanes * cap), dr.zeros(mi.UInt32, lanes * cap), dr.zeros(mi.UInt32, lanes),
                   dr.zeros(mi.UInt32, lanes), dr.zeros(mi.Float, lanes), cap)

    def selected(self):
        """(ids (lanes, width) uint32, counts (lanes,), levels (lanes,), scales (lanes,), lost):
        each lane's cut, its first counts[k] entries (in traversal order; then padding, as wide
        as the largest cut), the level it took and its estimate. A lane that visited more than
        cap elements lost some and gets no cut (count 0); `lost` is how many did."""
        dr.eval(self.ids, self.levels, self.size, self.level, self.scale)
        ids = self.ids.numpy().reshape(-1, self.cap)
        levels = self.levels.numpy().reshape(-1, self.cap)
        size, level = self.size.numpy(), self.level.numpy()[:, None]
        overflowed = size > self.cap
        keep = ((np.arange(self.cap)[None, :] < size[:, None]) & ((levels & 0xFF) <= level) & (level < (levels >> 8))
                & ~overflowed[:, None])
        counts = keep.sum(axis=1)
        rows, cols = np.nonzero(keep)
        out = np.zeros((len(size), max(1, counts.max(initial=0))), np.uint32)
        out[rows, np.cumsum(keep, axis=1, dtype=np.int32)[rows, cols] - 1] = ids[rows, cols]
        return out, counts, level[:, 0].astype(np.uint32), self.scale.numpy(), int(overflowed.sum())


def tree_radiance(scene, si, data, rec, L, leaf, active, cut_error, max_cut, visibility, direct, record=None):
    """Add to L (Color3f, the loose triangles' light) the light of a cut through every tree.

    leaf(t, active) -> Color3f is the exact light of triangle t. Returns (L, elements in the cut).
    direct (Float): the receivers' direct light (``direct_estimate``; 0 where the image holds only
    the one-bounce light), added to the running estimate in the threshold. With a
    ``CutRecord``, each lane also writes what it visits there.

    The cuts of all LEVELS levels are selected in one depth-first traversal (see the module's
    docstring). Per lane: the level it refines at (``cur``, never lowered), and per level the light
    and element count of the cut so far and the number of pending subtrees inside that level's cut
    region. Each element carries ``q``, the levels at which all its ancestors are refined (LEVELS
    at a root); a pending child whose q is at most ``cur`` lies inside an element accepted there
    and is skipped unseen.

    The path is kept in bits: a bit per depth (UInt32: trees up to 32 levels, 4e9 triangles)
    records that the other child of the path's node at that depth is still to be visited (and
    which one it is); going back up follows parent pointers; the pending child's q is packed into
    4 UInt32 (``_store``). A pending child's estimate is computed again when it is visited. Each
    step traces the leaf code once and the node code twice, which keeps the kernel (and its
    compile time) small.
    """
    b = data.buffers
    n_roots = dr.opaque(mi.UInt32, data.n_roots)
    N = data.n_triangles
    lane = dr.arange(mi.UInt32, dr.width(rec.p))
    zero = dr.select(active, mi.UInt32(0), mi.UInt32(0))
    top = mi.UInt32(LEVELS - 1)
    dark = dr.opaque(mi.Float, DARK_FRACTION * data.radiance_scale)
    power = _grid_power(cut_error)

    def nothing_yet(L_est):
        """Where the receiver's light so far, its direct light included, is below the dark floor
        (``_estimate_and_error``'s take_hidden)."""
        return (cut_error > 0) & (_mean(L_est) + direct <= dark)

    def estimate(e, act, L_est):
        return _estimate_and_error(scene, si, data, rec, e, act, visibility, nothing_yet(L_est))

    def element(e, act, L_est):
        return _element(scene, si, data, rec, e, act, leaf, visibility, nothing_yet(L_est))

    def take(cuts, e, v, lo, hi, cur, written, act):
        """Element e (light v) is in the cut of levels lo .. hi - 1: add it to those at or above
        cur, and write it into the lane's record. Returns (cuts, written)."""
        Ls, counts = cuts
        for j in range(LEVELS):
            on = act & (cur <= j) & (lo <= j) & (hi > j)
            Ls[j] = Ls[j] + dr.select(on, v, 0.0)
            counts[j] = counts[j] + dr.select(on, 1.0, 0.0)
        if record is not None:
            k = mi.UInt32(written)
            slot = lane * record.cap + k
            dr.scatter(record.ids, e, slot, act & (k < record.cap))
            dr.scatter(record.levels, lo | (hi << 8), slot, act & (k < record.cap))
        return (Ls, counts), written + dr.select(act, 1.0, 0.0)

    def child(e, which, act):
        n = e - N
        return dr.select(which, dr.gather(mi.UInt32, b['node_right'], n, act),
                         dr.gather(mi.UInt32, b['node_left'], n, act))

    def roots_body(r, total):
        root = dr.gather(mi.UInt32, b['roots'], r, active)
        return r + 1, total + estimate(root, active, total)[0]
    _, L_est = dr.while_loop((mi.UInt32(0), L), lambda r, *_: active & (r < n_roots), roots_body)

    def tree_body(r, cuts, pend, cur, written, L_est, words):
        later_roots = mi.Float(n_roots - r - 1)        # each will add at least one element to every cut

        def children(e, refine, q, cuts, cur, written, L_est):
            """Evaluate both children of e (refined at levels below q; a 2-step loop, so the leaf
            and node code is traced once): leaves go straight into the cuts; returns (child, value,
            error) of each."""
            def body(k, c, cv, ce, cuts, written, L_est):
                kid = child(e, k == 1, refine)
                v, err = element(kid, refine, L_est)
                cuts, written = take(cuts, kid, v, zero, q, cur, written, refine & (kid < N))
                first = k == 0
                c = [dr.select(first, kid, c[0]), dr.select(first, c[1], kid)]
                cv = [dr.select(first, v, cv[0]), dr.select(first, cv[1], v)]
                ce = [dr.select(first, err, ce[0]), dr.select(first, ce[1], err)]
                return k + 1, c, cv, ce, cuts, written, L_est + dr.select(refine, v, 0.0)
            state = (mi.UInt32(0), [zero, zero], [mi.Color3f(0.0)] * 2, [mi.Float(0.0)] * 2, cuts, written, L_est)
            return dr.while_loop(state, lambda k, *rest: refine & (k < 2), body, label='sgreflect_cut_children')[1:]

        def step(e, v, err, known, q_up, depth, pending, second, done, cuts, pend, cur, written, L_est, words):
            on = active & ~done
            need = on & ~known & (q_up > cur)       # a pending child (or the root) just reached: estimate it
            v_new, err_new = estimate(e, need, L_est)
            v, err = dr.select(need, v_new, v), dr.select(need, err_new, err)
            q = dr.minimum(_levels_refined(err, dr.maximum(_mean(L_est) + direct, dark), cut_error, power), q_up)
            # refining e turns one element into at least two: where the current level's cut has no
            # room for that, go up to the lowest level that has (the top one refines no further)
            counts = cuts[1]
            fits = [c + p + later_roots + 2.0 <= max_cut for c, p in zip(counts, pend)]
            higher = top
            for j in reversed(range(LEVELS - 1)):
                higher = dr.select((j > cur) & fits[j], mi.UInt32(j), higher)
            cur = dr.select(on & (q_up > cur) & (q > cur) & ~_pick(fits, cur), higher, cur)
            seen = on & (q_up > cur)
            refine = seen & (q > cur) & _pick(fits, cur)
            q = dr.select(refine, q, dr.minimum(q, cur))
            cuts, written = take(cuts, e, v, q, q_up, cur, written, seen & (dr.maximum(q, cur) < q_up))
            L_est -= dr.select(refine, v, 0.0)
            kids, vals, errs, cuts, written, L_est = children(e, refine, q, cuts, cur, written, L_est)
            inner = [refine & (c >= N) for c in kids]
            # go down to the inner child with the larger error; the other one waits
            both = inner[0] & inner[1]
            take_right = (both & (errs[1] > errs[0])) | (~inner[0] & inner[1])
            down = inner[0] | inner[1]
            words = _store(words, depth, q, both)
            pend = [p + dr.select(both & (q > j), 1.0, 0.0) for j, p in enumerate(pend)]
            bit = mi.UInt32(1) << depth
            pending = dr.select(both, pending | bit, pending)
            second = dr.select(both, dr.select(take_right, second & ~bit, second | bit), second)
            e = dr.select(down, dr.select(take_right, kids[1], kids[0]), e)
            v = dr.select(down, dr.select(take_right, vals[1], vals[0]), v)
            err = dr.select(down, dr.select(take_right, errs[1], errs[0]), err)
            q_up = dr.select(down, q, q_up)
            depth = dr.select(down, depth + 1, depth)

            # otherwise go back up to the deepest depth with a pending child, and take it
            up = on & ~down
            done |= up & (pending == 0)
            up &= pending != 0
            target = 31 - dr.lzcnt(pending)

            def climb(e, depth):
                return dr.gather(mi.UInt32, b['node_parent'], e - N, up), depth - 1
            e, depth = dr.while_loop((e, depth), lambda e, depth: up & (depth > target), climb,
                                     label='sgreflect_cut_climb')
            bit = mi.UInt32(1) << target
            e = dr.select(up, child(e, (second & bit) != 0, up), e)
            pending = dr.select(up, pending & ~bit, pending)
            depth = dr.select(up, target + 1, depth)
            q_up = dr.select(up, _load(words, target), q_up)
            pend = [p - dr.select(up & (q_up > j), 1.0, 0.0) for j, p in enumerate(pend)]
            return e, v, err, ~up, q_up, depth, pending, second, done, cuts, pend, cur, written, L_est, words

        root = dr.gather(mi.UInt32, b['roots'], r, active)
        state = dr.while_loop((root, mi.Color3f(0.0), mi.Float(0.0), ~active, mi.UInt32(LEVELS), zero, zero, zero,
                               ~active, cuts, pend, cur, written, L_est, words),
                              lambda *s: active & ~s[8], step, label='sgreflect_cut')
        return (r + 1, *state[9:])

    cuts = ([mi.Color3f(0.0)] * LEVELS, [mi.Float(0.0)] * LEVELS)
    state = (mi.UInt32(0), cuts, [mi.Float(0.0)] * LEVELS, zero, mi.Float(0.0), L_est, [zero] * 4)
    _, (Ls, counts), _, cur, written, *_ = dr.while_loop(state, lambda r, *_: active & (r < n_roots), tree_body,
                                                         label="sgreflect_trees")
    L = L + _pick(Ls, cur)
    if record is not None:
        dr.scatter(record.size, mi.UInt32(written), lane, active)
        dr.scatter(record.level, cur, lane, active)
        dr.scatter(record.scale, dr.maximum(_mean(L) + direct, dark), lane, active)
    return L, _pick(counts, cur)


@dataclass
class SharedCuts:
    """Cuts selected at other receivers (the cut points of ``cut_points``), merged per lane.

    ids: cut point k's elements at ids[k cap : k cap + size[k]], sorted by their first leaf
    position (``tree.leaf_spans``); size: their counts; level and scale: the level (``LEVELS``)
    each cut point's image took and the estimate its thresholds were taken against
    (``CutRecord``); rows: three UInt32 per lane, the cut points it merges."""
    ids: mi.UInt32
    size: mi.UInt32
    level: mi.UInt32
    scale: mi.Float
    cap: int
    rows: list


#: A merged cut refines, at its own receiver, a node whose error bound exceeds this many times
#: the threshold of the coarsest level its three cut points took (``merged_cut_radiance``). 64
#: (six levels) catches the merges that go wrong and few others: at 24 x 24 a Beckmann floor
#: under a panel standing on it, whose mirror image moves several pixels between cut points,
#: has its bad merges at 1e2 - 1e5 thresholds (rel L1 against the path tracer 0.074 unrefined,
#: 0.054 at 64, 0.051 at 4 = a cut of its own per pixel), while the glossy ring's near field,
#: whose bounds are loose where its estimates are good, refines at 4 in 24 % of its merged
#: pixels (11 % more elements evaluated), at 64 in 11 % (1.2 % more).
MERGE_SLACK = 64.0


def merged_cut_radiance(scene, si, data, rec, L, leaf, active, visibility, shared, cut_error, max_cut):
    """Add to L the light of the finest common refinement of three cuts, evaluated at each lane's
    own receiver and refined where it is too coarse for it. Returns (L, elements evaluated).

    Each cut partitions the trees' leaf positions into intervals (one per element). Walking the
    three sorted lists together, the three current elements all hold the next position and are
    nested (they lie on one path of the tree): the smallest of them is the next piece of the
    common refinement, and every list whose current element ends where it ends moves on. A node
    any of the three cuts refines is thus refined here too.

    The three cuts were selected at other receivers: where a glossy receiver's lobe falls on a
    part of the reflector that the corners' lobes missed, its own cut would refine there what
    none of the three needed. So a node of the merge whose error bound at this receiver exceeds
    MERGE_SLACK times the threshold of the coarsest level the three took (``_threshold``, against
    the mean of their estimates, ``CutRecord.scale``) is replaced by its subtree, traversed depth
    first (down to the left child, on to the right sibling, up by parent pointers) and refined
    until every node holds that bound; at most max_cut elements more per receiver."""
    b = data.buffers
    N = data.n_triangles
    begin = [r * shared.cap for r in shared.rows]
    end = [p + dr.gather(mi.UInt32, shared.size, r, active) for p, r in zip(begin, shared.rows)]
    corners = lambda T, values: [dr.gather(T, values, r, active) for r in shared.rows]
    l0, l1, l2 = corners(mi.UInt32, shared.level)
    level = dr.maximum(dr.maximum(l0, l1), l2)
    scale = sum(corners(mi.Float, shared.scale)) * (1.0 / 3.0)
    threshold = _threshold(level, cut_error, _grid_power(cut_error)) * scale
    node = lambda name, e, act: dr.gather(mi.UInt32, b[name], e - N, act)

    def current(ptr, k, act):
        """(element, its first and last leaf position) at list k's position ptr."""
        on = act & (ptr < end[k])
        e = dr.gather(mi.UInt32, shared.ids, ptr, on)
        return e, dr.gather(mi.UInt32, b['elem_first_leaf'], e, on), dr.gather(mi.UInt32, b['elem_last_leaf'], e, on)

    def body(ptr, e, first, last, L, count, cur, par, top, sub, extra):
        # cur: the element evaluated now; inside the subtree of a refined merged element top
        # (sub), par is its parent, and extra counts the elements evaluated there
        span = [lk - fk for fk, lk in zip(first, last)]
        pick_0 = (span[0] <= span[1]) & (span[0] <= span[2])
        pick_1 = ~pick_0 & (span[1] <= span[2])
        pick = dr.select(pick_0, e[0], dr.select(pick_1, e[1], e[2]))
        pick_last = dr.select(pick_0, last[0], dr.select(pick_1, last[1], last[2]))
        cur, top = dr.select(sub, cur, pick), dr.select(sub, top, pick)
        v, err = _element(scene, si, data, rec, cur, active, leaf, visibility, mi.Bool(False))
        extra += dr.select(sub, 1.0, 0.0)
        refine = active & (cur >= N) & (err > MERGE_SLACK * threshold) & (extra + 2.0 <= max_cut)
        L += dr.select(refine, 0.0, v)
        # down to the left child of a refined node; from an accepted one inside a refined merged
        # element on to the next: its right sibling, or up to where there is one
        par = dr.select(refine, cur, par)
        cur = dr.select(refine, node('node_left', cur, active & refine), cur)
        up = active & sub & ~refine

        def climb(cur, par):
            return par, node('node_parent', par, up)
        cur, par = dr.while_loop((cur, par), lambda cur, par: up & (cur != top) &
                                 (cur == node('node_right', par, up & (cur != top))), climb,
                                 label='sgreflect_merged_refine_climb')
        finished = up & (cur == top)
        cur = dr.select(up & ~finished, node('node_right', par, up & ~finished), cur)
        sub = refine | (sub & ~finished)
        ptr, e, first, last = list(ptr), list(e), list(first), list(last)
        for k in range(3):
            move = ~sub & (last[k] == pick_last)
            ptr[k] = dr.select(move, ptr[k] + 1, ptr[k])
            nxt = current(ptr[k], k, active & move)
            e[k], first[k], last[k] = (dr.select(move, a, c) for a, c in zip(nxt, (e[k], first[k], last[k])))
        return ptr, e, first, last, L, count + 1.0, cur, par, top, sub, extra

    heads = [current(begin[k], k, active) for k in range(3)]
    zero = mi.UInt32(0)
    state = (begin, *[[h[i] for h in heads] for i in range(3)], L, mi.Float(0.0), zero, zero, zero, mi.Bool(False),
             mi.Float(0.0))
    going = lambda ptr, *rest: active & (ptr[0] < end[0]) & (ptr[1] < end[1]) & (ptr[2] < end[2])
    _, _, _, _, L, count, *_ = dr.while_loop(state, going, body, label='sgreflect_merged_cut')
    return L, count
