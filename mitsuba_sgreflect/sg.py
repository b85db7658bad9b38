"""Spherical-Gaussian (SG) algebra on Dr.Jit types (ALGORITHM.md §2).

Convention: G(w; p, lam, mu) = mu * exp(lam * (w.p - 1)) with unit axis ``p``, sharpness ``lam >= 0``
(1/rad^2; the lobe's per-axis standard deviation is about 1/sqrt(lam) rad) and amplitude ``mu``.
All directions are unit vectors pointing *away* from the surface point (towards the light, the
viewer or the reflector). Unless stated otherwise the functions return *unit-amplitude* quantities;
amplitudes are multiplied (or their logs added) by the caller.

Every function is generic over precision: pass ``mi.Float``/``mi.Vector3f`` or
``mi.Float64``/``mi.Vector3d`` (or the plain Dr.Jit types) and the result has the same precision.
There is no data-dependent Python control flow (only ``dr.select``), so everything can be traced
inside symbolic loops and kernels. ``ndf_lobes`` is numpy (it runs once per material).

Microfacet ``distribution`` arguments take ``'beckmann'`` or ``'ggx'`` (a Python str, resolved at
trace time) or a float array of 0/1 "is GGX" flags (e.g. the ``'ggx'`` column of
``materials.material_table``), which blends the two formulas per lane.
"""
from dataclasses import dataclass
import functools
import itertools
import math

import drjit as dr
import numpy as np

#: Smallest |cos| used in the warp's 1/(4|cos|) (ALGORITHM.md §2.7).
WARP_MIN_COS = 1e-4
#: A product lobe with sharpness below this is treated as constant (its axis is then ``axis1``).
PRODUCT_MIN_SHARPNESS = 1e-6
#: |z| below which phi1/expm1 use their Taylor series (degree 12, exact to about 1e-16).
_SERIES_RADIUS = 0.35
_SERIES_DEGREE = 13


def _ggx_weight(distribution):
    """1.0 for 'ggx', 0.0 for 'beckmann', or the given 0/1 float array unchanged."""
    if isinstance(distribution, str):
        d = distribution.lower()
        if d not in ("ggx", "beckmann"):
            raise ValueError(f"unknown microfacet distribution {distribution!r}")
        return 1.0 if d == "ggx" else 0.0
    return distribution


def phi1(z):
    """phi1(z) = expm1(z)/z with phi1(0) = 1, accurate for all z (series for |z| < 0.35)."""
    small = dr.abs(z) < _SERIES_RADIUS
    zs = dr.select(small, z, 0.0)
    series = 1.0
    for k in range(_SERIES_DEGREE, 1, -1):
        series = 1.0 + zs * (1.0 / k) * series
    direct = (dr.exp(z) - 1.0) / dr.select(small, 1.0, z)
    return dr.select(small, series, direct)


def expm1_stable(z):
    """exp(z) - 1 without cancellation near 0 (Dr.Jit 1.5 has no expm1)."""
    return z * phi1(z)


def reflect(d, n):
    """Mirror ``d`` about ``n``: 2(d.n)n - d (both pointing away from the surface)."""
    return 2.0 * dr.dot(d, n) * n - d


def angle_between(u, v):
    """Angle (rad) between unit vectors, accurate near 0 and pi."""
    return dr.atan2(dr.norm(dr.cross(u, v)), dr.dot(u, v))


def sg_eval(w, axis, sharpness):
    """Unit-amplitude SG value exp(-lam * |w - p|^2 / 2) = exp(lam (w.p - 1)), stable form of §2.1."""
    return dr.exp(-0.5 * sharpness * dr.squared_norm(w - axis))


