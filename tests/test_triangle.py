"""Tests of mitsuba_sgreflect.triangle against an independent float64 numpy quadrature.

The oracle integrates over the *planar* triangle, d(omega) = |n_T.(y - x)| / |y - x|^3 dA, with a
Duffy (polar) split of the triangle about a centre point P (the lobe peak or the receiver's foot
point, clamped into the triangle), geometrically graded radial Gauss-Legendre panels toward P and
uniform Gauss-Legendre panels along the opposite edge.  It shares no code or formula with the
fan/zonal-profile implementation under test.
"""
import math
from types import SimpleNamespace

import numpy as np
import pytest
import drjit as dr
import mitsuba as mi

mi.set_variant("llvm_ad_rgb")

from mitsuba_sgreflect import one_bounce, sg  # noqa: E402
from mitsuba_sgreflect.triangle import (  # noqa: E402
    solid_angle, vector_irradiance, sg_triangle_integral)

# ------------------------------------------------------------------------------------------------
# oracle
# ------------------------------------------------------------------------------------------------
_GL_N = 8
_GX, _GW = np.polynomial.legendre.leggauss(_GL_N)


def _panels(edges):
    """Gauss-Legendre nodes/weights on consecutive panels given by the breakpoints ``edges``."""
    a, b = edges[:-1, None], edges[1:, None]
    x = 0.5 * (b - a) * _GX[None] + 0.5 * (a + b)
    w = 0.5 * (b - a) * _GW[None]
    return x.ravel(), w.ravel()


def _closest_in_triangle(P, V):
    """Closest point of the triangle V (N,3,3) to the point P (N,3), P in the triangle's plane."""
    v0, v1, v2 = V[:, 0], V[:, 1], V[:, 2]
    n = np.cross(v1 - v0, v2 - v0)
    nn = np.einsum("ij,ij->i", n, n)
    nn = np.where(nn > 0, nn, 1.0)
    bary = [np.einsum("ij,ij->i", np.cross(V[:, (k + 2) % 3] - V[:, (k + 1) % 3],
                                           P - V[:, (k + 1) % 3]), n) / nn for k in range(3)]
    inside = (bary[0] >= 0) & (bary[1] >= 0) & (bary[2] >= 0)
    best, bd = P.copy(), np.full(len(P), np.inf)
    for k in range(3):
        A, B = V[:, k], V[:, (k + 1) % 3]
        AB = B - A
        t = np.einsum("ij,ij->i", P - A, AB) / np.maximum(np.einsum("ij,ij->i", AB, AB), 1e-300)
        C = A + np.clip(t, 0, 1)[:, None] * AB
        d = np.linalg.norm(C - P, axis=1)
        upd = d < bd
        best[upd], bd[upd] = C[upd], d[upd]
    return np.where(inside[:, None], P, best)


def quad_sg(V, p, lam, center="auto", n_s_pan=8, n_r_pan=34):
    """Oracle: (S, Omega, Gamma, M) for triangles V (N,3,3) seen from the origin, SG axis p, lam;
    M = int_T w G(w) dw, the SG's first moment over the triangle.

    Integrates over the planar triangle with a Duffy split about a centre point."""
    V = np.asarray(V, float)
    p = np.asarray(p, float)
    lam = np.asarray(lam, float)
    N = len(V)
    v0 = V[:, 0]
    n = np.cross(V[:, 1] - v0, V[:, 2] - v0)
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
    hgt = np.einsum("ij,ij->i", n, v0)                    # signed plane offset of the receiver
    foot = _closest_in_triangle(hgt[:, None] * n, V)
    den = np.einsum("ij,ij->i", n, p)
    tt = np.where(np.abs(den) > 1e-300, hgt / np.where(den == 0, 1, den), -1.0)
    peak = _closest_in_triangle(np.where((tt > 0)[:, None], tt[:, None] * p,
                                         V.mean(axis=1)), V)
    size = np.max(np.linalg.norm(V - V.mean(axis=1, keepdims=True), axis=2), axis=1)
    if isinstance(center, str):
        use_foot = np.abs(hgt) < 0.05 * size if center == "auto" else np.full(N, center == "foot")
        P = np.where(use_foot[:, None], foot, peak)
    else:
        P = np.asarray(center, float)
    s_x, s_w = _panels(np.linspace(0.0, 1.0, n_s_pan + 1))
    r_x, r_w = _panels(np.concatenate([[0.0], 2.0 ** -np.arange(n_r_pan, -1, -1.0)]))
    S, Om, G, M = np.zeros(N), np.zeros(N), np.zeros((N, 3)), np.zeros((N, 3))
    for k in range(3):
        A, B = V[:, k], V[:, (k + 1) % 3]
        jac = np.linalg.norm(np.cross(A - P, B - A), axis=1)          # 2 * sub-triangle area
        E = A[:, None, :] + s_x[None, :, None] * (B - A)[:, None, :]   # (N, ns, 3)
        Y = P[:, None, None, :] + r_x[None, None, :, None] * (E - P[:, None, :])[:, :, None, :]
        r2 = np.einsum("nsrk,nsrk->nsr", Y, Y)
        rr = np.sqrt(r2)
        w = (s_w[:, None] * (r_w * r_x)[None, :])[None] * jac[:, None, None] \
            * np.abs(hgt)[:, None, None] / (r2 * rr)
        om = Y / rr[..., None]
        ex = -lam[:, None, None] * 0.5 * np.einsum("nsrk,nsrk->nsr", om - p[:, None, None, :],
                                                   om - p[:, None, None, :])
        S += np.einsum("nsr->n", w * np.exp(ex))
        Om += np.einsum("nsr->n", w)
        G += np.einsum("nsr,nsrk->nk", w, om)
        M += np.einsum("nsr,nsrk->nk", w * np.exp(ex), om)
    return S, Om, G, M


