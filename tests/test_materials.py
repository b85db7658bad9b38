"""Mitsuba BSDF -> SGMaterial (mitsuba_sgreflect.materials) against Mitsuba's own bsdf.eval.

Two versions of the material's BRDF are compared with Mitsuba:
- "form": the BRDF the integrator assumes (materials module docstring) with the exact NDF D_alpha;
- "lobe": the same with D_alpha replaced by the warped SGs of sg.ndf_lobes (what the integrator renders;
  Fresnel and masking evaluated at the actual directions).
All values are f(i, o) * cos(o) in Mitsuba's local frame (normal +z, directions pointing away).
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

mi.set_variant("llvm_ad_rgb")

from mitsuba_sgreflect import materials, sg  # noqa: E402
from mitsuba_sgreflect.materials import SGMaterial, material_from_bsdf, material_table  # noqa: E402

THETA_I = np.radians([0.0, 20.0, 45.0, 70.0])


# ----------------------------------------------------------------------------- helpers

def unit(theta, phi=0.0):
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])


def V(a):
    a = np.atleast_2d(a)
    return mi.Vector3f(a[:, 0], a[:, 1], a[:, 2])


def mitsuba_fcos(bsdf, wi, wo, type_mask=mi.BSDFFlags.All):
    """Mitsuba's bsdf.eval (f * cos_o) for direction arrays (N, 3), local frame, uv = (0.5, 0.5)."""
    wi = np.broadcast_to(wi, wo.shape)
    si = dr.zeros(mi.SurfaceInteraction3f, len(wo))
    si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = V(wi)
    ctx = mi.BSDFContext()
    ctx.type_mask = type_mask
    return np.asarray(bsdf.eval(ctx, si, V(wo)).numpy(), dtype=np.float64).T   # (N, 3)


def ndf(h_cos, alpha, distribution):
    c2 = h_cos * h_cos
    if distribution == "ggx":
        return alpha ** 2 / (math.pi * (c2 * (alpha ** 2 - 1.0) + 1.0) ** 2)
    return np.exp(-(1.0 - c2) / (c2 * alpha ** 2)) / (math.pi * alpha ** 2 * c2 * c2)


def implied_fcos(m: SGMaterial, wi, wo, lobe=False, parts=("diffuse", "glossy")):
    """f * cos_o of the SG material (see the module docstring), numpy (N, 3) in, (N, 3) out."""
    wi = np.array(np.broadcast_to(wi, wo.shape), dtype=np.float64)
    wo = np.array(wo, dtype=np.float64)
    if m.twosided:                                  # both below: Mitsuba's twosided flips the frame
        back = (wi[:, 2] < 0) & (wo[:, 2] < 0)
        wi[back, 2] *= -1
        wo[back, 2] *= -1
    ci, co = wi[:, 2], wo[:, 2]
    valid = (ci > 0) & (co > 0)
    ci_s, co_s = np.maximum(ci, 1e-8), np.maximum(co, 1e-8)
    out = np.zeros((len(wo), 3))
    if "diffuse" in parts:
        def trans(c):
            if m.diffuse_eta <= 0:
                return np.ones_like(c)
            return 1.0 - sg.fresnel_complex(mi.Float(c), mi.Float(m.diffuse_eta), mi.Float(0.0)).numpy()
        out += m.diffuse[None, :] / math.pi * (trans(ci_s) * trans(co_s) * co)[:, None]
    if "glossy" in parts:
        h = wi + wo
        h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
        fres = np.asarray(sg.fresnel_complex(mi.Float(np.sum(wi * h, 1)), mi.Color3f(m.eta),
                                             mi.Color3f(m.k)).numpy()).T
        g = (sg.smith_g1(mi.Float(ci_s), mi.Float(m.alpha), m.distribution).numpy()
             * sg.smith_g1(mi.Float(co_s), mi.Float(m.alpha), m.distribution).numpy())
        if lobe:
            lams, mus = sg.ndf_lobes([m.alpha], [m.distribution == "ggx"])
            d = 0.0
            for lam, mu in zip(lams[0], mus[0]):
                axis, lam_w = sg.warp_ndf_lobe(V(wi), mi.Vector3f(0, 0, 1), mi.Float(lam))
                d = d + mu * sg.sg_eval(V(wo), axis, lam_w).numpy()
        else:
            d = ndf(np.clip(h[:, 2], 1e-8, 1.0), m.alpha, m.distribution)
        out += m.specular[None, :] * fres * (d * g / (4.0 * ci_s))[:, None]
    return np.where(valid[:, None], out, 0.0)