def sg_product(axis1, sharp1, axis2, sharp2):
    """Product of two unit-amplitude SGs, §2.2: returns ``(axis, sharpness, log_amplitude)``.

    G(w; p1, l1) G(w; p2, l2) = exp(log_amplitude) G(w; p, l), l = |l1 p1 + l2 p2|, p = (l1 p1 + l2 p2)/l,
    log_amplitude = l - l1 - l2 <= 0, evaluated without cancellation as
    -2 lmin (1 - cos g) / (1 + r + l/lmax), r = lmin/lmax, 1 - cos g = |p1 - p2|^2 / 2.
    If l < PRODUCT_MIN_SHARPNESS the product is (numerically) constant and ``axis = axis1``.
    """
    v = sharp1 * axis1 + sharp2 * axis2
    sharp = dr.norm(v)
    lmin = dr.minimum(sharp1, sharp2)
    lmax = dr.maximum(sharp1, sharp2)
    has_max = lmax > 0.0
    lmax_safe = dr.select(has_max, lmax, 1.0)
    r = dr.select(has_max, lmin / lmax_safe, 0.0)
    one_minus_cos = 0.5 * dr.squared_norm(axis1 - axis2)
    denom = 1.0 + r + dr.select(has_max, sharp / lmax_safe, 1.0)
    log_amp = -2.0 * lmin * one_minus_cos / denom
    valid = sharp >= PRODUCT_MIN_SHARPNESS
    axis = dr.select(valid, v / dr.select(valid, sharp, 1.0), axis1)
    return axis, sharp, log_amp


def sg_sphere_integral(sharpness):
    """Integral of a unit-amplitude SG over the sphere, §2.3: 4 pi phi1(-2 lam) = 2 pi (1 - e^{-2 lam})/lam.

    Exact 4 pi at lam = 0, tends to 2 pi/lam for large lam. Unit: steradians.
    """
    return (4.0 * math.pi) * phi1(-2.0 * sharpness)


def sg_inner_product(axis1, sharp1, axis2, sharp2):
    """Integral over the sphere of G(w; p1, l1) G(w; p2, l2) (unit amplitudes), §2.4, overflow-free."""
    _, sharp, log_amp = sg_product(axis1, sharp1, axis2, sharp2)
    return dr.exp(log_amp) * sg_sphere_integral(sharp)


def warp_ndf_lobe(direction, normal, ndf_sharpness):
    """Warp an NDF lobe centred on ``normal`` (half-vector domain) into the light-direction domain, §2.7.

    ``direction`` is the fixed direction of the pair (the view direction o at a receiver, or the light
    direction at a reflector). Returns ``(axis, sharpness)``: axis = reflect(direction, normal),
    sharpness = ndf_sharpness / (4 max(|direction.normal|, 1e-4)); the amplitude is unchanged.
    """
    cos = dr.dot(direction, normal)
    axis = 2.0 * cos * normal - direction
    return axis, ndf_sharpness / (4.0 * dr.maximum(dr.abs(cos), WARP_MIN_COS))


#: Smallest cosine of the fixed direction the stretch of a warped lobe follows (``WarpStretch``;
#: the energy tables of ``lobe_energy`` start there too).
STRETCH_MIN_COS = 0.02


@dataclass
class WarpStretch:
    """The anisotropy of a warped NDF lobe (§2.7; Xu et al. 2013): reflecting the half vector about
    the normal spreads it by 2 in the plane of incidence but by 2 cos across it, so the lobe of
    sharpness lambda_w = lambda_d / (4 cos) is lambda_w s^2 along t (in that plane, across the
    axis) and lambda_w / s^2 along b (across the plane), s = sqrt(cos). It is written as the
    isotropic SG G(w'; p, lambda_w) of w' = M^-1 w / |M^-1 w|, times the Jacobian |M^-1 w|^-3,
    with M^-1 = p p^T + s t t^T + b b^T / s (determinant 1): the same peak and the same integral
    over the sphere, and, as a linear map keeps great circles, its integral over a spherical
    triangle is the isotropic SG's over the triangle of the mapped vertices (as with linearly
    transformed cosines). s = 1 (or t = b = 0) is the isotropic lobe.

    t, b: unit (world space; 0 where the plane of incidence is undefined); s: Float in (0, 1]."""
    t: object
    b: object
    s: object

    @classmethod
    def of(cls, axis, normal, s):
        """The stretch s of a lobe around `axis` warped at a surface of `normal` (Vector3f,
        Vector3f, Float; s = sqrt(cos) of the fixed direction, clipped to STRETCH_MIN_COS, for
        the plain warp)."""
        across = dr.cross(normal, axis)
        length = dr.norm(across)
        b = dr.select(length > 1e-6, across / dr.maximum(length, 1e-6), 0.0)
        return cls(t=dr.cross(b, axis), b=b, s=dr.select(s > 0, s, 1.0))     # 0: no lobe

    def pre(self, v):
        """M^-1 v (the lobe's isotropic frame) for vectors v of the type of t and b."""
        return self._scaled(v, type(v.x)(self.s))

    def post(self, v):
        """M v: a direction of the isotropic frame back in the lobe's."""
        return self._scaled(v, 1.0 / type(v.x)(self.s))

    def _scaled(self, v, s):
        """v scaled by s along t and by 1/s along b."""
        t, b = type(v)(self.t), type(v)(self.b)
        return v + (s - 1.0) * dr.dot(v, t) * t + (1.0 / s - 1.0) * dr.dot(v, b) * b