def quad_sg_chunked(V, p, lam, chunk=16, **kw):
    out = [quad_sg(V[i:i + chunk], p[i:i + chunk], lam[i:i + chunk], **kw)
           for i in range(0, len(V), chunk)]
    return tuple(np.concatenate([o[j] for o in out]) for j in range(4))


def vos_numpy(V):
    a, b, c = V[:, 0], V[:, 1], V[:, 2]
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
    num = np.abs(dot(a, np.cross(b, c)))
    den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
    return 2.0 * np.arctan2(num, den)


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------
def _v3(arr, vector=mi.Vector3d):
    dtype = np.float64 if vector is mi.Vector3d else np.float32
    arr = np.ascontiguousarray(np.atleast_2d(arr), dtype=dtype)
    return vector(arr[:, 0], arr[:, 1], arr[:, 2])


def _v3f(arr):
    return _v3(arr, mi.Vector3f)


def run_S(V, p, lam, pieces=3):
    V = np.asarray(V, float)
    S = sg_triangle_integral(_v3(V[:, 0]), _v3(V[:, 1]), _v3(V[:, 2]), _v3(p),
                             mi.Float64(np.atleast_1d(np.asarray(lam, float))), pieces=pieces)
    return S.numpy()


def run_geo(V):
    V = np.asarray(V, float)
    a, b, c = _v3(V[:, 0]), _v3(V[:, 1]), _v3(V[:, 2])
    return solid_angle(a, b, c).numpy(), vector_irradiance(a, b, c).numpy().T


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frame(d):
    t = np.where(np.abs(d[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = _unit(np.cross(d, t))
    return u, np.cross(d, u)


def _rotate_toward(d, ang, phi):
    u, v = _frame(d)
    tang = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    return np.cos(ang)[:, None] * d + np.sin(ang)[:, None] * tang


def random_cases(n, seed):
    """Random triangles (angular radius 0.005-1.2 rad, tilted planes, distance 1e-2..1e2), SG
    sharpness log-uniform in [0.1, 1e4] (2 % exactly 0), axis inside the triangle or within 5
    lobe radii outside it."""
    rng = np.random.default_rng(seed)
    d = _unit(rng.normal(size=(n, 3)))
    rad = np.exp(rng.uniform(np.log(0.005), np.log(1.2), n))
    dirs = []
    for k in range(3):
        ang = rad * np.sqrt(rng.uniform(0.15, 1.0, n))
        if k == 0:           # first vertex anywhere, the others about 120 degrees apart
            phi = phi0 = rng.uniform(0, 2 * np.pi, n)
        else:
            phi = phi0 + 2 * np.pi / 3 * k + rng.uniform(-0.8, 0.8, n)
        dirs.append(_rotate_toward(d, ang, phi))
    nT = _rotate_toward(d, rng.uniform(0, 1.0, n), rng.uniform(0, 2 * np.pi, n))
    cosv = np.stack([np.einsum("ij,ij->i", nT, w) for w in dirs], 1)
    bad = cosv.min(1) < 0.15
    nT[bad] = d[bad]
    dist = np.exp(rng.uniform(np.log(1e-2), np.log(1e2), n))
    V = np.stack([w * (dist / np.einsum("ij,ij->i", nT, w))[:, None] for w in dirs], 1)
    lam = np.exp(rng.uniform(np.log(0.1), np.log(1e4), n))
    lam[rng.uniform(size=n) < 0.02] = 0.0
    cen = _unit(V.mean(1))
    trad = np.max(np.arccos(np.clip(np.einsum("nkj,nj->nk", _unit(V), cen), -1, 1)), 1)
    lobe = 1.0 / np.sqrt(np.maximum(lam, 1e-300))
    inside = rng.uniform(size=n) < 0.5
    off = np.where(inside, trad * rng.uniform(0, 0.8, n),
                   trad + lobe * rng.uniform(0.1, 5.0, n))
    p = _rotate_toward(cen, np.minimum(off, 1.5), rng.uniform(0, 2 * np.pi, n))
    return V, p, lam


def rel_errors(S, ref, Om):
    keep = ref > 1e-4 * Om
    return np.abs(S[keep] - ref[keep]) / ref[keep]


# ------------------------------------------------------------------------------------------------
# fixtures
# ------------------------------------------------------------------------------------------------
N_RANDOM = 300


@pytest.fixture(scope="module")
def random_set():
    V, p, lam = random_cases(N_RANDOM, seed=12345)
    ref, om_q, g_q, m_q = quad_sg_chunked(V, p, lam)
    return V, p, lam, ref, om_q, g_q, m_q


# ------------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------------
def test_oracle_selfcheck(random_set):
    """The quadrature's solid angle equals the closed form; refining it changes S by < 1e-6."""
    V, p, lam, ref, om_q, *_ = random_set
    assert np.allclose(om_q, vos_numpy(V), rtol=1e-10)
    sl = slice(0, 24)
    ref2, *_ = quad_sg(V[sl], p[sl], lam[sl], n_s_pan=16, n_r_pan=44)
    keep = ref[sl] > 1e-4 * om_q[sl]
    assert np.max(np.abs(ref2 - ref[sl])[keep] / ref[sl][keep]) < 1e-6


def test_solid_angle_and_vector_irradiance(random_set):
    V, p, lam, ref, om_q, g_q, _ = random_set
    om, G = run_geo(V)
    assert np.all(np.isfinite(om)) and np.all(om >= 0)
    assert np.allclose(om, om_q, rtol=1e-9, atol=0)
    assert np.allclose(om, vos_numpy(V), rtol=1e-10, atol=0)
    gn = np.linalg.norm(g_q, axis=1)
    assert np.max(np.linalg.norm(G - g_q, axis=1) / gn) < 1e-8
    # points toward the triangle, |Gamma| <= Omega, whatever the winding
    assert np.all(np.einsum("ij,ij->i", G, V.mean(1)) > 0)
    assert np.all(np.linalg.norm(G, axis=1) <= om * (1 + 1e-12))
    om2, G2 = run_geo(V[:, ::-1])
    assert np.allclose(om2, om, rtol=1e-10)
    assert np.max(np.linalg.norm(G2 - G, axis=1) / np.linalg.norm(G, axis=1)) < 1e-9


def test_lambda_zero_is_solid_angle(random_set):
    V, p, *_ = random_set
    om, _ = run_geo(V)
    for K in (1, 3, 4):
        S = run_S(V, p, np.zeros(len(V)), pieces=K)
        assert np.allclose(S, om, rtol=1e-13, atol=0)


def test_random_accuracy_pieces3(random_set):
    V, p, lam, ref, om_q, *_ = random_set
    S = run_S(V, p, lam, pieces=3)
    assert np.all(np.isfinite(S)) and np.all(S >= 0)
    assert np.all(S <= om_q * (1 + 1e-9))
    err = rel_errors(S, ref, om_q)
    assert len(err) > 0.8 * len(S)
    assert np.percentile(err, 90) <= 5e-3, np.percentile(err, 90)
    assert err.max() <= 2e-2, err.max()
    # negligible values stay negligible
    low = ref <= 1e-4 * om_q
    assert np.all(S[low] <= 3e-4 * om_q[low])


def test_pieces_improve(random_set):
    V, p, lam, ref, om_q, *_ = random_set
    stats = []
    for K in (1, 2, 3, 4):
        err = rel_errors(run_S(V, p, lam, pieces=K), ref, om_q)
        stats.append((np.median(err), np.percentile(err, 90), err.max()))
    for (m0, p0, x0), (m1, p1, x1) in zip(stats[:-1], stats[1:]):
        assert m1 <= m0 * 1.05 and p1 <= p0 * 1.05 and x1 <= x0 * 1.05, stats


def test_scale_invariance(random_set):
    """Scaling by a power of two is bit-exact; by 1e-3 / 1e3 (inputs rounded) the results agree
    to float64 round-off (measured <= 1e-8 where S > 1e-19 Omega)."""
    V, p, lam, *_ = random_set
    S = run_S(V, p, lam)
    om, G = run_geo(V)
    for s in (2.0 ** -10, 2.0 ** 10):
        assert np.array_equal(run_S(V * s, p, lam), S)
    for s in (1e-3, 1e3):
        assert np.allclose(run_S(V * s, p, lam), S, rtol=1e-7, atol=1e-15 * om.max())
        om_s, G_s = run_geo(V * s)
        assert np.allclose(om_s, om, rtol=1e-12)
        assert np.max(np.linalg.norm(G_s - G, axis=1) / np.linalg.norm(G, axis=1)) < 1e-9


TOL3 = 2e-2   # K = 3 profile error bound (the max; random-set max is 1.5-1.7 %)


def _check(V, p, lam, rtol, pieces=3, center="auto", atol_rel_omega=1e-6):
    V = np.atleast_3d(np.asarray(V, float)).reshape(-1, 3, 3)
    p = _unit(np.atleast_2d(np.asarray(p, float)))
    lam = np.atleast_1d(np.asarray(lam, float))
    S = run_S(V, p, lam, pieces=pieces)
    ref, om_q, *_ = quad_sg(V, p, lam, center=center)
    assert np.all(np.isfinite(S)) and np.all(S >= 0)
    tol = rtol * ref + atol_rel_omega * om_q
    assert np.all(np.abs(S - ref) <= tol), (S, ref, np.abs(S - ref) / np.maximum(ref, 1e-300))
    return S, ref


def test_lobe_over_triangle_on_masked_lanes():
    """``_lobe_over_triangle`` runs as a function of its own in the kernel (``kernel_function``):
    on its active lanes it gives what the same code inline gives, on the others S = 0 and a
    finite unit direction (the call returns 0 there, and a stretched lobe normalises what comes
    back: NaN pixels once)."""
    V = np.array([[[0.3, -0.2, 2.0], [-0.25, -0.15, 2.2], [0.05, 0.35, 1.9]]] * 8) * np.linspace(0.5, 2, 8)[:, None, None]
    cen = _unit(V.mean(1))
    T = SimpleNamespace(a=[_v3(V[:, k]) for k in range(3)], w=_v3f(cen),
                        cos_radius=mi.Float(np.min(np.einsum("ij,ikj->ik", cen, _unit(V)), axis=1).astype(np.float32)))
    axis = dr.normalize(mi.Vector3f(0.1, 0.05, 1.0))
    sharp = dr.linspace(mi.Float, 5.0, 500.0, 8)
    stretch = sg.WarpStretch.of(axis, dr.normalize(mi.Vector3f(0.0, 1.0, 0.3)), mi.Float(0.6))
    active = dr.arange(mi.UInt32, 8) % 2 == 0
    S, w = one_bounce._lobe_over_triangle(T, axis, sharp, 3, active, stretch)
    S_in, w_in = one_bounce._isotropic_lobe_over_triangle(T.a, T.w, T.cos_radius, mi.Vector3d(axis),
                                                          mi.Float64(sharp), mi.Bool(True), pieces=3)
    on = active.numpy()
    assert np.allclose(S.numpy()[on], S_in.numpy()[on], rtol=1e-6) and np.all(S.numpy()[on] > 0)
    assert np.all(S.numpy()[~on] == 0)
    w = np.asarray(w.numpy(), np.float64).reshape(3, -1).T
    assert np.all(np.isfinite(w)) and np.allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-5)
    w_in = np.asarray(dr.normalize(stretch.post(w_in)).numpy(), np.float64).reshape(3, -1).T
    assert np.allclose(w[on], w_in[on], atol=1e-6)


def test_mean_direction_near_float32_underflow():
    """A lobe pointing away from a triangle seen wide, for S_T from 1e-9 down to 0: the
    direction of the smooth factors stays a finite unit vector. On Dr.Jit's calling thread
    (every launch without worker threads, and launches of a few lanes) Float32 keeps subnormal
    numbers: the mean direction's square, normalised in Float32, was subnormal for S_T around
    1e-21 and its rsqrt inf (NaN in the ring's cut at some receivers rendered alone)."""
    V = np.array([[0.036, -0.007, 0.001], [0.024, -0.007, 0.0006], [0.024, -0.257, 0.0006]])  # next to x
    cen = _unit(V.mean(0))
    lam = np.geomspace(5.0, 300.0, 64)
    n = lam.size
    T = SimpleNamespace(a=[_v3(np.tile(V[k], (n, 1))) for k in range(3)], w=_v3f(np.tile(cen, (n, 1))),
                        cos_radius=mi.Float(np.full(n, np.min(_unit(V) @ cen), np.float32)))
    assert T.cos_radius.numpy()[0] < one_bounce._COS_MEAN_DIRECTION_RADIUS
    threads = dr.thread_count()
    dr.set_thread_count(0)
    try:
        S, w = one_bounce._lobe_over_triangle(T, _v3f(np.tile(-cen, (n, 1))), mi.Float(lam.astype(np.float32)), 3,
                                              mi.Bool(True))
        S, w = S.numpy(), np.asarray(w.numpy(), np.float64).reshape(3, -1).T
    finally:
        dr.set_thread_count(threads)
    assert S.max() > 1e-9 and S.min() == 0 and np.any((S > 1e-24) & (S < 1e-19))
    assert np.all(np.isfinite(w)) and np.allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-5)


BASE_TRI = np.array([[0.3, -0.2, 2.0], [-0.25, -0.15, 2.2], [0.05, 0.35, 1.9]])


def test_mean_direction_over_wide_triangles(random_set):
    """one_bounce takes a lobe's smooth factors over a triangle seen wider than
    MEAN_DIRECTION_RADIUS in the SG-weighted mean direction M/|M|, M = int_T w G(w) dw, from
    forward differences of S_T: against the quadrature's first moment. Narrower triangles keep
    omega* (``_peak_direction``)."""
    V, p, lam, ref, om_q, _, m_q = random_set
    cen = _unit(V.mean(1))
    sin_r = np.minimum(np.max(np.linalg.norm(V - V.mean(1, keepdims=True), axis=2), axis=1)
                       / np.linalg.norm(V.mean(1), axis=1), 1.0)
    T = SimpleNamespace(a=[_v3(V[:, k]) for k in range(3)], w=mi.Vector3f(*cen.T.astype(np.float32)),
                        cos_radius=mi.Float(np.sqrt(1 - sin_r ** 2).astype(np.float32)))
    axis, sharp = mi.Vector3f(*p.T.astype(np.float32)), mi.Float(lam.astype(np.float32))
    S, w = one_bounce._lobe_over_triangle(T, axis, sharp, 3, mi.Bool(True))
    assert np.allclose(S.numpy(), one_bounce._sg_integral(T, axis, sharp, 3, mi.Bool(True)).numpy(), rtol=1e-6)
    w, peak = (np.asarray(d.numpy(), np.float64).reshape(3, -1).T
               for d in (w, one_bounce._peak_direction(T, axis, sharp)))
    wide = np.asarray(T.cos_radius.numpy()) < math.cos(one_bounce.MEAN_DIRECTION_RADIUS)
    assert wide.sum() > 40
    assert np.allclose(w[~wide], peak[~wide])
    keep = wide & (ref > 1e-3 * om_q)
    mean = _unit(m_q[keep])
    angle, off = (np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", d[keep], mean), -1, 1))) for d in (w, peak))
    print(f"{keep.sum()} wide cases: angle to the mean direction p90 {np.percentile(angle, 90):.3f}, "
          f"max {angle.max():.3f} deg (omega*: p90 {np.percentile(off, 90):.1f}, max {off.max():.1f})")
    assert keep.sum() > 30 and np.percentile(angle, 90) < 0.5 and angle.max() < 2.0   # measured 0.23, 0.54
    assert off.max() > 10.0     # what the test would see if the mean direction were not taken


def test_sharpness_extremes():
    cen = _unit(BASE_TRI.mean(0))
    _check(BASE_TRI[None], cen[None], [0.0], rtol=1e-12)
    _check(BASE_TRI[None], cen[None], [1e6], rtol=1e-4)
    # 1e6 near an edge (lobe straddling it) and a tiny triangle with a sharp lobe (shortcut)
    mid = _unit(0.5 * (BASE_TRI[0] + BASE_TRI[1]) + 1e-4 * (BASE_TRI[2] - BASE_TRI[0]))
    _check(BASE_TRI[None], mid[None], [1e6], rtol=TOL3)
    tiny = BASE_TRI.mean(0) + 1e-4 * (BASE_TRI - BASE_TRI.mean(0))
    for lam in (1e4, 1e6, 1e8):
        _check(tiny[None], _unit(tiny.mean(0) + 1e-5 * (tiny[0] - tiny.mean(0)))[None], [lam],
               rtol=2e-3)


def test_degenerate_triangles():
    a = np.array([0.3, -0.2, 2.0])
    b = np.array([-0.2, 0.1, 2.1])
    cases = [
        np.stack([a, b, 0.5 * (a + b)]),            # zero area (collinear)
        np.stack([a, a, b]),                        # coincident vertices
        np.stack([a, a, a]),                        # all coincident
        np.stack([np.zeros(3), a, b]),              # vertex at the receiver
        np.stack([np.zeros(3), np.zeros(3), a]),
        np.zeros((3, 3)),
        np.stack([a, 2 * a, b]),                    # receiver in the plane (through x)
    ]
    V = np.stack(cases)
    n = len(V)
    p = np.tile(_unit(a), (n, 1))
    for lam in (0.0, 10.0, 1e6):
        S = run_S(V, p, np.full(n, lam))
        om, G = run_geo(V)
        for v in (S, om, G):
            assert np.all(np.isfinite(v))
        # exactly 0 where the triple product is exactly 0, else round-off (~1e-19 sr)
        assert np.all(S >= 0) and np.all(S <= 1e-15) and np.all(om <= 1e-15), (S, om)
        assert np.all(np.abs(G) <= 1e-15)
        assert np.all(S[1:6] == 0) and np.all(om[1:6] == 0)


def test_sliver():
    a = np.array([0.3, -0.2, 2.0])
    b = np.array([-0.4, 0.3, 2.3])
    perp = _unit(np.cross(b - a, np.array([0.0, 0.0, 1.0])))
    for w in (1e-3, 1e-6, 1e-8):
        V = np.stack([a, b, 0.5 * (a + b) + w * perp])
        for lam, pax in ((10.0, 0.5 * (a + b)), (1e3, 0.4 * a + 0.6 * b), (1e5, 0.5 * (a + b)),
                         (1e5, 0.4 * a + 0.6 * b - 3e-3 * perp)):
            _check(V[None], _unit(pax)[None], [lam], rtol=TOL3)
            # round-off check: the same sliver rescaled
            S = [run_S(V[None] * s, _unit(pax)[None], [lam])[0] for s in (1.0, 1e-3, 0.7)]
            assert np.ptp(S) <= 3e-3 * S[0]


def test_axis_on_vertex_and_edge():
    V = BASE_TRI
    for lam in (0.0, 5.0, 200.0, 1e4):
        for k in range(3):
            tol = 1e-12 if lam == 0 else TOL3
            _check(V[None], _unit(V[k])[None], [lam], rtol=tol)                 # on a vertex
            mid = _unit(0.5 * (V[k] + V[(k + 1) % 3]))                           # on an edge
            _check(V[None], mid[None], [lam], rtol=tol)
    # edge whose great circle contains the axis, but the axis outside the arc
    ext = _unit(V[0] + 1.5 * (V[1] - V[0]))
    _check(V[None], ext[None], [50.0], rtol=TOL3)


def test_receiver_in_or_near_plane():
    # triangle in the plane z = 0, receiver at height hgt above an interior point
    T = np.array([[-1.0, -0.8, 0.0], [1.2, -0.6, 0.0], [0.1, 1.1, 0.0]])
    for hgt in (0.0, 1e-9, 1e-4, 1e-2):
        V = T - np.array([0.05, 0.02, hgt])
        for lam, pax in ((0.0, [0, 0, -1.0]), (3.0, [0.2, 0.1, -1.0]), (30.0, [0.9, 0.2, -0.3])):
            S = run_S(V[None], _unit(np.array([pax]))[None][0], [lam])
            assert np.all(np.isfinite(S)) and np.all(S >= 0)
            if hgt == 0.0:
                assert S[0] <= 2 * np.pi + 1e-9
                continue
            _check(V[None], [pax], [lam], rtol=1e-9 if lam == 0 else TOL3, center="foot")
    # receiver in the plane, outside the triangle: Omega = 0
    V = T - np.array([3.0, 0.0, 0.0])
    assert run_S(V[None], _unit(np.array([[-1.0, 0, 0]])), [10.0])[0] == 0.0


def test_grazing():
    # triangle seen almost edge-on (receiver far off to the side, slightly above its plane)
    T = np.array([[-0.5, -0.4, 0.0], [0.6, -0.3, 0.0], [0.0, 0.5, 0.0]])
    for hgt in (1e-2, 1e-4):
        x = np.array([3.0, 0.1, hgt])
        V = T - x
        cen = _unit(V.mean(0))
        for lam in (1.0, 100.0, 1e4):
            _check(V[None], cen[None], [lam], rtol=TOL3, center="peak")
    # lobe axis grazing the reflector plane, receiver above it
    V = T - np.array([0.0, 0.0, 0.3])
    for lam in (5.0, 50.0, 1e3):
        pax = _unit(np.array([[1.0, 0.1, -0.02]]))
        _check(V[None], pax, [lam], rtol=TOL3, atol_rel_omega=1e-7)


def test_antipodal_pole():
    # -p inside the triangle (the lobe points away from it): sigma = -1 branch
    V = BASE_TRI * 0.1 + np.array([0, 0, -0.05])  # large solid angle
    cen = _unit(V.mean(0))
    for lam in (0.05, 0.5, 3.0):
        _check(V[None], -cen[None], [lam], rtol=5e-2, atol_rel_omega=1e-6)
    assert run_S(V[None], -cen[None], [100.0])[0] == 0.0


def test_width_one_and_symbolic_loop():
    """Width-1 inputs broadcast; the kernel traces inside a symbolic dr.while_loop."""
    V, p, lam = random_cases(8, seed=7)
    S_ref = run_S(V, p, lam)
    one = [float(run_S(V[i:i + 1], p[i:i + 1], lam[i:i + 1])[0]) for i in range(2)]
    assert np.allclose(one, S_ref[:2], rtol=1e-13)
    # loop over the 8 triangles per lane (4 lanes), accumulating S
    nl = 4
    flat = [mi.Float64(V[:, k, j]) for k in range(3) for j in range(3)]
    pf = [mi.Float64(p[:, j]) for j in range(3)]
    lf = mi.Float64(lam)
    pax = mi.Vector3d(p[0])

    def body(i, acc):
        g = lambda arr: dr.gather(mi.Float64, arr, i)  # noqa: E731
        a = mi.Vector3d(g(flat[0]), g(flat[1]), g(flat[2]))
        b = mi.Vector3d(g(flat[3]), g(flat[4]), g(flat[5]))
        c = mi.Vector3d(g(flat[6]), g(flat[7]), g(flat[8]))
        ax = mi.Vector3d(g(pf[0]), g(pf[1]), g(pf[2]))
        acc += sg_triangle_integral(a, b, c, ax, g(lf), pieces=3)
        return i + 1, acc

    del pax
    i, acc = dr.while_loop((dr.zeros(mi.UInt32, nl), dr.zeros(mi.Float64, nl)),
                           lambda i, acc: i < 8, body)
    assert np.allclose(acc.numpy(), S_ref.sum(), rtol=1e-12)


def _curved_patch_cases(n, seed, distance=(0.1, 3.0), radius=(0.0, 0.3)):
    """Random small triangles of a curved mirror (vertex normals of a sphere of radius R, concave
    or convex) lit by a point light, seen by receivers near their reflected centroid ray at
    `distance` (scene units; the triangles are 0.02-0.1 across): (vertices, vertex normals,
    light, receiver, sharpness) per case, only those whose triangle the receiver sees with an
    angular radius (to the farthest vertex) within `radius` (rad)."""
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < n:
        h = rng.uniform(0.02, 0.1)
        R = rng.choice([-1.0, 1.0]) * np.exp(rng.uniform(np.log(0.3), np.log(3.0)))
        phi = rng.uniform(0, 2 * np.pi) + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
        V = h * np.stack([np.cos(phi), np.sin(phi), np.zeros(3)], 1)
        normals = _unit(np.array([[0.0, 0.0, R]]) - V) * np.sign(R)
        light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 2.0)])
        lam = float(np.exp(rng.uniform(np.log(10.0), np.log(3000.0))))
        c = V.mean(0)
        n_c = _unit(normals.mean(0))
        i = _unit(light - c)
        axis = 2 * (i @ n_c) * n_c - i
        x = c + axis * np.exp(rng.uniform(*np.log(distance)))
        x += _unit(rng.normal(size=3)) * rng.uniform(0, 1.5 / np.sqrt(lam)) * np.linalg.norm(x - c)
        r = np.arccos(np.clip(_unit(V - x) @ _unit(c - x), -1, 1)).max()
        if radius[0] <= r < radius[1] and (x - c) @ np.cross(V[1] - V[0], V[2] - V[0]) > 0:
            cases.append((V, normals, light, x, lam))
    return cases


