"""SG algebra (mitsuba_sgreflect.sg) against independent float64 numpy quadrature and Mitsuba's own
microfacet and Fresnel functions."""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

mi.set_variant("llvm_ad_rgb")

from mitsuba_sgreflect import sg  # noqa: E402

RNG = np.random.default_rng(7)


# ----------------------------------------------------------------------------- helpers (float64)

def fibonacci_sphere(n):
    """n nearly uniform unit vectors (n, 3); each has the weight 4 pi / n."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def zonal_integral(f, sharp_hint):
    """2 pi * int_{-1}^{1} f(c) dc by composite Gauss-Legendre, panels graded towards c = 1."""
    t = np.concatenate([[0.0], np.geomspace(1e-3 / max(sharp_hint, 1.0), 2.0, 80)])
    x, w = np.polynomial.legendre.leggauss(24)
    a, b = t[:-1, None], t[1:, None]
    tt = 0.5 * (b - a) * x + 0.5 * (a + b)
    return 2.0 * math.pi * float((f(1.0 - tt) * 0.5 * (b - a) * w).sum())


def random_unit(n):
    v = RNG.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def V3d(a):
    a = np.atleast_2d(a)
    return mi.Vector3d(a[:, 0], a[:, 1], a[:, 2])


def V3f(a):
    a = np.atleast_2d(a)
    return mi.Vector3f(a[:, 0], a[:, 1], a[:, 2])


def np3(v):
    return np.asarray(v.numpy(), dtype=np.float64).T   # (N, 3)


def sg_np(w, p, lam):
    return np.exp(lam * (w @ p - 1.0))


# ----------------------------------------------------------------------------- expm1 / phi1

@pytest.mark.parametrize("Float,tol", [(mi.Float, 2e-7), (mi.Float64, 1e-15)])
def test_expm1_phi1(Float, tol):
    z = np.concatenate([-np.geomspace(1e-9, 80, 60), [0.0], np.geomspace(1e-9, 40, 60)])
    z = np.asarray(Float(z).numpy(), dtype=np.float64)          # the inputs as the type holds them
    got = sg.expm1_stable(Float(z)).numpy()
    ref = np.expm1(z)
    assert np.all(np.abs(got - ref) <= 2 * tol * np.maximum(np.abs(ref), 1e-300) + 1e-300)
    ph = sg.phi1(Float(z)).numpy()
    ref_ph = np.where(z == 0, 1.0, np.expm1(z) / np.where(z == 0, 1.0, z))
    assert np.allclose(ph, ref_ph, rtol=2 * tol, atol=0)


# ----------------------------------------------------------------------------- eval, product

def test_eval_and_reflect():
    p = random_unit(200)
    w = random_unit(200)
    lam = 10 ** RNG.uniform(-3, 4, 200)
    got = sg.sg_eval(V3d(w), V3d(p), mi.Float64(lam)).numpy()
    assert np.allclose(got, np.exp(lam * (np.sum(w * p, 1) - 1.0)), rtol=1e-9, atol=1e-300)
    n = random_unit(200)
    r = np3(sg.reflect(V3d(w), V3d(n)))
    assert np.allclose(r, 2 * np.sum(w * n, 1)[:, None] * n - w, atol=1e-14)


def test_product_pointwise():
    """G1 G2 = exp(log_amp) G(p, lam) at quadrature points, float64, sharpness up to 2e4."""
    n = 64
    p1, p2 = random_unit(n), random_unit(n)
    p2[:16] = p1[:16] + 0.05 * random_unit(16)               # nearby lobes too
    p2 /= np.linalg.norm(p2, axis=1, keepdims=True)
    l1, l2 = 10 ** RNG.uniform(-3, 4.3, n), 10 ** RNG.uniform(-3, 4.3, n)
    axis, lam, log_amp = sg.sg_product(V3d(p1), mi.Float64(l1), V3d(p2), mi.Float64(l2))
    axis, lam, log_amp = np3(axis), lam.numpy(), log_amp.numpy()
    assert np.allclose(np.linalg.norm(axis, axis=1), 1.0, atol=1e-14)
    assert np.all(log_amp <= 0.0)
    w = fibonacci_sphere(2000)
    for j in range(n):
        lhs_log = l1[j] * (w @ p1[j] - 1) + l2[j] * (w @ p2[j] - 1)
        rhs_log = log_amp[j] + lam[j] * (w @ axis[j] - 1)
        keep = lhs_log > -700
        # compare in the log domain, relative to the size of the terms
        assert np.allclose(lhs_log[keep], rhs_log[keep], rtol=0, atol=1e-9 * (l1[j] + l2[j] + 1))


def test_product_degenerate():
    """Constant lobes and equal antipodal lobes give a constant product with axis = axis1."""
    p = np.array([[0.0, 0.6, 0.8]])
    axis, lam, log_amp = sg.sg_product(V3d(p), mi.Float64(0.0), V3d(-p), mi.Float64(0.0))
    assert np.allclose(np3(axis), p) and lam.numpy()[0] == 0 and log_amp.numpy()[0] == 0
    axis, lam, log_amp = sg.sg_product(V3d(p), mi.Float64(5.0), V3d(-p), mi.Float64(5.0))
    assert np.allclose(np3(axis), p) and lam.numpy()[0] < 1e-12
    assert np.isclose(log_amp.numpy()[0], -10.0, rtol=1e-12)       # = -2 lambda1
    for Float, V in ((mi.Float, V3f), (mi.Float64, V3d)):           # finite in both precisions
        axis, lam, log_amp = sg.sg_product(V(p), Float(3.0), V(-p), Float(3.0))
        assert np.all(np.isfinite(np3(axis))) and np.isfinite(log_amp.numpy()).all()


def test_product_float32_stable():
    """ALGORITHM.md §2.2: lambda1 = 2e4, lambda2 = 3e4, gamma = 1e-3 in float32."""
    g = 1e-3
    p1, p2 = np.array([[0.0, 0.0, 1.0]]), np.array([[math.sin(g), 0.0, math.cos(g)]])
    l1, l2 = 2e4, 3e4
    lam_exact = math.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * math.cos(g))
    ref = -2.0 * l1 * l2 * (2.0 * math.sin(g / 2) ** 2) / (lam_exact + l1 + l2)   # exact identity
    _, lam32, log32 = sg.sg_product(V3f(p1), mi.Float(l1), V3f(p2), mi.Float(l2))
    assert abs(log32.numpy()[0] - ref) < 1e-6 * abs(ref)
    naive = np.float32(lam32.numpy()[0]) - np.float32(l1) - np.float32(l2)
    assert abs(naive - ref) > 0.1 * abs(ref)                      # the naive form is useless here


# ----------------------------------------------------------------------------- integrals

@pytest.mark.parametrize("lam", [0.0, 1e-6, 1e-3, 0.5, 3.0, 50.0, 1e3, 1e4])
def test_sphere_integral(lam):
    ref = zonal_integral(lambda c: np.exp(lam * (c - 1.0)), lam)
    assert np.isclose(sg.sg_sphere_integral(mi.Float64(lam)).numpy()[0], ref, rtol=1e-11)
    assert np.isclose(sg.sg_sphere_integral(mi.Float(lam)).numpy()[0], ref, rtol=3e-7)
    if lam <= 50:   # a plain 2-D quadrature agrees too
        w = fibonacci_sphere(200000)
        fib = sg_np(w, np.array([0.0, 0.0, 1.0]), lam).sum() * 4 * math.pi / len(w)
        assert np.isclose(fib, ref, rtol=1e-6)


def test_inner_product():
    w = fibonacci_sphere(400000)
    dw = 4 * math.pi / len(w)
    p1, p2 = random_unit(12), random_unit(12)
    p2[:6] = p1[:6] + 0.1 * random_unit(6)
    p2 /= np.linalg.norm(p2, axis=1, keepdims=True)
    l1, l2 = 10 ** RNG.uniform(-2, 2.3, 12), 10 ** RNG.uniform(-2, 2.3, 12)
    got = sg.sg_inner_product(V3d(p1), mi.Float64(l1), V3d(p2), mi.Float64(l2)).numpy()
    for j in range(12):
        ref = (sg_np(w, p1[j], l1[j]) * sg_np(w, p2[j], l2[j])).sum() * dw
        assert np.isclose(got[j], ref, rtol=1e-5, atol=1e-12)


def test_inner_product_no_overflow():
    """The sinh form overflows above lambda ~ 88 in float32; this one must not."""
    p = np.array([[0.0, 0.0, 1.0]] * 3)
    q = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8], [0.0, 0.0, -1.0]])
    got = sg.sg_inner_product(V3f(p), mi.Float(1e4), V3f(q), mi.Float(1e4)).numpy()
    assert np.all(np.isfinite(got))
    assert np.isclose(got[0], 2 * math.pi / 2e4, rtol=1e-6)
    assert got[1] == 0.0 and got[2] >= 0.0 and got[2] < 1e-30


def test_symbolic_loop():
    """No data-dependent control flow: the functions trace inside a symbolic loop."""
    def body(i, acc):
        a = dr.normalize(mi.Vector3f(1.0, 0.0, mi.Float(i) + 1.0))
        _, lam, log_amp = sg.sg_product(a, mi.Float(10.0), mi.Vector3f(0, 0, 1), mi.Float(20.0))
        acc += dr.exp(log_amp) * sg.sg_sphere_integral(lam)
        return i + 1, acc

    i, acc = dr.while_loop((mi.UInt32(0, 0), mi.Float(0.0, 0.0)), lambda i, acc: i < 3, body,
                           mode="symbolic")
    ref = sum(sg.sg_inner_product(dr.normalize(mi.Vector3f(1.0, 0.0, k + 1.0)), mi.Float(10.0),
                                  mi.Vector3f(0, 0, 1), mi.Float(20.0)).numpy()[0] for k in range(3))
    assert np.allclose(acc.numpy(), ref, rtol=1e-6)


# ----------------------------------------------------------------------------- BRDF fits, warp

ALPHAS = [0.05, 0.1, 0.3, 0.5, 0.8]


def _ndf(c, a, dist):
    """Exact normalised NDF D(h) at cos(theta_h) = c."""
    t2 = (1 - c * c) / (c * c)
    if dist == "beckmann":
        return np.exp(-t2 / (a * a)) / (math.pi * a * a * c ** 4)
    return a * a / (math.pi * (c * c * (a * a - 1) + 1) ** 2)


@pytest.mark.parametrize("dist", ["beckmann", "ggx"])
def test_ndf_lobes_fit_the_ndf(dist):
    """The SG lobes' sum against the exact NDF: shape (energy-weighted relative L2) and
    normalisation int D (n.h) dh = 1, by quadrature in theta."""
    lam, mu = sg.ndf_lobes(ALPHAS, np.full(len(ALPHAS), dist == "ggx"))
    th = np.linspace(0, math.pi / 2, 20001)[1:]
    c, w = np.cos(th), np.sin(th) * np.cos(th) * (th[1] - th[0]) * 2 * math.pi
    for a, l, m in zip(ALPHAS, lam, mu):
        fit = (m[:, None] * np.exp(l[:, None] * (c - 1))).sum(axis=0)
        d = _ndf(c, a, dist)
        l2 = math.sqrt(np.sum(w * (fit - d) ** 2) / np.sum(w * d * d))
        norm = np.sum(w * fit)
        if dist == "ggx":       # the single lobe's 24-28 % shape error is gone; measured l2 <= 0.03
            assert l2 < 0.04 and abs(norm - 1) < 0.01, (a, l2, norm)
            # the long tail, out to tan(theta) = 3 alpha (70 % of the energy lies inside it, and
            # a glossy receiver sees a reflector's mirror image there): within 15 % of D
            # (the two-lobe fit was 41 % off there at alpha = 0.1)
            tail = np.tan(th) <= 3 * a
            assert np.all(np.abs(fit[tail] / d[tail] - 1) < 0.15), a
        else:                   # one lobe, 2/alpha^2 and 1/(pi alpha^2): good while alpha is small
            assert np.all(m[1:] == 0) and np.isclose(l[0], 2 / a ** 2) and np.isclose(m[0], 1 / (math.pi * a * a))
            assert (l2 < 0.1 and abs(norm - 1) < 0.05) or a > 0.4, (a, l2, norm)


def test_warp_matches_ndf_near_peak():
    """The warped lobe approximates D_SG(h(i)) as a function of the light direction i."""
    n = np.array([0.0, 0.0, 1.0])
    lam_d = 200.0
    for theta_o in (0.0, 0.4, 0.8):
        o = np.array([math.sin(theta_o), 0.0, math.cos(theta_o)])
        axis, lam_w = sg.warp_ndf_lobe(V3d(o), V3d(n), mi.Float64(lam_d))
        axis, lam_w = np3(axis)[0], lam_w.numpy()[0]
        assert np.allclose(axis, 2 * o @ n * n - o) and np.isclose(lam_w, lam_d / (4 * math.cos(theta_o)))
        # peak: h(axis) = n, both are 1
        w = fibonacci_sphere(400000)
        w = w[w @ axis > math.cos(4.0 / math.sqrt(lam_w))]          # 4 lobe widths around the axis
        h = (w + o) / np.linalg.norm(w + o, axis=1, keepdims=True)
        d_true = np.exp(lam_d * (h @ n - 1.0))
        d_warp = np.exp(lam_w * (w @ axis - 1.0))
        close = w @ axis > math.cos(0.5 / math.sqrt(lam_w))        # within half a lobe width
        # measured: 3e-5 / 0.009 / 0.045 (the true warped lobe is anisotropic off normal view)
        assert np.max(np.abs(d_warp[close] - d_true[close])) < {0.0: 1e-4, 0.4: 0.015, 0.8: 0.06}[theta_o]
        # same solid-angle integral (the warp keeps the lobe's area): measured +0.5 %
        assert abs(d_warp.sum() / d_true.sum() - 1.0) < 0.01


def test_warp_stretch_follows_the_anisotropic_warped_ndf():
    """Off normal view the warped NDF is broader in the plane of incidence than across it
    (sg.WarpStretch); the stretched lobe follows it where the isotropic one cannot, and keeps the
    same peak and integral over the sphere."""
    n, lam_d = np.array([0.0, 0.0, 1.0]), 200.0
    for theta_o in (0.8, 1.2):
        o = np.array([math.sin(theta_o), 0.0, math.cos(theta_o)])
        axis, lam_w = sg.warp_ndf_lobe(V3d(o), V3d(n), mi.Float64(lam_d))
        stretch = sg.WarpStretch.of(axis, V3d(n), mi.Float64(math.sqrt(math.cos(theta_o))))
        axis, lam_w = np3(axis)[0], lam_w.numpy()[0]
        w = fibonacci_sphere(400000)
        w = w[w @ axis > math.cos(6.0 / math.sqrt(lam_w * math.cos(theta_o)))]
        h = (w + o) / np.linalg.norm(w + o, axis=1, keepdims=True)
        d_true = np.exp(lam_d * (h @ n - 1.0)) * 4 * (o @ n) / (4 * (h @ o))   # per solid angle of w, peak 1
        pre = np3(stretch.pre(V3d(w)))
        length = np.linalg.norm(pre, axis=1)
        d_stretched = np.exp(lam_w * (pre @ axis / length - 1.0)) / length ** 3
        d_iso = np.exp(lam_w * (w @ axis - 1.0))
        err = lambda d, truth=d_true: np.max(np.abs(d - truth))
        # measured (largest error, the peak being 1): at 0.8 rad 0.045 against the isotropic 0.18,
        # at 1.2 rad 0.13 against 0.50
        assert err(d_stretched) < 0.3 * err(d_iso)
        assert err(d_stretched) < {0.8: 0.06, 1.2: 0.16}[theta_o]
        assert abs(d_stretched.sum() / d_true.sum() - 1.0) < 0.01


def test_stretched_lobe_bounds_hold_and_are_tight():
    """sg.stretched_sg_max / _min bound the stretched lobe (as WarpStretch maps it) over every
    azimuth beyond / within an angle, checked on a dense (theta, phi) grid; the upper bound is the
    grid's maximum (the Jacobian lets broad lobes peak off their axis, which the old bound
    s^-3 G(lambda s^2) covered 2.5x too loosely at the median)."""
    rng = np.random.default_rng(5)
    n = 1500
    lam, s = 10 ** rng.uniform(-2, 5, n), rng.uniform(0.14, 1, n)
    angle = rng.uniform(-0.3, math.pi + 0.3, n)
    hi = sg.stretched_sg_max(mi.Float(lam), mi.Float(s), mi.Float(angle)).numpy()
    lo = sg.stretched_sg_min(mi.Float(lam), mi.Float(s), mi.Float(angle)).numpy()
    grid = np.linspace(0, math.pi, 1001)
    phi = np.concatenate([[0, math.pi / 2], rng.uniform(0, 2 * math.pi, 30)])[None, :]
    tight = []
    for i in range(n):
        a = np.clip(angle[i], 0, math.pi)
        theta = np.append(grid, a)[:, None]
        pre = np.stack(np.broadcast_arrays(s[i] * np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi) / s[i],
                                           np.cos(theta)), -1)
        length = np.linalg.norm(pre, axis=-1)
        value = np.exp(lam[i] * (pre[..., 2] / length - 1)) / length ** 3
        sup, inf = value[theta[:, 0] >= a].max(), value[theta[:, 0] <= a].min()
        assert sup <= hi[i] * 1.001 + 1e-30 and lo[i] <= inf * 1.001 + 1e-30, (lam[i], s[i], angle[i])
        if sup > 1e-4 and angle[i] < 1.5:
            tight.append(hi[i] / sup)
    assert np.median(tight) < 1.01


def test_warp_grazing_is_finite():
    axis, lam = sg.warp_ndf_lobe(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 0, 1), mi.Float(100.0))
    assert np.isclose(lam.numpy()[0], 100.0 / 4e-4) and np.all(np.isfinite(axis.numpy()))


# ----------------------------------------------------------------------------- Mitsuba's functions

@pytest.mark.parametrize("dist", ["beckmann", "ggx"])
@pytest.mark.parametrize("alpha", [0.05, 0.3, 0.8])
def test_smith_g1_matches_mitsuba(dist, alpha):
    cos = np.concatenate([np.linspace(0.005, 1.0, 200), [1e-4, 1e-3]])
    v = mi.Vector3f(np.sqrt(np.maximum(1 - cos * cos, 0)), 0.0, cos)
    kind = mi.MicrofacetType.GGX if dist == "ggx" else mi.MicrofacetType.Beckmann
    ref = mi.MicrofacetDistribution(kind, alpha).smith_g1(v, mi.Vector3f(0, 0, 1)).numpy()
    got = sg.smith_g1(mi.Float(cos), mi.Float(alpha), dist).numpy()
    assert np.allclose(got, ref, atol=2e-6)
    flag = 1.0 if dist == "ggx" else 0.0
    got_mask = sg.smith_g1(mi.Float(cos), mi.Float(alpha), mi.Float(flag)).numpy()
    assert np.allclose(got_mask, ref, atol=2e-6)
    got64 = sg.smith_g1(mi.Float64(cos), mi.Float64(alpha), dist).numpy()
    assert np.allclose(got64, ref, atol=2e-6)
    # below the surface: 0 (Mitsuba would mirror the direction when m is on the same side)
    assert np.all(sg.smith_g1(mi.Float([-0.5, 0.0]), mi.Float(alpha), dist).numpy() == 0.0)


@pytest.mark.parametrize("dist", ["beckmann", "ggx"])
def test_outgoing_factor_falls_from_grazing_to_normal(dist):
    """G1(n.r)/(n.r), Mitsuba's smith_g1 over the cosine: what the reflector's radiance holds
    toward each receiver. The cut's bound takes it at the ends of a cosine range, so it must fall
    monotonically over (0, 1]; it is bounded at grazing and 0 behind the surface."""
    from mitsuba_sgreflect.reflected_light import outgoing_factor
    c = np.linspace(1e-3, 1.0, 2000)
    for alpha in (0.01, 0.1, 0.3, 0.6, 1.0):
        ours = outgoing_factor(mi.Float(c), mi.Float(alpha), mi.Bool(dist == "ggx")).numpy()
        dist_mi = mi.MicrofacetDistribution(getattr(mi.MicrofacetType, dist.capitalize() if dist == "beckmann"
                                                    else "GGX"), alpha)
        w = mi.Vector3f(np.sqrt(1 - c * c), 0 * c, c)
        g1 = dist_mi.smith_g1(w, mi.Vector3f(0, 0, 1)).numpy()
        assert np.allclose(ours, g1 / c, rtol=2e-3, atol=1e-4), alpha
        assert np.all(np.diff(ours) <= 1e-5 * ours[:-1]), alpha
        assert ours[0] < 4.0 / alpha and np.isclose(ours[-1], 1.0, atol=1e-5)
    behind = outgoing_factor(mi.Float(-0.3, 0.0), mi.Float(0.1), mi.Bool(dist == "ggx")).numpy()
    assert np.all(behind == 0)


def test_fresnel_dielectric_limit():
    cos = np.linspace(0.0, 1.0, 101)
    for eta in (1.05, 1.33, 1.5, 2.4):
        ref = mi.fresnel(mi.Float(cos), eta)[0].numpy()
        got = sg.fresnel_complex(mi.Float(cos), mi.Color3f(eta), mi.Color3f(0.0)).numpy()
        assert np.allclose(got, ref[None, :], atol=2e-6)
        got64 = sg.fresnel_complex(mi.Float64(cos), mi.Vector3d(eta), mi.Vector3d(0.0)).numpy()
        assert np.allclose(got64, ref[None, :], atol=2e-6)
    # inside a denser medium (eta < 1): total internal reflection beyond the critical angle
    ref = mi.fresnel(mi.Float(cos), 1 / 1.5)[0].numpy()
    got = sg.fresnel_complex(mi.Float(cos), mi.Float(1 / 1.5), mi.Float(0.0)).numpy()
    assert np.allclose(got, ref, atol=2e-6)


def test_fresnel_conductor_matches_mitsuba():
    cos = np.linspace(0.0, 1.0, 101)
    eta = [0.143, 0.375, 1.442, 0.2, 0.0]          # gold (rgb) and two more
    k = [3.983, 2.386, 1.603, 3.9, 1.0]            # eta = 0, k = 1: Mitsuba's ideal mirror
    for e, kk in zip(eta, k):
        ref = mi.fresnel_conductor(mi.Float(cos), mi.Complex2f(e, kk)).numpy()
        got = sg.fresnel_complex(mi.Float(cos), mi.Color3f(e), mi.Color3f(kk)).numpy()
        assert np.allclose(got, ref[None, :], atol=3e-6), (e, kk)
    got = sg.fresnel_complex(mi.Float(cos), mi.Color3f(eta[:3]), mi.Color3f(k[:3])).numpy()
    for c in range(3):
        ref = mi.fresnel_conductor(mi.Float(cos), mi.Complex2f(eta[c], k[c])).numpy()
        assert np.allclose(got[c], ref, atol=3e-6)
    assert np.allclose(sg.fresnel_complex(mi.Float(cos), mi.Float(0.0), mi.Float(1.0)).numpy(), 1.0)


def _within(x, angle, rng):
    """Unit vectors (k, 3) at angles up to `angle` (k,) from unit vectors x (k, 3), a third of
    them at `angle` itself."""
    k = len(x)
    side = np.cross(x, rng.normal(size=(k, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    a = angle * np.where(rng.uniform(size=k) < 1 / 3, 1.0, rng.uniform(size=k))
    return np.cos(a)[:, None] * x + np.sin(a)[:, None] * side


def _frame(axis, normal):
    """WarpStretch's frame, written again in numpy: b = normalised normal x axis, t = b x axis."""
    b = np.cross(normal, axis)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return np.cross(b, axis), b


