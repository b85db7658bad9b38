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
import functools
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


#: Grids of the GGX two-lobe fit: lobe sharpness = k * 2 / alpha^2.
_FIT_K1 = np.linspace(0.8, 3.0, 45)
_FIT_K2 = np.linspace(0.01, 0.8, 80)
_FIT_THETA = np.linspace(0.0, 0.5 * math.pi, 2001)[1:]


@functools.lru_cache(maxsize=4096)
def _ggx_two_lobes(alpha):
    """(lam1, mu1, lam2, mu2): two SGs in the half-vector domain fitting GGX's D(h).

    Least squares on D(theta) with the weight sin(theta) cos(theta) (so that the energy
    int D (n.h) dh is fitted where it lies), constrained to keep that energy (1), non-negative
    amplitudes, sharpnesses on the grids with the first lobe at least 1.5 times as sharp as the
    second.
    """
    c = np.cos(_FIT_THETA)
    w = np.sin(_FIT_THETA) * c
    a2 = alpha * alpha
    d = a2 / (math.pi * (c * c * (a2 - 1.0) + 1.0) ** 2)
    lam0 = 2.0 / a2
    B1 = np.exp(np.outer(_FIT_K1 * lam0, c - 1.0))          # (K1, T)
    B2 = np.exp(np.outer(_FIT_K2 * lam0, c - 1.0))          # (K2, T)
    g11 = (B1 * B1) @ w
    g22 = (B2 * B2) @ w
    g12 = (B1 * w) @ B2.T                                    # (K1, K2)
    r1, r2 = B1 @ (w * d), B2 @ (w * d)
    n1, n2, target = B1 @ w, B2 @ w, d @ w                    # energies: the fit must keep D's
    det = g11[:, None] * g22[None, :] - g12 * g12
    ok = _FIT_K1[:, None] >= 1.5 * _FIT_K2[None, :]          # distinct lobes: a well-posed 2x2 system
    det = np.where(ok, det, 1.0)
    inv = lambda x1, x2: ((x1 * g22[None, :] - g12 * x2) / det, (g11[:, None] * x2 - g12 * x1) / det)
    # minimise the weighted L2 error subject to n . mu = target (Lagrange multiplier nu)
    ar1, ar2 = inv(r1[:, None], r2[None, :])
    an1, an2 = inv(n1[:, None], n2[None, :])
    with np.errstate(divide='ignore', invalid='ignore'):      # the masked-off pairs
        nu = (target - (n1[:, None] * ar1 + n2[None, :] * ar2)) / (n1[:, None] * an1 + n2[None, :] * an2)
        mu1, mu2 = ar1 + nu * an1, ar2 + nu * an2
    ok &= np.isfinite(mu1) & np.isfinite(mu2)
    err = (mu1 * mu1 * g11[:, None] + 2 * mu1 * mu2 * g12 + mu2 * mu2 * g22[None, :]
           - 2 * (mu1 * r1[:, None] + mu2 * r2[None, :]))
    residual = np.where(ok & (mu1 >= 0) & (mu2 >= 0), err, np.inf)
    i, j = np.unravel_index(np.argmin(residual), residual.shape)
    if not np.isfinite(residual[i, j]):      # alpha ~ 1 and above: D is nearly flat, one lobe does
        return lam0, 1.0 / (math.pi * a2), lam0, 0.0
    return _FIT_K1[i] * lam0, float(mu1[i, j]), _FIT_K2[j] * lam0, float(mu2[i, j])


def ndf_lobes(alpha, ggx):
    """SG lobes whose sum fits a normalised isotropic NDF D(h) (half-vector domain, axis = the normal).

    alpha, ggx: numpy arrays (N,) of Mitsuba roughness (> 0) and 0/1 (GGX). Returns
    ``(sharpness, amplitude)``, each (N, 2) float64. Beckmann: one lobe, sharpness 2/alpha^2 and
    amplitude 1/(pi alpha^2) (tan^2 ~ 2(1 - cos); the second lobe has amplitude 0). GGX: two lobes
    (``_ggx_two_lobes``): its long tails need the second, broad one; the fit's relative L2 error is
    about 3 % where one lobe has 24-28 % (alpha 0.05-0.5).
    """
    alpha = np.atleast_1d(np.asarray(alpha, np.float64))
    ggx = np.broadcast_to(np.atleast_1d(np.asarray(ggx)) > 0, alpha.shape)
    lam = np.zeros(alpha.shape + (2,))
    mu = np.zeros(alpha.shape + (2,))
    lam[:, 0] = lam[:, 1] = 2.0 / (alpha * alpha)
    mu[:, 0] = 1.0 / (math.pi * alpha * alpha)
    for n in np.nonzero(ggx)[0]:
        l1, m1, l2, m2 = _ggx_two_lobes(round(float(alpha[n]), 6))
        lam[n], mu[n] = (l1, l2), (m1, m2)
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
