"""Mitsuba BSDF -> SG material (numpy, run once per scene in the pre-render step).

The integrator assumes every surface has the BRDF (directions i, o unit, pointing away from the
surface, n the shading normal, h = normalize(i + o)):

    f(i, o) = diffuse/pi * T(i.n) T(o.n)
              + specular * F(i.h; eta, k) * D_alpha(h) * G1(i.n) G1(o.n) / (4 (i.n)(o.n))

with T(c) = 1 - F(c; diffuse_eta, 0) when diffuse_eta > 0 (plastics) and T = 1 otherwise, F the
unpolarised Fresnel of ``sg.fresnel_complex``, D_alpha the normalised Beckmann or GGX NDF and G1
``sg.smith_g1``. ``f`` is zero unless i.n > 0 and o.n > 0; for ``twosided`` materials both cosines
are taken as |.| when both directions lie below the surface (Mitsuba's twosided flips the frame).
The integrator replaces D_alpha by the sum of SGs of ``sg.ndf_lobes(alpha, ggx)``.

``material_from_bsdf`` never raises: anything it cannot represent exactly is approximated, and the
approximation is described in ``SGMaterial.approximation`` ('' when the mapping is the method's
standard one).

Textures: the material holds the uv means of its BSDF's parameters. Where its diffuse reflectance
(Mitsuba's ``eval_diffuse_reflectance``) or its ``specular_reflectance`` is a texture that varies,
``texture_scale`` gives per surface point the texture's value over that mean, by which the kernel
scales ``diffuse`` and ``specular`` at each receiver and the pre-render step at each reflector
triangle (averaged over points of it). Other textured parameters (roughness, IOR, a principled
base colour's tint of the specular lobe) stay at their means, with a note.
"""
import re
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from . import sg

#: Roughness standing in for delta (perfectly smooth) reflection: Beckmann, SG sharpness 2/alpha^2.
SMOOTH_ALPHA = 0.015
#: Smallest roughness passed on (the SG sharpness is then at most 2e6).
MIN_ALPHA = 1e-3
#: Texture means are taken over a TEXTURE_GRID x TEXTURE_GRID grid of uv cell centres.
TEXTURE_GRID = 64


@dataclass
class SGMaterial:
    diffuse: np.ndarray      # (3,) k_d: the diffuse part of the BRDF is diffuse/pi * T(cos_i) T(cos_o)
    specular: np.ndarray     # (3,) k_s: scale of the microfacet lobe; all zero = no glossy lobe
    alpha: float             # isotropic microfacet roughness (Mitsuba's alpha convention)
    distribution: str        # 'beckmann' or 'ggx'
    eta: np.ndarray          # (3,) real part of the IOR used in the lobe's Fresnel term
    k: np.ndarray            # (3,) imaginary part (0 for dielectrics)
    diffuse_eta: float       # > 0: T(c) = 1 - F_dielectric(c, diffuse_eta) (plastics); 0: T = 1
    twosided: bool
    approximation: str       # '' when the fit is the method's standard one, otherwise a one-line note
    diffuse_texture: np.ndarray   # (3,) 1 / uv mean of a varying diffuse reflectance, else 0
    specular_texture: np.ndarray  # (3,) 1 / uv mean of a varying specular_reflectance, else 0


def _material(diffuse=0.0, specular=0.0, alpha=SMOOTH_ALPHA, distribution="beckmann", eta=1.5, k=0.0,
              diffuse_eta=0.0, twosided=False):
    vec = lambda x: np.broadcast_to(np.asarray(x, dtype=np.float64), (3,)).copy()
    return SGMaterial(vec(diffuse), vec(specular), float(max(alpha, MIN_ALPHA)), distribution,
                      vec(eta), vec(k), float(diffuse_eta), bool(twosided), "", np.zeros(3), np.zeros(3))


def _local_si(n):
    """SurfaceInteraction with an identity shading frame (local = world) and n lanes."""
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    return si


def _uv_grid(n=TEXTURE_GRID):
    u = (np.arange(n) + 0.5) / n
    uu, vv = np.meshgrid(u, u, indexing="ij")
    return uu.ravel(), vv.ravel()


def _uv_grid_si():
    """SurfaceInteraction at the uv grid's cell centres, seen from straight above."""
    u, v = _uv_grid()
    si = _local_si(len(u))
    si.uv = mi.Point2f(u, v)
    si.wi = mi.Vector3f(0, 0, 1)
    return si