def frame_turn(axis, normal, axis_turn, normal_turn):
    """Largest angle (rad) by which the frame vectors t, b of ``WarpStretch.of(axis', normal')``
    differ from those of ``WarpStretch.of(axis, normal)`` for any axis' within `axis_turn` of
    `axis` and normal' within `normal_turn` of `normal` (pi where no bound holds).

    b is the pole of the great circle through the normal and the axis, gamma apart: moving one of
    them by eps turns that circle about the other by at most asin(sin eps / sin gamma') (the law of
    sines), gamma' the smallest separation on the way; t = b x axis turns by at most as much as
    the chords of b's and the axis's turns add up to."""
    gamma = angle_between(axis, normal)
    reach = axis_turn + normal_turn
    sin_min = dr.minimum(dr.sin(gamma - reach), dr.sin(gamma + reach))
    valid = (gamma - reach > 0) & (gamma + reach < dr.pi)
    r_n = dr.sin(normal_turn) / dr.maximum(sin_min, 1e-30)
    r_p = dr.sin(axis_turn) / dr.maximum(sin_min, 1e-30)
    valid &= (r_n < 1) & (r_p < 1)
    turn_b = dr.asin(dr.minimum(r_n, 1.0)) + dr.asin(dr.minimum(r_p, 1.0))
    chord = dr.sin(0.5 * turn_b) + dr.sin(0.5 * axis_turn)
    return dr.select(valid & (chord < 1), 2.0 * dr.asin(dr.minimum(chord, 1.0)), dr.pi)


def stretched_sg_log(w, axis, sharpness, stretch):
    """log of the unit SG of `sharpness` around `axis`, stretched by `stretch` (``WarpStretch``;
    None: isotropic), toward the unit direction w: lambda (w'.p - 1) - 3 log |M^-1 w|."""
    if stretch is None:
        return sharpness * (dr.dot(w, axis) - 1.0)
    pre = stretch.pre(w)
    length = dr.maximum(dr.norm(pre), 1e-30)
    return sharpness * (dr.dot(pre, axis) / length - 1.0) - 3.0 * dr.log(length)


def sg_at_angle(sharpness, angle):
    """exp(lambda (cos angle - 1)) in the cancellation-free form exp(-2 lambda sin^2(angle/2));
    angle (rad) clipped to [0, pi]."""
    s = dr.sin(0.5 * dr.clip(angle, 0.0, dr.pi))
    return dr.exp(-2.0 * sharpness * s * s)


def stretched_sg_max(sharpness, s, angle):
    """Largest value of a unit SG of `sharpness` stretched by s (``WarpStretch``, peak 1) over the
    directions at least `angle` (rad) from its axis, in any azimuth: an upper bound that is exact.

    At a given angle theta < pi/2 the lobe is largest along t, where at the mapped angle theta_t
    (tan theta_t = s tan theta) it is exp(lambda (u - 1)) (1 + k (1 - u^2))^(3/2), u = cos theta_t,
    k = 1/s^2 - 1: log-concave in u, with its maximum at u* = 2 lambda (1 + k) / (3k +
    sqrt(9k^2 + 4 lambda^2 k (1 + k))), so the maximum beyond `angle` is there or at `angle`'s own
    u (the Jacobian lets a broad lobe peak off its axis). Beyond pi/2 the lobe is at most
    exp(lambda (cos theta_b - 1)) / N_t^3 (tan theta_b = tan theta / s, N_t^2 = cos^2 + s^2 sin^2),
    which falls with theta. Both fall as lambda or s grow (nodes bound with their smallest)."""
    angle = dr.clip(angle, 0.0, dr.pi)
    sin_a, cos_a = dr.maximum(dr.sin(angle), 0.0), dr.cos(angle)     # sin(float(pi)) < 0
    k = 1.0 / (s * s) - 1.0
    root = dr.sqrt(9.0 * k * k + 4.0 * sharpness * sharpness * k * (1.0 + k))
    u_peak = 2.0 * sharpness * (1.0 + k) / dr.maximum(3.0 * k + root, 1e-30)
    theta_t = dr.atan2(s * sin_a, cos_a)
    u_at = dr.cos(theta_t)
    off_axis = u_peak < u_at
    u = dr.select(off_axis, u_peak, u_at)
    sin2 = dr.select(off_axis, 1.0 - u * u, dr.square(dr.sin(theta_t)))
    jacobian = 1.0 + k * sin2
    front = dr.select(off_axis, dr.exp(sharpness * (u - 1.0)), sg_at_angle(sharpness, theta_t)) \
        * jacobian * dr.sqrt(jacobian)
    inv_n_t = dr.rsqrt(cos_a * cos_a + s * s * sin_a * sin_a)
    behind = sg_at_angle(sharpness, dr.atan2(sin_a / s, cos_a)) * inv_n_t * inv_n_t * inv_n_t
    return dr.select(angle < 0.5 * dr.pi, front, behind)