def _focused_errors(cases):
    """Relative errors (focused, constant axis) of the lobe's integral over each case's triangle
    (``_curved_patch_cases``) against a quadrature of the reflected lobe with its own axis
    reflect(l(y), n(y)) at every point y (interpolated normal, exact light direction): with
    one_bounce._focused's warp, and with the constant centroid axis it replaces."""
    from mitsuba_sgreflect import geometry, reflected_light
    V, normals, light, x, lam = (np.array(a) for a in zip(*cases))
    bary = geometry.stratified_barycentrics(250 * 250)
    truth = []
    for Vc, nc, lc, xc, lc_lam in zip(V, normals, light, x, lam):
        Y = bary @ Vc
        l, n = _unit(lc - Y), _unit(bary @ nc)
        axes = _unit(2 * np.einsum("ij,ij->i", l, n)[:, None] * n - l)
        d = Y - xc
        r2 = np.einsum("ij,ij->i", d, d)
        w = d / np.sqrt(r2)[:, None]
        area = 0.5 * np.linalg.norm(np.cross(Vc[1] - Vc[0], Vc[2] - Vc[0]))
        g = np.exp(lc_lam * (np.einsum("ij,ij->i", -w, axes) - 1))
        truth.append(np.sum(g * np.abs(w[:, 2]) / r2) * area / len(Y))
    truth = np.array(truth)

    tris = geometry.Triangles(V, normals, np.zeros(len(V)))
    c = tris.centroids
    i = _unit(light - c)
    n_c = tris.shading_normals
    axis = 2 * np.einsum("ij,ij->i", i, n_c)[:, None] * n_c - i
    deviation = reflected_light.vertex_axis_deviation(tris, np.arange(len(V)), i, np.linalg.norm(light - c, axis=1),
                                                      np.ones(len(V)), axis)
    a = [_v3(V[:, k] - x) for k in range(3)]
    w_c = _v3f(_unit(c - x))
    T = one_bounce._Reflector(a=a, centroid=None, targets=None, normal=None, w=w_c,
                              cos_radius=one_bounce._cos_to_farthest(w_c, a), height=None, off_plane=None)
    p, sharpness = _v3f(-axis), mi.Float(lam.astype(np.float32))
    F = one_bounce._focused(T, p, [_v3f(deviation[:, k]) for k in range(3)])
    S_warped = mi.Float(sg_triangle_integral(*F.T.a, mi.Vector3d(p), mi.Float64(sharpness)))
    S = F.integral(S_warped, dr.exp(sharpness * (dr.dot(F.T.w, p) - 1.0))).numpy()
    assert np.all(np.isfinite(S))
    return np.abs(S / truth - 1), np.abs(run_S(V - x[:, None], -axis, lam) / truth - 1)