def _mean_note(name):
    """The note of a textured parameter ``name`` replaced by its uv mean."""
    return f"textured {name} replaced by its mean"


def _texture_mean(bsdf, name, default, notes, channels=3):
    """Mean of the texture attribute ``name`` over uv (or ``default`` if there is none).

    A spatially varying texture adds a note. ``channels`` = 1 reads a scalar (luminance) texture.
    """
    try:
        if not dr.all(bsdf.has_attribute(name)):
            return np.broadcast_to(np.asarray(default, dtype=np.float64), (channels,)).copy()
        si = _uv_grid_si()
        if channels == 1:
            vals = np.asarray(bsdf.eval_attribute_1(name, si).numpy(), dtype=np.float64)[None, :]
        else:
            vals = np.asarray(mi.Color3f(bsdf.eval_attribute(name, si)).numpy(), dtype=np.float64)
    except Exception:  # a plain float parameter, or a texture that cannot be evaluated here
        return np.broadcast_to(np.asarray(default, dtype=np.float64), (channels,)).copy()
    if np.ptp(vals, axis=1).max() > 1e-6:
        notes.append(_mean_note(name))
    return vals.mean(axis=1)


def _texture_inverse_mean(evaluate):
    """(3,) 1 / the uv mean of the colour texture ``evaluate(si)`` where it varies over uv (0 in
    channels whose mean is 0), or zeros where it is uniform or cannot be evaluated."""
    try:
        vals = np.asarray(mi.Color3f(evaluate(_uv_grid_si())).numpy(), dtype=np.float64)
    except Exception:
        return np.zeros(3)
    mean = vals.mean(axis=1)
    if not np.isfinite(vals).all() or np.ptp(vals, axis=1).max() <= 1e-6 * max(mean.max(), 1e-30):
        return np.zeros(3)
    return np.where(mean > 0, 1.0 / np.maximum(mean, 1e-30), 0.0)


def _add_textures(mat, bsdf, notes):
    """Find the varying diffuse and specular reflectance textures of ``bsdf`` (the outer BSDF,
    the one the kernel's ``si.bsdf()`` calls) and drop the notes that replaced them by means."""
    if mat.diffuse.max() > 0:
        mat.diffuse_texture = _texture_inverse_mean(lambda si: bsdf.eval_diffuse_reflectance(si))
    if mat.specular.max() > 0 and bool(dr.all(bsdf.has_attribute("specular_reflectance"))):
        mat.specular_texture = _texture_inverse_mean(lambda si: bsdf.eval_attribute("specular_reflectance", si))
    handled = ((["reflectance", "diffuse_reflectance", "base_color"] if mat.diffuse_texture.any() else [])
               + (["specular_reflectance"] if mat.specular_texture.any() else []))
    notes[:] = [n for n in notes if n not in {_mean_note(name) for name in handled}]


def texture_scale(si, diffuse_texture, specular_texture, active):
    """Per-lane factors (Color3f) on the SG material's diffuse and specular colours at the surface
    point si: the BSDF's texture value there times the material's ``diffuse_texture`` /
    ``specular_texture`` (1 / its uv mean; 1 where those are 0, the parameter not textured)."""
    bsdf = si.bsdf()
    on_d = active & dr.any(diffuse_texture > 0)
    on_s = active & dr.any(specular_texture > 0)
    d = mi.Color3f(bsdf.eval_diffuse_reflectance(si, on_d)) * diffuse_texture
    s = mi.Color3f(bsdf.eval_attribute("specular_reflectance", si, on_s)) * specular_texture
    return dr.select(on_d, d, 1.0), dr.select(on_s, s, 1.0)


def _param(params, key, default):
    """A plain (non-texture) float parameter from mi.traverse, or ``default``."""
    return float(np.asarray(params[key]).ravel()[0]) if key in params else default


def _distribution(bsdf):
    m = re.search(r"distribution\s*=\s*(\w+)", str(bsdf))
    return "ggx" if m and m.group(1).lower() == "ggx" else "beckmann"