def stretched_sg_min(sharpness, s, angle):
    """Smallest value of a unit SG of `sharpness` stretched by s (``WarpStretch``) over the
    directions at most `angle` (rad) from its axis, in any azimuth: a lower bound, exact up to pi/2.

    Up to pi/2 the lobe is smallest along b, at the mapped angle theta_b (tan theta_b = tan theta
    / s): exp(lambda (cos theta_b - 1)) (1 - (1 - s^2) sin^2 theta_b)^(3/2), falling with theta;
    beyond, at least exp(lambda (cos theta_t - 1)) s^3 (tan theta_t = s tan theta). Both fall as
    lambda grows and as s shrinks (nodes bound with their largest lambda and smallest s)."""
    angle = dr.clip(angle, 0.0, dr.pi)
    sin_a, cos_a = dr.maximum(dr.sin(angle), 0.0), dr.cos(angle)     # sin(float(pi)) < 0
    theta_b = dr.atan2(sin_a / s, cos_a)
    jacobian = 1.0 - (1.0 - s * s) * dr.square(dr.sin(theta_b))
    front = sg_at_angle(sharpness, theta_b) * jacobian * dr.sqrt(jacobian)
    behind = sg_at_angle(sharpness, dr.atan2(s * sin_a, cos_a)) * s * s * s
    return dr.select(angle <= 0.5 * dr.pi, front, behind)


def _dot_range(cone_axis, cone_angle, x, turn):
    """(lowest, highest) angle (rad) between a direction within `cone_angle` of `cone_axis` and a
    unit vector within `turn` of x."""
    angle = angle_between(cone_axis, x)
    return dr.maximum(angle - cone_angle - turn, 0.0), dr.minimum(angle + cone_angle + turn, dr.pi)


def _square_range(angles):
    """(lowest, highest) cos^2 over an angle range (rad) within [0, pi]."""
    lo, hi = angles
    c_lo, c_hi = dr.square(dr.cos(lo)), dr.square(dr.cos(hi))
    across = (lo <= 0.5 * dr.pi) & (hi >= 0.5 * dr.pi)
    return dr.select(across, 0.0, dr.minimum(c_lo, c_hi)), dr.maximum(c_lo, c_hi)


def _sin2_max(angles):
    """Highest sin^2 over an angle range (rad) within [0, pi]."""
    lo, hi = angles
    across = (lo <= 0.5 * dr.pi) & (hi >= 0.5 * dr.pi)
    return dr.select(across, 1.0, dr.maximum(dr.square(dr.sin(lo)), dr.square(dr.sin(hi))))


def _convex_range(c1, c2, q_lo, q_hi):
    """(lowest, highest) of c1 q + c2 / q over q in [q_lo, q_hi] (c1, c2 >= 0, q_lo > 0): convex in q,
    lowest at sqrt(c2 / c1) clipped into the range, highest at an end."""
    f = lambda q: c1 * q + c2 / q
    q_min = dr.clip(dr.sqrt(c2 / dr.maximum(c1, 1e-30)), q_lo, q_hi)
    return f(q_min), dr.maximum(f(q_lo), f(q_hi))