def hemisphere(n=4000):
    """Fibonacci directions on the upper hemisphere (n, 3)."""
    k = np.arange(n) + 0.5
    z = 1.0 - k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def around(axis, n_theta_panels=40, n_phi=96):
    """Quadrature of the whole sphere in polar coordinates about ``axis`` (graded towards it):
    directions (N, 3) and weights (N,)."""
    edges = np.concatenate([[0.0], np.geomspace(2e-4, math.pi, n_theta_panels)])
    x, w = np.polynomial.legendre.leggauss(8)
    a, b = edges[:-1, None], edges[1:, None]
    theta = (0.5 * (b - a) * x + 0.5 * (a + b)).ravel()
    wt = (0.5 * (b - a) * w).ravel() * np.sin(theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    local = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    dirs = local @ np.stack([e1, e2, axis])
    return dirs, np.repeat(wt, n_phi) * 2 * math.pi / n_phi


def albedo(fn, wi):
    """int f cos_o dw_o for one wi, quadrature concentrated at the mirror direction."""
    dirs, w = around(np.array([-wi[0], -wi[1], wi[2]]))
    return (fn(wi, dirs) * w[:, None]).sum(axis=0)


def rel(a, b):
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-12)


def load(d):
    return mi.load_dict(d)


# ----------------------------------------------------------------------------- diffuse

def test_diffuse_exact():
    bsdf = load({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.8]}})
    m = material_from_bsdf(bsdf)
    assert m.approximation == "" and np.all(m.specular == 0) and m.diffuse_eta == 0
    assert np.allclose(m.diffuse, [0.2, 0.5, 0.8], atol=1e-7)
    wo = hemisphere(500)
    for t in THETA_I:
        wi = unit(t)
        ref = mitsuba_fcos(bsdf, wi, wo)
        assert np.all(rel(implied_fcos(m, wi, wo), ref) < 1e-5)


def _scale_at(m, bsdf, u, v):
    """materials.texture_scale of SG material m (of `bsdf`) at uv points (u, v) of a surface that
    carries `bsdf`: (diffuse, specular) factors, each (n, 3)."""
    shape = mi.load_dict({"type": "rectangle", "bsdf": bsdf})
    si = dr.zeros(mi.SurfaceInteraction3f, len(u))
    si.uv = mi.Point2f(np.asarray(u, np.float32), np.asarray(v, np.float32))
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.wi = mi.Vector3f(0, 0, 1)
    si.shape = mi.ShapePtr(shape)
    col = lambda a: mi.Color3f(*(float(x) for x in a))
    d, s = materials.texture_scale(si, col(m.diffuse_texture), col(m.specular_texture), True)
    return tuple(np.asarray(c.numpy(), np.float64).reshape(3, -1).T for c in (d, s))