def _roughness(bsdf, notes, name="alpha"):
    """Isotropic alpha of a microfacet BSDF (geometric mean of alpha_u, alpha_v if anisotropic)."""
    if dr.all(bsdf.has_attribute(f"{name}_u")):
        au = _texture_mean(bsdf, f"{name}_u", 0.1, notes, channels=1)[0]
        av = _texture_mean(bsdf, f"{name}_v", 0.1, notes, channels=1)[0]
        if abs(au - av) > 1e-6 * max(au, av):
            notes.append(f"anisotropic alpha ({au:.3g}, {av:.3g}) replaced by its geometric mean")
        return float(np.sqrt(au * av))
    return float(_texture_mean(bsdf, name, 0.1, notes, channels=1)[0])


def _specular_reflectance(bsdf, notes):
    """Mean of the optional 'specular_reflectance' texture (1 when the BSDF has none)."""
    if any(key.startswith("specular_reflectance") for key in mi.traverse(bsdf).keys()):
        return _texture_mean(bsdf, "specular_reflectance", 1.0, notes)
    return np.ones(3)


def _children(bsdf):
    """Nested BSDFs, in traversal order."""
    hierarchy = mi.traverse(bsdf).hierarchy
    return [node for node, (parent, _) in hierarchy.items()
            if parent is bsdf and isinstance(node, mi.BSDF)]