def stretched_sg_range(sharpness_lo, sharpness_hi, s_lo, s_hi, stretch, axis, cone_axis, cone_angle,
                       turn_axis=0.0, turn_frame=0.0):
    """(lowest, highest) value of a unit SG stretched as ``WarpStretch`` `stretch` (frame t, b around
    `axis`) over the directions within `cone_angle` (rad) of `cone_axis`, for every such lobe whose
    sharpness lies in [sharpness_lo, sharpness_hi], stretch in [s_lo, s_hi] (within (0, 1]), axis
    within `turn_axis` of `axis` and frame vectors t, b within `turn_frame` of the given ones.

    ``stretched_sg_max`` / ``_min`` bound the lobe at a range of angles from its axis in any
    azimuth, which a narrow cone across the stretch does not need: there the lobe is up to
    (1/s)^3 apart between azimuths. The range returned lies within both that bound and this
    one: with w = u p + v t + z b and q = s^2, the lobe is
    exp(lambda (u / L - 1)) / L^3, L^2 = |M^-1 w|^2 = u^2 + q v^2 + z^2 / q = 1 + (q - 1) v^2 +
    (1/q - 1) z^2, and u, v^2, z^2 range over the cone as the angles between it and p, t, b do:
    both forms of L^2 - 1 are bounded by their terms' ranges (each convex in q), the tighter of
    the two is taken, and L^2 lies within [q_lo, 1/q_lo] whatever w is. The bound tightens to the
    lobe's value as the cone and the turns shrink. 1 - u / L is formed from the half-angle's
    sine, so sharp lobes near their axis keep their precision. Where the frame is undefined
    (t = b = 0) the lobe is isotropic (L = 1) with turn_frame 0, and the members' frames may be
    any with turn_frame > 0."""
    q_lo, q_hi = s_lo * s_lo, s_hi * s_hi
    framed = dr.squared_norm(stretch.b) > 0
    unknown = ~framed & (turn_frame > 0)        # the members' frames may be any
    u_angles = _dot_range(cone_axis, cone_angle, axis, turn_axis)
    v2_lo, v2_hi = _square_range(_dot_range(cone_axis, cone_angle, stretch.t, turn_frame))
    z2_lo, z2_hi = _square_range(_dot_range(cone_axis, cone_angle, stretch.b, turn_frame))
    v2_lo, z2_lo = dr.select(unknown, 0.0, v2_lo), dr.select(unknown, 0.0, z2_lo)
    v2_hi, z2_hi = dr.select(unknown, 1.0, v2_hi), dr.select(unknown, 1.0, z2_hi)
    sin2_hi = _sin2_max(u_angles)
    sin2_lo = 1.0 - _square_range(u_angles)[1]
    # L^2 - 1 from the first form (u^2 - 1 = -sin^2) and from the second
    a_lo, a_hi = _convex_range(v2_lo, z2_lo, q_lo, q_hi), _convex_range(v2_hi, z2_hi, q_lo, q_hi)
    b_lo = _convex_range(v2_hi, z2_lo, q_lo, q_hi)[0] - v2_hi - z2_lo
    b_hi = _convex_range(v2_lo, z2_hi, q_lo, q_hi)[1] - v2_lo - z2_hi
    m_lo = dr.maximum(dr.maximum(a_lo[0] - sin2_hi, b_lo), q_lo - 1.0)
    m_hi = dr.minimum(dr.minimum(a_hi[1] - sin2_lo, b_hi), 1.0 / q_lo - 1.0)
    isotropic = ~framed & ~unknown
    m_lo, m_hi = dr.select(isotropic, 0.0, m_lo), dr.select(isotropic, 0.0, dr.maximum(m_hi, m_lo))
    L_lo, L_hi = dr.sqrt(1.0 + m_lo), dr.sqrt(1.0 + m_hi)
    # 1 - u / L at its lowest (u highest, L lowest) and highest, with L - 1 = m / (L + 1)
    u_hi, u_lo = dr.cos(u_angles[0]), dr.cos(u_angles[1])
    one_minus_u_hi = 2.0 * dr.square(dr.sin(0.5 * u_angles[0]))
    one_minus_u_lo = 2.0 * dr.square(dr.sin(0.5 * u_angles[1]))
    gap_lo = dr.select(u_hi >= 0, (m_lo / (L_lo + 1.0) + one_minus_u_hi) / L_lo, 1.0 - u_hi / L_hi)
    gap_hi = dr.select(u_lo >= 0, (m_hi / (L_hi + 1.0) + one_minus_u_lo) / L_hi, 1.0 - u_lo / L_lo)
    hi = dr.exp(-sharpness_lo * dr.maximum(gap_lo, 0.0)) / (L_lo * L_lo * L_lo)
    lo = dr.exp(-sharpness_hi * dr.minimum(gap_hi, 2.0)) / (L_hi * L_hi * L_hi)
    return (dr.maximum(lo, stretched_sg_min(sharpness_hi, s_lo, u_angles[1])),
            dr.minimum(hi, stretched_sg_max(sharpness_lo, s_lo, u_angles[0])))


