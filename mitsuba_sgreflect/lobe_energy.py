"""Energy correction of the SG microfacet lobes.

The warped SG lobes of an NDF (``sg.ndf_lobes`` + ``sg.warp_ndf_lobe``) with their smooth factors
pulled out do not reflect the same energy as the microfacet BRDF they stand for: the fit is not
normalised exactly and the warp distorts the lobes at oblique angles. This module tabulates, per
warp (isotropic, or stretched by ``sg.WarpStretch``), distribution, roughness alpha and cosine of
the fixed direction f, the ratio

    c = integral of D(h) G(f, v) dv over the hemisphere (Mitsuba's microfacet D and Smith G)
        / integral of the SG model of D(h) times G1(n.f) G1(n.v) over the same,

with v the other direction (integrated), and the lobe amplitudes are multiplied by it, so each
lobe carries the right total energy. The same c serves both sides of the bounce: a receiver
(f = the view direction, its BRDF slice times n.v has D G / (4 n.f)) and a reflector (f = the
light direction, its radiance toward v times n.v has D G / 4, with G1(n.v) / (n.v) taken toward
each receiver, ``reflected_light.outgoing_factor``). Tables are built once per process by
quadrature (about a second) and looked up bilinearly in (log alpha, cos) on the device.
"""
import functools
import math

import numpy as np
import drjit as dr
import mitsuba as mi

from . import sg
from .device_arrays import to_device

ALPHA_MIN, ALPHA_MAX, N_ALPHA = 0.005, 1.0, 24
COS_MIN, N_COS = sg.STRETCH_MIN_COS, 16
#: Bounds of the correction, which grows fast toward grazing (GGX 0.4, stretched: 1.4 at cos 0.28,
#: 3.6 at 0.09, 38 at 0.02, where both energies are tiny). A rough metal ball's rim is seen at
#: cos 0.1-0.2: 1.5 left it at 0.83 of the path tracer's light there, 4 gives 0.85.
C_MIN, C_MAX = 0.67, 4.0


def _grids():
    return (np.geomspace(ALPHA_MIN, ALPHA_MAX, N_ALPHA), np.linspace(COS_MIN, 1.0, N_COS))


def _lobe_frame_quadrature(sharpness, n_theta=32, n_phi=48):
    """Directions around the +z axis, denser near it, for each lobe sharpness.

    theta in [0, t0] and [t0, pi] with Gauss-Legendre each (t0 = 6 / sqrt(sharpness)), phi
    uniform. Returns dirs (E, Q, 3) and weights (E, Q) for E sharpness values.
    """
    x, w = np.polynomial.legendre.leggauss(n_theta)
    t0 = np.minimum(math.pi / 2, 6.0 / np.sqrt(np.maximum(sharpness, 1e-6)))[:, None]
    th = np.concatenate([0.5 * t0 * (x + 1), t0 + 0.5 * (math.pi - t0) * (x + 1)], axis=1)
    wt = np.concatenate([0.5 * t0 * w, 0.5 * (math.pi - t0) * w], axis=1) * np.sin(th)
    ph = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    st, ct = np.sin(th)[:, :, None], np.cos(th)[:, :, None]
    d = np.stack([st * np.cos(ph), st * np.sin(ph), np.broadcast_to(ct, st.shape[:2] + (n_phi,))], -1)
    wts = np.repeat(wt[:, :, None], n_phi, axis=2) * (2 * math.pi / n_phi)
    return d.reshape(len(t0), -1, 3), wts.reshape(len(t0), -1)