def test_focused_triangle_against_quadrature_of_the_varying_axis():
    """A curved mirror's lobe axis varies over each triangle (vertex normals, light direction per
    point). one_bounce._focused warps the triangle so that the axis is fixed over it and scales
    the SG integral by the ratio of solid angles (``_focused_errors``), for triangles seen within
    0.3 rad, where the warp is whole."""
    focused, constant = _focused_errors(_curved_patch_cases(40, seed=3))
    f90, c90 = np.percentile(focused, 90), np.percentile(constant, 90)
    print(f"relative error p50 / p90 / max: focused {np.median(focused):.4f} / {f90:.4f} / {focused.max():.4f}, "
          f"constant axis {np.median(constant):.3f} / {c90:.3f} / {constant.max():.3f}")
    assert np.median(focused) < 0.01 and f90 < 0.05 and focused.max() < 0.2    # measured 0.0064, 0.028, 0.13
    assert c90 > 10 * f90          # what the test would see without the warp (measured 1.36)


def test_focus_fades_out_over_triangles_seen_wide(monkeypatch):
    """A receiver next to a curved mirror's triangle (seen wider than 1 rad) sees most of it
    toward its nearest part, where the axis hardly varies: the first-order warp's one ratio of
    solid angles is wrong there, and one_bounce.FOCUS_RADIUS fades it out. Against the same
    quadrature, the faded warp is closer to the truth than the whole warp would be."""
    cases = _curved_patch_cases(30, seed=5, distance=(0.005, 0.05), radius=(1.0, 1.6))
    faded, constant = _focused_errors(cases)
    monkeypatch.setattr(one_bounce, "_FOCUS_COS", (-2.0, -3.0))      # the warp whole at any width
    whole, _ = _focused_errors(cases)
    stats = lambda e: f"{np.median(e):.3f} / {np.percentile(e, 90):.3f}"
    print(f"relative error p50 / p90: faded {stats(faded)}, whole {stats(whole)}, constant axis {stats(constant)}")
    assert np.median(faded) < 0.7 * np.median(whole) and np.percentile(faded, 90) < np.percentile(whole, 90)