#: SG lobes per NDF. GGX uses all of them: the second and third fit its long tail; Beckmann one.
NDF_LOBES = 3
#: Sharpnesses the GGX fit chooses from, as multiples of 2/alpha^2 (each lobe at least 1.5 times
#: as sharp as the next, so that the least-squares system stays well posed).
_FIT_GRID = np.geomspace(0.003, 3.0, 30)
#: The fit weighs the error at theta by (D(theta)/D(0))^-_FIT_TAIL: 0 would fit where the energy
#: is, 1 the relative error; the tail is where a glossy receiver sees a reflector's bright mirror
#: image far off its axis.
_FIT_TAIL = 0.8
#: Quadrature of the fit: midpoints uniform in atan(tan(theta)/alpha), which follows D at every alpha.
_FIT_POINTS = 400


@functools.lru_cache(maxsize=None)
def _fit_sharpness_sets():
    """(C, NDF_LOBES) sharpness multiples, sharpest first, each >= 1.5 x the next."""
    sets = np.array(list(itertools.combinations(_FIT_GRID[::-1], NDF_LOBES)))
    return sets[np.all(sets[:, :-1] >= 1.5 * sets[:, 1:], axis=1)]


@functools.lru_cache(maxsize=4096)
def _ggx_lobes(alpha):
    """(sharpness (K,), amplitude (K,)): K = NDF_LOBES SGs in the half-vector domain fitting GGX's D(h).

    Weighted least squares on D(theta) (weight sin(theta) cos(theta) (D/D(0))^-_FIT_TAIL),
    constrained to keep the energy int D (n.h) dh = 1 and to non-negative amplitudes, over every
    sharpness set of ``_fit_sharpness_sets``. For alpha near 1, where D is nearly flat and no set
    has non-negative amplitudes, one lobe 2/alpha^2, 1/(pi alpha^2).
    """
    u = (np.arange(_FIT_POINTS) + 0.5) * (0.5 * math.pi / _FIT_POINTS)
    theta = np.arctan(alpha * np.tan(u))
    dtheta = alpha / np.cos(u) ** 2 / (1.0 + (alpha * np.tan(u)) ** 2) * (0.5 * math.pi / _FIT_POINTS)
    c = np.cos(theta)
    a2 = alpha * alpha
    d = a2 / (math.pi * (c * c * (a2 - 1.0) + 1.0) ** 2)
    energy = np.sin(theta) * c * dtheta                                # int D energy dtheta = 1/(2 pi)
    w = energy * (d / d[0]) ** -_FIT_TAIL
    lam0 = 2.0 / a2
    sets = _fit_sharpness_sets()
    C, K = sets.shape
    B = np.exp(sets[:, :, None] * lam0 * (c - 1.0))                   # (C, K, T)
    # KKT system of min (f - d)^T W (f - d) subject to n . mu = target
    kkt = np.zeros((C, K + 1, K + 1))
    kkt[:, :K, :K] = np.einsum('ckt,cjt->ckj', B * w, B)
    kkt[:, :K, K] = kkt[:, K, :K] = B @ energy
    rhs = np.concatenate([B @ (w * d), np.full((C, 1), energy @ d)], axis=1)
    with np.errstate(all='ignore'):
        mu = np.linalg.solve(kkt + 1e-300, rhs[..., None])[:, :K, 0]
        err = np.einsum('ct,t->c', (np.einsum('ck,ckt->ct', mu, B) - d) ** 2, w)
    err = np.where(np.all(mu >= 0, axis=1) & np.isfinite(err), err, np.inf)
    best = np.argmin(err)
    if not np.isfinite(err[best]):
        return np.full(K, lam0), np.r_[1.0 / (math.pi * a2), np.zeros(K - 1)]
    return sets[best] * lam0, mu[best]