def test_stretched_lobe_range_over_a_cone_holds_every_member_and_is_tight():
    """sg.stretched_sg_range bounds the stretched lobes of every member a tree node stands for
    (axis, normal within their cones, so the frame turned by up to sg.frame_turn; stretch and
    sharpness within their ranges) over a cone of directions, checked by sampling members and
    directions; with one member and a narrow cone it is close to the lobe's own value, where
    the any-azimuth bound (stretched_sg_max) is not."""
    rng = np.random.default_rng(11)
    n = 600
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)
    p, normal = unit(rng.normal(size=(n, 3))), unit(rng.normal(size=(n, 3)))
    a = unit(p + rng.uniform(0, 1.5, (n, 1)) * unit(rng.normal(size=(n, 3))))     # the cone's axis
    beta = 10 ** rng.uniform(-3, -0.3, n)
    lam_lo = 10 ** rng.uniform(-1, 3.5, n)
    lam_hi = lam_lo * rng.choice([1.0, 1.5], n)
    s_lo = rng.uniform(0.15, 1.0, n)
    s_hi = np.minimum(1.0, s_lo * rng.choice([1.0, 1.3], n))
    turn_p, turn_n = (rng.choice([0.0, 0.01, 0.1], n) for _ in range(2))
    # a node whose normal is its lobe's axis has no frame; its members (normals turned) have any
    along = rng.uniform(size=n) < 0.1
    normal[along], turn_n[along] = p[along], 0.05
    V = lambda x: mi.Vector3f(*(x[:, i] for i in range(3)))
    F = mi.Float
    stretch = sg.WarpStretch.of(V(p), V(normal), F(s_lo))
    turn = sg.frame_turn(V(p), V(normal), F(turn_p), F(turn_n)).numpy()
    lo, hi = (x.numpy() for x in sg.stretched_sg_range(F(lam_lo), F(lam_hi), F(s_lo), F(s_hi), stretch, V(p), V(a),
                                                      F(beta), F(turn_p), F(turn)))
    with np.errstate(invalid="ignore"):
        t0, b0 = _frame(p, normal)
    assert np.all(turn[along] == np.float32(math.pi))
    for _ in range(10):                 # ten draws of every node's members, thirty of directions each
        p_m, n_m = _within(p, turn_p, rng), _within(normal, turn_n, rng)
        t_m, b_m = _frame(p_m, n_m)
        frame_turn = np.maximum(np.arccos(np.clip((t_m * t0).sum(1), -1, 1)),
                                np.arccos(np.clip((b_m * b0).sum(1), -1, 1)))
        assert not np.any(frame_turn > turn + 1e-4)        # (NaN where the node has no frame)
        s_m = rng.uniform(s_lo, s_hi)
        lam_m = rng.uniform(lam_lo, lam_hi)
        for _ in range(30):
            w = _within(a, beta, rng)
            pre = (w + (s_m - 1)[:, None] * (w * t_m).sum(1, keepdims=True) * t_m
                   + (1 / s_m - 1)[:, None] * (w * b_m).sum(1, keepdims=True) * b_m)
            length = np.linalg.norm(pre, axis=1)
            value = np.exp(lam_m * ((pre * p_m).sum(1) / length - 1)) / length ** 3
            assert np.all(value <= hi * 1.001 + 1e-30) and np.all(value >= lo * 0.999 - 1e-30)
    # one member, a cone of 0.01 rad: the lobe at the cone's axis against both upper bounds
    normal = unit(rng.normal(size=(n, 3)))
    t0, b0 = _frame(p, normal)
    beta, s1, lam = np.full(n, 0.01), rng.uniform(0.15, 0.9, n), 10 ** rng.uniform(-1, 2.5, n)
    lo, hi = sg.stretched_sg_range(F(lam), F(lam), F(s1), F(s1), sg.WarpStretch.of(V(p), V(normal), F(s1)), V(p),
                                   V(a), F(beta))
    pre = (a + (s1 - 1)[:, None] * (a * t0).sum(1, keepdims=True) * t0
           + (1 / s1 - 1)[:, None] * (a * b0).sum(1, keepdims=True) * b0)
    length = np.linalg.norm(pre, axis=1)
    at_axis = np.exp(lam * ((pre * p).sum(1) / length - 1)) / length ** 3
    any_azimuth = sg.stretched_sg_max(F(lam), F(s1), F(np.arccos(np.clip((a * p).sum(1), -1, 1)) - beta)).numpy()
    seen = at_axis > 1e-3
    assert seen.sum() > 100
    assert np.median(hi.numpy()[seen] / at_axis[seen]) < 1.1 < np.median(any_azimuth[seen] / at_axis[seen])
    assert np.median(at_axis[seen] / lo.numpy()[seen]) < 1.1