def _ratios(alpha, cos_fixed, ggx, stretched):
    """c for arrays of (alpha, cos) pairs: exact microfacet energy over the SG model's energy.

    The fixed direction is f = (sin, 0, cos); the lobe's axis is its mirror direction; the
    integration runs over the other direction v. stretched: the lobes are ``sg.WarpStretch``'s
    (the frame's x axis lies in the plane of incidence, its y axis across it).
    """
    name = 'ggx' if ggx else 'beckmann'
    lam_d, mu_d = sg.ndf_lobes(alpha, np.full(len(alpha), ggx))          # (E, NDF_LOBES) each
    s = np.sqrt(1 - cos_fixed ** 2)
    lam_w = lam_d / (4 * cos_fixed[:, None])
    k = np.sqrt(cos_fixed)[:, None] if stretched else np.ones((len(alpha), 1))
    local, wts = _lobe_frame_quadrature(lam_w.max(axis=1) * k[:, 0] ** 2)   # (E, Q, 3), (E, Q)
    E, Q = wts.shape
    # rotate the lobe frame (+z) onto the axis (-s, 0, cos): x' = (cos, 0, s), y' = y
    v = np.stack([local[..., 0] * cos_fixed[:, None] - local[..., 2] * s[:, None], local[..., 1],
                  local[..., 0] * s[:, None] + local[..., 2] * cos_fixed[:, None]], -1)
    f = np.broadcast_to(np.stack([s, 0 * s, cos_fixed], -1)[:, None, :], v.shape)
    h = f + v
    h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    f32 = lambda x: mi.Vector3f(*x.reshape(-1, 3).T.astype(np.float32))
    a = np.repeat(alpha, Q).astype(np.float32)
    dist = mi.MicrofacetDistribution(mi.MicrofacetType.GGX if ggx else mi.MicrofacetType.Beckmann, mi.Float(a))
    DG = np.asarray((dist.eval(f32(h)) * dist.G(f32(f), f32(v), f32(h))).numpy(), np.float64).reshape(E, Q)
    g1 = lambda c: np.asarray(sg.smith_g1(mi.Float(c.ravel().astype(np.float32)), mi.Float(a), name).numpy(),
                              np.float64).reshape(E, Q)
    cz, cf = v[..., 2], np.broadcast_to(cos_fixed[:, None], (E, Q))
    # the lobes' directions in their own (unstretched) frame and the Jacobian (1 when isotropic)
    pre = np.stack([local[..., 0] * k, local[..., 1] / k, local[..., 2]], -1)
    length = np.linalg.norm(pre, axis=-1)
    jacobian, cos_axis = length ** -3, pre[..., 2] / length
    lobe = sum(np.exp(lam_w[:, j, None] * (cos_axis - 1)) * mu_d[:, j, None] for j in range(lam_w.shape[1])) * jacobian
    approx = lobe * g1(cz) * g1(cf)
    above = cz > 1e-6
    num = np.sum(np.where(above, DG, 0) * wts, axis=1)
    den = np.sum(np.where(above, approx, 0) * wts, axis=1)
    return np.where(den > 0, num / np.where(den > 0, den, 1), 1.0)


@functools.lru_cache(maxsize=None)
def table():
    """(2 warps (isotropic, stretched), 2 distributions (Beckmann, GGX), N_ALPHA, N_COS) float32
    array of c, clamped to [C_MIN, C_MAX]."""
    alphas, coss = _grids()
    A, C = (g.ravel() for g in np.meshgrid(alphas, coss, indexing='ij'))
    out = np.ones((2, 2, N_ALPHA, N_COS), np.float32)
    for stretched in (0, 1):
        for ggx in (0, 1):
            out[stretched, ggx] = np.clip(_ratios(A, C, ggx, stretched), C_MIN, C_MAX).reshape(N_ALPHA, N_COS)
    return out


@functools.lru_cache(maxsize=None)
def device_table():
    return to_device(mi.Float, table())


def correction(alpha, cos_theta, ggx, stretched):
    """Bilinear lookup of c on the device. alpha, cos_theta (of the fixed direction): mi.Float;
    ggx: mi.Bool; stretched: (Python bool) for lobes stretched by ``sg.WarpStretch``."""
    buf = device_table()
    la = (dr.log(dr.clip(alpha, ALPHA_MIN, ALPHA_MAX)) - math.log(ALPHA_MIN)) \
        / (math.log(ALPHA_MAX) - math.log(ALPHA_MIN)) * (N_ALPHA - 1)
    lc = (dr.clip(cos_theta, COS_MIN, 1.0) - COS_MIN) / (1.0 - COS_MIN) * (N_COS - 1)
    a0 = dr.minimum(mi.UInt32(dr.floor(la)), N_ALPHA - 2)
    c0 = dr.minimum(mi.UInt32(dr.floor(lc)), N_COS - 2)
    fa, fc = la - mi.Float(a0), lc - mi.Float(c0)
    base = dr.select(ggx, N_ALPHA * N_COS, 0) + (2 * N_ALPHA * N_COS if stretched else 0)
    at = lambda da, dc: dr.gather(mi.Float, buf, mi.UInt32(base) + (a0 + da) * N_COS + c0 + dc)
    return dr.lerp(dr.lerp(at(0, 0), at(0, 1), fc), dr.lerp(at(1, 0), at(1, 1), fc), fa)