def ndf_lobes(alpha, ggx):
    """SG lobes whose sum fits a normalised isotropic NDF D(h) (half-vector domain, axis = the normal).

    alpha, ggx: numpy arrays (N,) of Mitsuba roughness (> 0) and 0/1 (GGX). Returns
    ``(sharpness, amplitude)``, each (N, NDF_LOBES) float64. Beckmann: one lobe, sharpness
    2/alpha^2 and amplitude 1/(pi alpha^2) (tan^2 ~ 2(1 - cos); the other lobes have amplitude 0).
    GGX: ``_ggx_lobes``, whose broad lobes follow its long tail to about 45 degrees of half-vector
    angle (within 15 % at alpha 0.1; two lobes fell to 0.4 of D at 30 degrees, one lobe misses
    24-28 % of D's shape).
    """
    alpha = np.atleast_1d(np.asarray(alpha, np.float64))
    ggx = np.broadcast_to(np.atleast_1d(np.asarray(ggx)) > 0, alpha.shape)
    lam = np.repeat((2.0 / (alpha * alpha))[:, None], NDF_LOBES, axis=1)
    mu = np.zeros(alpha.shape + (NDF_LOBES,))
    mu[:, 0] = 1.0 / (math.pi * alpha * alpha)
    for n in np.nonzero(ggx)[0]:
        lam[n], mu[n] = _ggx_lobes(round(float(alpha[n]), 6))
    return lam, mu


def smith_g1(cos_theta, alpha, distribution):
    """Smith shadowing-masking G1 for a direction at cos_theta from the normal, as Mitsuba's
    ``MicrofacetDistribution.smith_g1`` with the microfacet normal on the same side (isotropic alpha).

    Beckmann: Walter's rational fit in a = 1/(alpha tan theta) (1 for a >= 1.6); GGX:
    2/(1 + sqrt(1 + alpha^2 tan^2 theta)). Returns 1 at normal incidence and 0 for cos_theta <= 0.
    """
    cos2 = dr.square(cos_theta)
    tan2_alpha2 = dr.square(alpha) * dr.maximum(1.0 - cos2, 0.0) / dr.maximum(cos2, 1e-30)
    a = dr.rsqrt(dr.maximum(tan2_alpha2, 1e-30))
    beckmann = dr.select(a >= 1.6, 1.0,
                         (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a))
    ggx = 2.0 / (1.0 + dr.sqrt(1.0 + tan2_alpha2))
    w = _ggx_weight(distribution)
    result = w * ggx + (1.0 - w) * beckmann
    result = dr.select(tan2_alpha2 == 0.0, 1.0, result)
    return dr.select(cos_theta > 0.0, result, 0.0)


def fresnel_complex(cos_theta, eta, k):
    """Unpolarised Fresnel reflectance at an interface with complex relative IOR eta + i k.

    ``cos_theta`` (>= 0, the cosine between the incident direction and the (micro)normal) is a Float;
    ``eta`` and ``k`` are Color3/Vector3 arrays (or Floats), the result has their shape. The incident
    side is outside (index 1). k = 0 gives the exact dielectric Fresnel, including total internal
    reflection for eta < 1; eta = 0, k = 1 gives 1 (Mitsuba's ideal mirror).
    """
    c = dr.clip(cos_theta, 0.0, 1.0)
    c2 = c * c
    s2 = 1.0 - c2
    eta2, k2 = dr.square(eta), dr.square(k)
    t0 = eta2 - k2 - s2
    a2b2 = dr.sqrt(dr.square(t0) + 4.0 * eta2 * k2)
    a = dr.sqrt(dr.maximum(0.5 * (a2b2 + t0), 0.0))
    t1, t2 = a2b2 + c2, 2.0 * a * c
    den_s = t1 + t2
    rs = dr.select(den_s > 0.0, (t1 - t2) / dr.select(den_s > 0.0, den_s, 1.0), 1.0)
    t3, t4 = c2 * a2b2 + s2 * s2, t2 * s2
    den_p = t3 + t4
    rp = rs * dr.select(den_p > 0.0, (t3 - t4) / dr.select(den_p > 0.0, den_p, 1.0), 1.0)
    return 0.5 * (rs + rp)