def _gauss_hemisphere(n_theta=8, n_phi=16):
    """Quadrature on the upper hemisphere: directions (N, 3) and solid-angle weights (N,)."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    cos = 0.5 * (x + 1.0)
    phi = (np.arange(n_phi) + 0.5) * (2.0 * np.pi / n_phi)
    c, p = np.meshgrid(cos, phi, indexing="ij")
    s = np.sqrt(1.0 - c * c)
    dirs = np.stack([s * np.cos(p), s * np.sin(p), c], axis=-1).reshape(-1, 3)
    weights = np.repeat(0.5 * w * (2.0 * np.pi / n_phi), n_phi)
    return dirs, weights


def _transmittance(cos, diffuse_eta):
    """T(c) of the SG material (numpy in, numpy out)."""
    if diffuse_eta <= 0.0:
        return np.ones_like(cos)
    f = sg.fresnel_complex(mi.Float(cos), mi.Float(diffuse_eta), mi.Float(0.0))
    return 1.0 - np.asarray(f.numpy(), dtype=np.float64)


def _fit_diffuse(bsdf, diffuse_eta):
    """k_d such that diffuse/pi T_i T_o has the albedo of Mitsuba's diffuse component.

    Mitsuba's DiffuseReflection components are evaluated on a grid of (uv, wi, wo) and the ratio of
    the cosine-weighted integrals over wi and wo is taken per channel. Exact whenever Mitsuba's
    diffuse part has the assumed form (diffuse, plastic); the least-energy-error constant otherwise.
    """
    dirs, w = _gauss_hemisphere()
    wi_cos, wi_w = np.polynomial.legendre.leggauss(8)
    wi_cos, wi_w = 0.5 * (wi_cos + 1.0), 0.5 * wi_w
    u, v = _uv_grid(16)
    n_uv, n_i, n_o = len(u), len(wi_cos), len(w)
    ci = np.repeat(wi_cos, n_o)                       # (n_i * n_o,)
    wo = np.tile(dirs, (n_i, 1))
    weight = np.repeat(wi_w * wi_cos, n_o) * np.tile(w, n_i)
    si = _local_si(n_uv * n_i * n_o)
    si.uv = mi.Point2f(np.repeat(u, n_i * n_o), np.repeat(v, n_i * n_o))
    si.wi = mi.Vector3f(np.tile(np.sqrt(1.0 - ci * ci), n_uv), 0.0, np.tile(ci, n_uv))
    wo_all = np.tile(wo, (n_uv, 1))
    ctx = mi.BSDFContext()
    ctx.type_mask = mi.BSDFFlags.DiffuseReflection
    val = np.asarray(bsdf.eval(ctx, si, mi.Vector3f(*wo_all.T)).numpy(), dtype=np.float64)
    measured = (val.reshape(3, n_uv, -1).mean(axis=1) * weight).sum(axis=1)
    model = (_transmittance(ci, diffuse_eta) * _transmittance(wo[:, 2], diffuse_eta)
             * wo[:, 2] / np.pi * weight).sum()
    return measured / model


def _conductor(bsdf, notes, smooth):
    if smooth:
        alpha, distribution = SMOOTH_ALPHA, "beckmann"
        notes.append("delta mirror approximated by a sharp lobe")
    else:
        alpha, distribution = _roughness(bsdf, notes), _distribution(bsdf)
    eta = _texture_mean(bsdf, "eta", 0.0, notes)
    k = _texture_mean(bsdf, "k", 1.0, notes)
    return _material(0.0, _specular_reflectance(bsdf, notes), alpha, distribution, eta, k)


def _plastic(bsdf, notes, smooth):
    params = mi.traverse(bsdf)
    eta = _param(params, "eta", 1.5)
    if smooth:
        alpha, distribution = SMOOTH_ALPHA, "beckmann"
        notes.append("delta specular approximated by a sharp lobe")
    else:
        alpha, distribution = _param(params, "alpha", 0.1), _distribution(bsdf)
        notes.append("rough-interface transmittance replaced by 1 - F (diffuse scaled to its albedo)")
    spec = _specular_reflectance(bsdf, notes)
    _texture_mean(bsdf, "diffuse_reflectance", 0.5, notes)   # adds the note if textured
    return _material(_fit_diffuse(bsdf, eta), spec, alpha, distribution, eta, 0.0, diffuse_eta=eta)


def _principled(bsdf, notes):
    params = mi.traverse(bsdf)
    scalar = lambda name, default: float(_texture_mean(bsdf, name, default, notes, channels=1)[0])
    base = _texture_mean(bsdf, "base_color", 0.5, notes)
    metallic, spec_trans = scalar("metallic", 0.0), scalar("spec_trans", 0.0)
    spec_tint, roughness = scalar("spec_tint", 0.0), scalar("roughness", 0.5)
    if "eta" in params:
        eta = _param(params, "eta", 1.5)
    else:
        eta = 2.0 / (1.0 - np.sqrt(0.08 * _param(params, "specular", 0.5))) - 1.0
    if scalar("anisotropic", 0.0) > 0.0:
        notes.append("anisotropy ignored")
    ignored = [name for name in ("sheen", "clearcoat", "flatness") if scalar(name, 0.0) > 0.0]
    if spec_trans > 0.0:
        ignored.append("spec_trans (transmission)")
    if ignored:
        notes.append("ignored: " + ", ".join(ignored))
    notes.append("Disney diffuse as Lambert; Schlick/tinted F0 mix as an equivalent real IOR")
    lum = float(base @ np.array([0.212671, 0.715160, 0.072169]))
    tint = base / lum if lum > 0.0 else np.ones(3)
    r0 = ((eta - 1.0) / (eta + 1.0)) ** 2
    f0 = ((1.0 - metallic) * (1.0 - spec_tint) * r0 + metallic * base
          + (1.0 - metallic) * spec_tint * tint * r0)
    sq = np.sqrt(np.clip(f0, 0.0, 0.9999))
    eta_equiv = (1.0 + sq) / (1.0 - sq)
    diffuse = base * (1.0 - metallic) * (1.0 - spec_trans)
    if (metallic > 0.0 or spec_tint > 0.0) and _mean_note("base_color") in notes:
        notes.append("textured base_color's tint of the specular lobe replaced by its mean")
    return _material(diffuse, 1.0, roughness ** 2, "ggx", eta_equiv, 0.0)


def _dielectric(bsdf, notes, thin):
    params = mi.traverse(bsdf)
    eta = _param(params, "eta", 1.5)
    rough = bsdf.class_name() == "RoughDielectric"
    alpha = _roughness(bsdf, notes) if rough else SMOOTH_ALPHA
    spec = _specular_reflectance(bsdf, notes)
    notes.append(("thin " if thin else "") + "dielectric: reflection lobe only, transmission not "
                 "represented" + ("" if rough else "; delta reflection as a sharp lobe"))
    return _material(0.0, spec, alpha, _distribution(bsdf) if rough else "beckmann", eta, 0.0,
                     twosided=thin)


def _blend(bsdf, notes):
    kids = _children(bsdf)
    weight = float(_texture_mean(bsdf, "weight", 0.5, notes, channels=1)[0])
    m0, m1 = (_convert(b, notes) for b in kids[:2])
    lobe, other, w_lobe = (m1, m0, weight) if (
        weight * m1.specular.mean() >= (1.0 - weight) * m0.specular.mean()) else (m0, m1, 1.0 - weight)
    notes.append("blendbsdf: diffuse parts mixed, only the stronger glossy lobe kept")
    lobe.diffuse = (1.0 - weight) * m0.diffuse + weight * m1.diffuse
    lobe.specular = w_lobe * lobe.specular
    lobe.diffuse_eta = lobe.diffuse_eta or other.diffuse_eta
    return lobe


def _convert(bsdf, notes):
    name = bsdf.class_name()
    if name == "SmoothDiffuse":
        return _material(_texture_mean(bsdf, "reflectance", 0.5, notes))
    if name in ("RoughConductor", "SmoothConductor"):
        return _conductor(bsdf, notes, smooth=name == "SmoothConductor")
    if name in ("RoughPlastic", "SmoothPlastic"):
        return _plastic(bsdf, notes, smooth=name == "SmoothPlastic")
    if name == "Principled":
        return _principled(bsdf, notes)
    if name in ("SmoothDielectric", "RoughDielectric", "ThinDielectric"):
        return _dielectric(bsdf, notes, thin=name == "ThinDielectric")
    kids = _children(bsdf)
    if name == "TwoSidedBRDF" and kids:
        if len(kids) > 1:
            notes.append("twosided with two BSDFs: the back side uses the front BSDF")
        mat = _convert(kids[0], notes)
        mat.twosided = True
        return mat
    if name == "BlendBSDF" and len(kids) >= 2:
        return _blend(bsdf, notes)
    if kids:
        notes.append(f"{name}: its nested BSDF used as is")
        mat = _convert(kids[0], notes)
        if name == "MaskBSDF":
            opacity = float(_texture_mean(bsdf, "opacity", 1.0, notes, channels=1)[0])
            mat.diffuse, mat.specular = opacity * mat.diffuse, opacity * mat.specular
            notes.append("mask opacity folded into the reflectance")
        return mat
    try:
        rho = np.asarray(mi.Color3f(bsdf.eval_diffuse_reflectance(_uv_grid_si())).numpy(), dtype=np.float64)
        diffuse = rho.mean(axis=1)
    except Exception:
        diffuse = np.zeros(3)
    notes.append(f"unsupported BSDF {name}: Lambertian with its diffuse reflectance")
    return _material(np.nan_to_num(diffuse))


def material_from_bsdf(bsdf) -> SGMaterial:
    """Convert a Mitsuba BSDF into its SG material (see the module docstring). Never raises."""
    notes = []
    try:
        mat = _convert(bsdf, notes)
        _add_textures(mat, bsdf, notes)
    except Exception as exc:  # defensive: an unexpected plugin configuration must not stop a render
        notes.append(f"conversion of {bsdf.class_name()} failed ({exc}); black")
        mat = _material(0.0)
    mat.approximation = "; ".join(dict.fromkeys(notes))
    return mat


def material_table(materials):
    """Stack SGMaterials into float32 arrays for upload: 'diffuse', 'specular', 'eta', 'k' (N, 3);
    'diffuse_texture', 'specular_texture' (N, 3) (``texture_scale``);
    'alpha', 'diffuse_eta', 'ggx' (0/1), 'twosided' (0/1) (N,); the NDF's SG lobes
    'ndf_sharpness', 'ndf_amplitude' (N, sg.NDF_LOBES) (``sg.ndf_lobes``)."""
    vec = lambda key: np.asarray([getattr(m, key) for m in materials], dtype=np.float32).reshape(-1, 3)
    scal = lambda vals: np.asarray(vals, dtype=np.float32).reshape(-1)
    lam, mu = sg.ndf_lobes([m.alpha for m in materials], [m.distribution == "ggx" for m in materials])
    return {
        "ndf_sharpness": lam.astype(np.float32), "ndf_amplitude": mu.astype(np.float32),
        "diffuse": vec("diffuse"), "specular": vec("specular"), "eta": vec("eta"), "k": vec("k"),
        "diffuse_texture": vec("diffuse_texture"), "specular_texture": vec("specular_texture"),
        "alpha": scal([m.alpha for m in materials]),
        "ggx": scal([m.distribution == "ggx" for m in materials]),
        "diffuse_eta": scal([m.diffuse_eta for m in materials]),
        "twosided": scal([m.twosided for m in materials]),
    }