def test_textured_reflectances_are_their_means_times_the_textures_factor():
    """The material keeps the uv mean; texture_scale gives the texture's value over that mean
    (checkerboard: Mitsuba's cells are uv's halves, so (0.25, 0.25) is color0's cell)."""
    c0, c1 = np.array([0.4, 0.1, 0.0]), np.array([0.2, 0.3, 1.0])
    checker = {"type": "checkerboard", "color0": {"type": "rgb", "value": c0.tolist()},
               "color1": {"type": "rgb", "value": c1.tolist()}}
    spec = dict(checker, color0={"type": "rgb", "value": [0.9, 0.5, 0.2]})
    for d in ({"type": "diffuse", "reflectance": checker},
              {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": checker}},
              {"type": "roughplastic", "diffuse_reflectance": checker, "specular_reflectance": spec},
              {"type": "principled", "base_color": checker}):
        bsdf = load(d)
        m = material_from_bsdf(bsdf)
        assert "textured reflectance" not in m.approximation and "textured diffuse_reflectance" not in m.approximation
        mean = (c0 + c1) / 2
        assert np.allclose(m.diffuse_texture, 1.0 / mean, rtol=1e-5), d   # where the mean is 0: 0
        f_d, f_s = _scale_at(m, bsdf, [0.25, 0.75], [0.25, 0.25])
        assert np.allclose(f_d, [c0 / mean, c1 / mean], rtol=1e-4), d
        if d["type"] == "roughplastic":
            s_mean = (np.array([0.9, 0.5, 0.2]) + c1) / 2
            assert np.allclose(f_s, [[0.9, 0.5, 0.2] / s_mean, c1 / s_mean], rtol=1e-4)
        else:
            assert np.all(f_s == 1.0)
    m = material_from_bsdf(load({"type": "diffuse", "reflectance": checker}))
    assert np.allclose(m.diffuse, [0.3, 0.2, 0.5], atol=1e-6)
    data = np.random.default_rng(1).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    bmp = load({"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(data), "raw": True}})
    m = material_from_bsdf(bmp)
    assert np.allclose(m.diffuse, data.reshape(-1, 3).mean(0), atol=2e-3)   # bilinear, wrapped
    f_d, _ = _scale_at(m, bmp, [1 / 16, 11 / 16], [1 / 16, 5 / 16])       # texel centres
    assert np.allclose(f_d * m.diffuse, [data[0, 0], data[2, 5]], rtol=1e-4)
    # uniform reflectance: no texture; a textured roughness stays at its mean, with a note
    assert not material_from_bsdf(load({"type": "diffuse"})).diffuse_texture.any()
    rough = material_from_bsdf(load({"type": "roughconductor", "alpha": dict(checker, color0=0.1, color1=0.3)}))
    assert not rough.specular_texture.any() and "textured alpha replaced by its mean" in rough.approximation


# ----------------------------------------------------------------------------- conductors

ROUGH = [("beckmann", 0.1), ("beckmann", 0.3), ("beckmann", 0.5),
         ("ggx", 0.1), ("ggx", 0.3), ("ggx", 0.5)]


@pytest.mark.parametrize("dist,alpha", ROUGH)
def test_roughconductor(dist, alpha):
    bsdf = load({"type": "roughconductor", "distribution": dist, "alpha": alpha, "material": "Au",
                 "specular_reflectance": {"type": "rgb", "value": [0.9, 0.8, 0.7]}})
    m = material_from_bsdf(bsdf)
    assert m.approximation == "" and m.distribution == dist and np.isclose(m.alpha, alpha)
    assert np.allclose(m.specular, [0.9, 0.8, 0.7], atol=1e-6) and np.all(m.diffuse == 0)
    lam = sg.ndf_lobes([alpha], [dist == "ggx"])[0][0, 0]      # the sharpest lobe sets the width
    for t in THETA_I[:3]:
        wi = unit(t)
        wo = hemisphere(2000)
        ref = mitsuba_fcos(bsdf, wi, wo)
        big = ref.max(axis=1) > 1e-3 * ref.max()
        assert np.all(rel(implied_fcos(m, wi, wo), ref)[big] < 2e-4)        # the form is exact
        # SG lobe: exact at the peak; near it (half a lobe width off) within the stated tolerance
        peak = np.array([[-wi[0], -wi[1], wi[2]]])
        # Beckmann's single lobe is exact at the peak; GGX's lobes, fitted with weight on the long
        # tail, trade a few per cent there for the shape (measured 5.1 % low at alpha 0.1; their L2
        # error is ~3 %, one lobe's 24-28 %: test_sg)
        peak_tol = 1e-4 if dist == "beckmann" else 0.06
        assert np.all(rel(implied_fcos(m, wi, peak, lobe=True), mitsuba_fcos(bsdf, wi, peak)) < peak_tol)
        width = 1.0 / math.sqrt(lam / (4 * math.cos(t)))
        near = np.array([unit(t + s * 0.5 * width, math.pi) if k == 0 else
                         (lambda d: d / np.linalg.norm(d))(peak[0] + s * 0.5 * width * np.array([0, 1.0, 0]))
                         for k in (0, 1) for s in (-1, 1)])
        # measured max over theta_i <= 45 deg: Beckmann 5 / 5 / 8 %, GGX 22 / 22 / 20 % (alpha .1/.3/.5)
        err = rel(implied_fcos(m, wi, near, lobe=True), mitsuba_fcos(bsdf, wi, near)).max()
        assert err < (0.08 if dist == "beckmann" else 0.25), err
        # directional albedo, SG lobe vs Mitsuba (same quadrature). Measured: Beckmann 0.0 / -0.9 /
        # -13 %, GGX +2.3 / +21 / +27 % (single-lobe fit: Beckmann loses its normalisation, GGX
        # keeps energy that Mitsuba's long tails lose to masking and the horizon)
        a_ref = albedo(lambda i, o: mitsuba_fcos(bsdf, i, o), wi)
        a_sg = albedo(lambda i, o: implied_fcos(m, i, o, lobe=True), wi)
        tol = {"beckmann": {0.1: 0.01, 0.3: 0.015, 0.5: 0.14}, "ggx": {0.1: 0.03, 0.3: 0.22, 0.5: 0.28}}
        assert np.all(rel(a_sg, a_ref) < tol[dist][alpha]), (rel(a_sg, a_ref), t)


def test_anisotropic_conductor_note():
    m = material_from_bsdf(load({"type": "roughconductor", "distribution": "ggx",
                                 "alpha_u": 0.1, "alpha_v": 0.4}))
    assert np.isclose(m.alpha, 0.2, rtol=1e-6) and "anisotropic" in m.approximation


def test_smooth_conductor():
    bsdf = load({"type": "conductor", "material": "Cu"})
    m = material_from_bsdf(bsdf)
    assert m.alpha == materials.SMOOTH_ALPHA and "delta mirror" in m.approximation
    ctx = mi.BSDFContext()
    for t in THETA_I[:3]:
        wi = unit(t)
        si = dr.zeros(mi.SurfaceInteraction3f, 1)
        si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
        si.wi = V(wi)
        _, weight = bsdf.sample(ctx, si, mi.Float(0.5), mi.Point2f(0.5, 0.5))
        ref = np.asarray(weight.numpy()).ravel()                    # = F for a delta lobe
        got = albedo(lambda i, o: implied_fcos(m, i, o, lobe=True), wi)
        assert np.all(rel(got, ref) < 0.01), (got, ref)


# ----------------------------------------------------------------------------- plastics

def test_plastic_smooth():
    bsdf = load({"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": [0.1, 0.4, 0.7]},
                 "int_ior": 1.6})
    m = material_from_bsdf(bsdf)
    eta = 1.6 / 1.000277
    fdr = mi.fresnel_diffuse_reflectance(1.0 / eta)
    assert np.isclose(m.diffuse_eta, eta, rtol=1e-6)
    assert np.allclose(m.diffuse, np.array([0.1, 0.4, 0.7]) / ((1 - fdr) * eta ** 2), rtol=1e-5)
    wo = hemisphere(500)
    for t in THETA_I:
        wi = unit(t)
        ref = mitsuba_fcos(bsdf, wi, wo, mi.BSDFFlags.DiffuseReflection)
        assert np.all(rel(implied_fcos(m, wi, wo, parts=("diffuse",)), ref) < 1e-5)
    nl = material_from_bsdf(load({"type": "plastic", "nonlinear": True, "int_ior": 1.6,
                                  "diffuse_reflectance": {"type": "rgb", "value": [0.1, 0.4, 0.7]}}))
    kd = np.array([0.1, 0.4, 0.7])
    assert np.allclose(nl.diffuse, kd / (1 - kd * fdr) / eta ** 2, rtol=1e-5)


@pytest.mark.parametrize("dist,alpha", [("beckmann", 0.1), ("beckmann", 0.3), ("ggx", 0.2)])
def test_roughplastic(dist, alpha):
    bsdf = load({"type": "roughplastic", "distribution": dist, "alpha": alpha,
                 "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.8]}})
    m = material_from_bsdf(bsdf)
    assert m.distribution == dist and np.isclose(m.alpha, alpha) and m.diffuse_eta > 1
    assert "transmittance" in m.approximation
    wo = hemisphere(1000)
    for t in THETA_I:
        wi = unit(t)
        ref_g = mitsuba_fcos(bsdf, wi, wo, mi.BSDFFlags.GlossyReflection)
        big = ref_g.max(axis=1) > 1e-3 * ref_g.max()
        assert np.all(rel(implied_fcos(m, wi, wo, parts=("glossy",)), ref_g)[big] < 2e-4)
        ref_d = mitsuba_fcos(bsdf, wi, wo, mi.BSDFFlags.DiffuseReflection)
        d_err = rel(implied_fcos(m, wi, wo, parts=("diffuse",)), ref_d)
        # rough vs smooth interface transmittance: measured <= 4 % (alpha 0.3) for cos_o > 0.3
        assert np.all(d_err[wo[:, 2] > 0.3] < (0.05 if t < 1.0 else 0.08)), d_err.max()
    # total directional albedo with the SG lobe, theta_i <= 45 deg. Measured max: 0.3 % (Beckmann
    # 0.1), 1.7 % (Beckmann 0.3), 3.8 % (GGX 0.2)
    for t in THETA_I[:3]:
        wi = unit(t)
        a_ref = albedo(lambda i, o: mitsuba_fcos(bsdf, i, o), wi)
        a_sg = albedo(lambda i, o: implied_fcos(m, i, o, lobe=True), wi)
        assert np.all(rel(a_sg, a_ref) < (0.05 if dist == "ggx" else 0.03)), rel(a_sg, a_ref)


# ----------------------------------------------------------------------------- principled

def test_principled_dielectric():
    bsdf = load({"type": "principled", "base_color": {"type": "rgb", "value": [0.2, 0.5, 0.8]},
                 "roughness": 0.5, "metallic": 0.0, "specular": 0.5})
    m = material_from_bsdf(bsdf)
    assert m.distribution == "ggx" and np.isclose(m.alpha, 0.25)
    assert np.allclose(m.diffuse, [0.2, 0.5, 0.8], atol=1e-6) and m.diffuse_eta == 0
    assert np.allclose(m.eta, 1.5, atol=1e-3)                  # specular 0.5 <=> eta 1.5
    for t in THETA_I[:3]:
        wi = unit(t)
        a_ref = albedo(lambda i, o: mitsuba_fcos(bsdf, i, o), wi)
        a_sg = albedo(lambda i, o: implied_fcos(m, i, o, lobe=True), wi)
        assert np.all(rel(a_sg, a_ref) < 0.04), rel(a_sg, a_ref)     # measured <= 2.5 %


def test_principled_metal():
    bsdf = load({"type": "principled", "base_color": {"type": "rgb", "value": [0.9, 0.6, 0.3]},
                 "roughness": 0.4, "metallic": 1.0, "sheen": 0.3})
    m = material_from_bsdf(bsdf)
    assert np.all(m.diffuse == 0) and "sheen" in m.approximation
    # F0 = base colour at normal incidence: the equivalent IOR reproduces it exactly
    f0 = sg.fresnel_complex(mi.Float(1.0), mi.Color3f(m.eta), mi.Color3f(0.0)).numpy().ravel()
    assert np.allclose(f0, [0.9, 0.6, 0.3], atol=1e-5)
    for t in THETA_I[:3]:
        wi = unit(t)
        peak = np.array([[-wi[0], -wi[1], wi[2]]])
        ref = mitsuba_fcos(bsdf, wi, peak)
        # Schlick vs exact Fresnel of the equivalent IOR: measured 1.7 % at 45 deg (19 % at 70 deg)
        assert np.all(rel(implied_fcos(m, wi, peak), ref) < 0.03)
        a_ref = albedo(lambda i, o: mitsuba_fcos(bsdf, i, o), wi)
        a_sg = albedo(lambda i, o: implied_fcos(m, i, o, lobe=True), wi)
        assert np.all(rel(a_sg, a_ref) < 0.08), rel(a_sg, a_ref)     # measured <= 6 %


# ----------------------------------------------------------------------------- twosided, others

def test_twosided_back_side():
    bsdf = load({"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx",
                                              "alpha": 0.3, "material": "Al"}})
    m = material_from_bsdf(bsdf)
    assert m.twosided and m.distribution == "ggx"
    wo = hemisphere(1000)
    for t in THETA_I[:3]:
        for side in (1.0, -1.0):
            wi = unit(t) * np.array([1, 1, side])
            o = wo * np.array([1, 1, side])
            ref = mitsuba_fcos(bsdf, wi, o)
            big = ref.max(axis=1) > 1e-3 * ref.max()
            assert ref.max() > 0
            assert np.all(rel(implied_fcos(m, wi, o), ref)[big] < 2e-4)
    one = material_from_bsdf(load({"type": "roughconductor", "alpha": 0.3}))
    assert not one.twosided
    assert np.all(implied_fcos(one, unit(0.3) * [1, 1, -1], -wo) == 0)


@pytest.mark.parametrize("d", [{"type": "dielectric"}, {"type": "thindielectric"},
                               {"type": "roughdielectric", "alpha": 0.2},
                               {"type": "hair"},
                               {"type": "mask", "opacity": 0.5, "bsdf": {"type": "diffuse"}},
                               {"type": "blendbsdf", "weight": 0.25, "bsdf_0": {"type": "diffuse"},
                                "bsdf_1": {"type": "roughconductor"}}])
def test_other_bsdfs_give_a_note(d):
    m = material_from_bsdf(load(d))
    assert m.approximation != ""
    assert np.all(np.isfinite(m.diffuse)) and np.all(np.isfinite(m.specular)) and m.alpha > 0
    if d["type"] == "dielectric":
        assert "transmission not represented" in m.approximation and np.all(m.diffuse == 0)
        assert np.allclose(m.k, 0) and np.allclose(m.eta, 1.5046, atol=1e-3)


def test_material_table():
    mats = [material_from_bsdf(load(d)) for d in ({"type": "diffuse"},
                                                   {"type": "roughconductor", "distribution": "ggx"},
                                                   {"type": "twosided", "bsdf": {"type": "plastic"}})]
    tab = material_table(mats)
    assert set(tab) == {"diffuse", "specular", "alpha", "ggx", "eta", "k", "diffuse_eta", "twosided",
                        "diffuse_texture", "specular_texture",
                        "ndf_sharpness", "ndf_amplitude"}
    assert tab["ndf_sharpness"].shape == tab["ndf_amplitude"].shape == (3, sg.NDF_LOBES)
    assert np.all(tab["ndf_amplitude"][0, 1:] == 0) and np.all(tab["ndf_amplitude"][1] > 0)  # Beckmann 1 lobe, GGX all
    assert all(v.dtype == np.float32 for v in tab.values())
    for key in ("diffuse", "specular", "eta", "k"):
        assert tab[key].shape == (3, 3)
    assert list(tab["ggx"]) == [0, 1, 0] and list(tab["twosided"]) == [0, 0, 1]
    assert tab["alpha"].shape == (3,) and tab["diffuse_eta"][2] > 1
