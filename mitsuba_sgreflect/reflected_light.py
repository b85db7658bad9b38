"""Radiance that each reflector triangle sends out, as a diffuse part and SG lobes (ALGORITHM.md §3.2).

Per triangle T and light sample k, with i the direction toward the light (constant over T, taken at
the centroid), E_k the irradiance on a plane facing the sample (visibility included) and n the
shading normal at the centroid (flipped for two-sided materials lit from behind):

- diffuse: L_d(r) = k_d/pi T(n.i) T(n.r) sum_k E_k (n.i), T = Fresnel transmission of plastics;
- glossy: one lobe per sample and NDF lobe (``sg.ndf_lobes``; Beckmann one, GGX ``sg.NDF_LOBES``),
  L_s(r) = A exp(lambda_r (r.i_r - 1)) G1(n.r)/(n.r) with i_r = reflect(i, n),
  lambda_w = lambda_D / (4 n.i), lambda_r = lambda_l lambda_w / (lambda_l + lambda_w) for an SG light
  of sharpness lambda_l (point lights: lambda_r = lambda_w), and
  A = E_k lambda_l/(lambda_l + lambda_w) k_s mu_D F(n.i) G1(n.i) / 4 c, with c the energy
  correction of ``lobe_energy`` for the stretched lobe (``sg.WarpStretch``: lambda_w s^2 in the
  plane of incidence, lambda_w / s^2 across it; each convolved with an SG light's lambda_l,
  which gives s^4 = lambda_t / lambda_b of the convolved pair: s = sqrt(n.i) for a point light).
  Each lobe also keeps c_iso / c, for where it is used isotropic (the glossy -> glossy product
  and the tree's nodes).

The factor G1(n.r)/(n.r) (``outgoing_factor``) is applied at render time, toward each receiver:
taking it at the lobe's centre (n.r = n.i) instead made a caustic 12 % too dark, as a receiver
off the mirror direction sees the reflector at a flatter angle, where the radiance D/(4 n.r) is
larger (benchmarks/caustic_breakdown.py on scenes/glossy_ring.xml). So is, for point lights, the
lobe's shape factor (``lobe_shape_factor``): the exact warped NDF lobe over the model's, which
corrects the symmetric lobe where the true reflection is not symmetric (at grazing incidence:
a GGX 0.25 floor lit at 73 degrees sent 1.17x the path tracer's light onto a wall, 0.98x with it;
benchmarks/unseen_configurations.py).

r points away from the reflector (toward the receiver). The lobes are built here in the
pre-render step (numpy/Dr.Jit); the two factors taken toward each receiver (``outgoing_factor``,
``shape_factor``) are traced into the render kernel, whose receiver-side integral is in
``one_bounce``.
"""
from dataclasses import dataclass
import math

import numpy as np
import drjit as dr
import mitsuba as mi

from . import lobe_energy, sg

COS_EPS = 1e-4


@dataclass
class ReflectedLight:
    """diffuse: (N, 2, 3) radiance factor of each triangle's front (0) and back (1) side;
    the plastic transmission T(n.r) toward the receiver is applied at render time.
    Lobes: one row per (triangle, light, NDF lobe) with a glossy reflection."""
    diffuse: np.ndarray
    lobe_triangle: np.ndarray
    lobe_light: np.ndarray       # index of the light (IncidentLight.light)
    lobe_ndf: np.ndarray         # index of the material's NDF lobe (sg.ndf_lobes)
    lobe_side: np.ndarray        # +1: leaves the front side (face normal), -1: the back side
    lobe_axis: np.ndarray        # (M, 3) unit, away from the reflector
    lobe_sharpness: np.ndarray   # (M,)
    lobe_amplitude: np.ndarray   # (M, 3) radiance at the lobe's peak
    lobe_stretch: np.ndarray     # (M,) s of the lobe's sg.WarpStretch
    lobe_iso: np.ndarray         # (M,) c_iso / c: the amplitude factor of the isotropic lobe
    lobe_deviation: np.ndarray   # (M, 3, 3) the axis at each vertex minus lobe_axis


def _f(x):
    return mi.Float(np.asarray(x, np.float32))


def _np(x):
    a = np.asarray(x.numpy(), np.float64)
    return a.T if a.ndim == 2 else a


def reflected_power(areas, diffuse, lobe_amplitude, lobe_sharpness):
    """Power (N,) each reflector triangle sends out (numpy, mean over RGB): its area times pi
    times the diffuse radiance (N, 2 sides, 3), plus each lobe's amplitude (N, S, 3) times its
    integral 2 pi / lambda (1 - exp(-2 lambda))."""
    lam = np.maximum(lobe_sharpness, 1e-6)
    lobes = (lobe_amplitude.mean(axis=2) * 2 * np.pi / lam * -np.expm1(-2 * lam)).sum(axis=1)
    return areas * (np.pi * diffuse.mean(axis=2).sum(axis=1) + lobes)


def transmission(cos_theta, diffuse_eta):
    """Fresnel transmission 1 - F(cos) through a plastic's coating; 1 where diffuse_eta == 0."""
    eta = dr.select(diffuse_eta > 0, diffuse_eta, 1.5)
    F = mi.fresnel(dr.clip(cos_theta, 0.0, 1.0), eta)[0]
    return dr.select(diffuse_eta > 0, 1.0 - F, 1.0)


def outgoing_factor(cos_r, alpha, ggx):
    """G1(n.r)/(n.r): the part of a glossy reflector's radiance that depends on the direction r
    toward the receiver (Float; alpha: Float, ggx: Bool). 0 for n.r <= 0; it falls monotonically
    from 2/alpha (GGX; Beckmann about 3.5/alpha) at grazing to 1 at n.r = 1 (alpha <= 1)."""
    c = dr.clip(cos_r, COS_EPS, 1.0)
    g1 = dr.select(ggx, sg.smith_g1(c, alpha, 'ggx'), sg.smith_g1(c, alpha, 'beckmann'))
    return dr.select(cos_r > 0, g1 / c, 0.0)


#: Range of ``lobe_shape_factor``, which is taken in one direction per triangle. Below 0.1 the
#: exact lobe is negligible there while the model's integral over the triangle sits nearer the
#: axis (a Beckmann 0.15 floor's reflection of a panel: rel L1 0.032 -> 0.042 at 0.001). Above 1
#: the exact lobe's tail is the heavier one, most at grazing angles: a GGX 0.5 ball's rim, seen
#: or lit at grazing, got 0.89 of the path tracer's light at 10, 0.91 at 100; at 1000 the one
#: direction stood for triangles the model falls by orders of magnitude across (the Cornell box
#: floor's pixels up to 1.7x too bright; ``benchmarks/unseen_configurations.py``).
SHAPE_MIN, SHAPE_MAX = 0.1, 100.0


def lobe_shape_factor(r, axis, normal, sharpness, stretch, correction, beckmann):
    """The exact reflection of a point light's NDF lobe over the model's SG lobe, toward r.

    The model lobe (unit peak around `axis`, stretched by `stretch` (``sg.WarpStretch``) or
    isotropic for None, times its energy correction `correction`) stands for the NDF lobe of the
    half vector h = (i + r) / |i + r|, with i the light direction (the mirror of the axis about
    the reflector's `normal`, on its lit side): for Beckmann (`beckmann`, Bool) the NDF itself
    over its peak, exp(-tan^2 theta_h / alpha^2) / cos^4 theta_h, for GGX its SG lobe
    exp(lambda_d (h.n - 1)) (one of ``sg.ndf_lobes``' fit), with lambda_d = 2 / alpha^2 =
    4 (n.i) `sharpness`. The warp is exact only near the axis: at grazing incidence the true
    reflection leans away from the horizon (the half vectors tilted away from the light reflect
    below it), which the symmetric lobe cannot follow. Taken toward each receiver as a smooth
    factor, like ``outgoing_factor``, it makes the reflector's radiance exact in that direction.
    Beckmann's one SG lobe is narrower than its NDF (0.875 of its projected area at alpha 0.5,
    0.98 at 0.2), which the energy correction makes up; taken as exact here, its SG had the
    factor undo that correction (an alpha 0.5 panel's light 0.87 of the path tracer's).
    r, axis: unit, away from the reflector. Returns a Float in [SHAPE_MIN, SHAPE_MAX] (computed
    in logs, so both lobes may underflow)."""
    cos_i = dr.maximum(dr.dot(normal, axis), COS_EPS)
    i = 2.0 * cos_i * normal - axis
    h = dr.normalize(i + r)
    lam_d = 4.0 * cos_i * sharpness
    cos_h = dr.clip(dr.dot(h, normal), COS_EPS, 1.0)
    cos2 = dr.square(cos_h)
    log_exact = dr.select(beckmann, -0.5 * lam_d * (1.0 - cos2) / cos2 - 4.0 * dr.log(cos_h),
                          lam_d * (cos_h - 1.0))
    log_model = sg.stretched_sg_log(r, axis, sharpness, stretch)
    log_ratio = log_exact - log_model - dr.log(dr.maximum(correction, 1e-30))
    return dr.exp(dr.clip(log_ratio, math.log(SHAPE_MIN), math.log(SHAPE_MAX)))


def shape_factor(b, s, active, axis, normal, sharpness, alpha, ggx):
    """(w, stretch, held) -> the shape factor of lobe slot s over a reflector (a triangle or a
    tree node) seen from a receiver, at render time (w: receiver -> reflector, the term's
    direction; axis: the lobe's, as seen from the receiver; normal: the reflector's on the lobe's
    side; stretch: the lobe's ``sg.WarpStretch``, or None for the isotropic lobe with its own
    energy correction; held: the integral of the lobe over the reflector, as the term weighs it,
    over its integral over the sphere).

    ``lobe_shape_factor`` R(w) in the one direction w is right where the reflector holds a small
    part of the lobe. Where it holds all of it, the energy correction c alone is: R is 1/c at the
    lobe's peak (w would be near it), and R(w) times the integral would undo the correction,
    while the model times R integrates to the model's energy (c is 0.97-1.5 for GGX alpha
    0.1-0.5 from normal incidence to cos 0.2, up to ``lobe_energy.C_MAX`` toward grazing). So
    the factor is R(w) (1 - held) + held. (No measurable change on the ring and the grazing-floor
    tests, whose triangles hold small parts of their lobes: the ring's indirect rel L1 0.0361
    with R(w) alone and with this.) 1 for an area light's slot (slot_point 0): the exact form
    holds for a point light's lobe, not for its convolution with an SG light."""
    point = dr.gather(mi.Float, b['slot_point'], s, active) > 0
    cos_i = dr.dot(normal, -axis)

    def factor(w, stretch, held):
        c = lobe_energy.correction(alpha, cos_i, ggx, stretch is not None)
        R = lobe_shape_factor(-w, -axis, normal, sharpness, stretch, c, ~ggx)
        return dr.select(point, held_blend(R, held, sharpness), 1.0)
    return factor


def held_blend(R, held, sharpness):
    """A lobe's shape factor R blended toward 1 by the part of the lobe a reflector holds:
    R (1 - part) + part, part = held / (the integral over the sphere of the unit lobe of
    `sharpness`), clipped to [0, 1]. Where the reflector holds the whole lobe, the lobe's energy
    correction is right and R would undo it (``shape_factor``)."""
    part = dr.clip(held / dr.maximum(sg.sg_sphere_integral(sharpness), 1e-30), 0.0, 1.0)
    return R + (1.0 - R) * part


def reflected_light(tris, tri_material, incident, table, texture_scale):
    """Combine incident light with each triangle's material (tris: geometry.Triangles;
    table: materials.material_table; texture_scale: the factors (N, 3), (N, 3) on each triangle's
    diffuse and specular colours where its material is textured, ``scene_data._triangle_textures``)."""
    face_normals, shading_normals = tris.face_normals, tris.shading_normals
    N = len(face_normals)
    t = incident.triangle
    m = tri_material[t]
    i = incident.direction
    side_front = np.einsum('ij,ij->i', face_normals[t], i) > 0
    twosided = table['twosided'][m] > 0
    lit = side_front | twosided
    sign = np.where(side_front, 1.0, -1.0)
    n = shading_normals[t] * sign[:, None]
    cos_i = np.einsum('ij,ij->i', n, i)
    lit &= cos_i > 0
    t, m, i, n, cos_i, sign = t[lit], m[lit], i[lit], n[lit], cos_i[lit], sign[lit]
    E, light = incident.irradiance[lit], incident.light[lit]
    inv_l, dist = incident.inv_sharpness[lit], incident.distance[lit]

    # Diffuse part, summed per triangle and side.
    T_i = _np(transmission(_f(cos_i), _f(table['diffuse_eta'][m]))) if len(m) else np.zeros(0)
    diffuse_scale, specular_scale = texture_scale
    Ld = table['diffuse'][m] * diffuse_scale[t] / np.pi * (E * (cos_i * T_i)[:, None])
    diffuse = np.zeros((N, 2, 3))
    np.add.at(diffuse, (t, (sign < 0).astype(np.int64)), Ld)

    # Glossy lobes: one per light sample and SG lobe of the material's NDF.
    g = table['specular'][m].max(axis=1) > 0
    t, m, i, n, cos_i, sign, E, inv_l, light, dist = (a[g] for a in (t, m, i, n, cos_i, sign, E, inv_l, light,
                                                                     dist))
    E = E * specular_scale[t]                      # the lobes' amplitudes are linear in k_s
    rows = [_glossy_lobes(i, n, cos_i, E, inv_l, table, m, k) for k in range(table['ndf_sharpness'].shape[1])]
    amp, axis, lam, stretch, iso = (np.concatenate([r[f] for r in rows]) for f in range(5))
    deviation = np.tile(vertex_axis_deviation(tris, t, i, dist, sign, rows[0][1]), (len(rows), 1, 1))
    ndf = np.repeat(np.arange(len(rows)), len(t))
    t, sign, light = np.tile(t, len(rows)), np.tile(sign, len(rows)), np.tile(light, len(rows))
    keep = (amp.max(axis=1) > 0) & np.isfinite(amp).all(axis=1) & np.isfinite(lam)
    return ReflectedLight(diffuse, t[keep], light[keep], ndf[keep], sign[keep], axis[keep], lam[keep], amp[keep],
                          stretch[keep], iso[keep], deviation[keep])


#: Largest length of a vertex's axis deviation (``vertex_axis_deviation``); beyond it (a vertex
#: lit from behind its own normal) the first-order warp it feeds would be meaningless.
MAX_DEVIATION = 0.5


def vertex_axis_deviation(tris, t, i, dist, sign, axis):
    """(M, 3, 3): the lobe axis at each vertex of triangle t minus the lobe's `axis` (M, 3),
    for light from direction i (M, 3; unit, from the centroid) at distance dist (M,; inf for a
    directional light): reflect(l_k, n_k) - axis with l_k the direction from vertex k toward the
    light and n_k its vertex normal on the lit side (sign). Each deviation is shortened to at
    most MAX_DEVIATION. The render kernel warps each triangle by these (``one_bounce._focused``)."""
    V = tris.vertices[t]
    centroid = V.mean(axis=1)
    inv_d = np.where(np.isfinite(dist), 1.0 / np.maximum(dist, 1e-30), 0.0)
    l = i[:, None, :] + (centroid[:, None, :] - V) * inv_d[:, None, None]
    l /= np.maximum(np.linalg.norm(l, axis=2, keepdims=True), 1e-30)
    n = tris.normals[t] * sign[:, None, None]
    a = 2.0 * np.einsum('mkj,mkj->mk', l, n)[..., None] * n - l
    a /= np.maximum(np.linalg.norm(a, axis=2, keepdims=True), 1e-30)
    deviation = a - axis[:, None, :]
    length = np.linalg.norm(deviation, axis=2, keepdims=True)
    return deviation * np.minimum(1.0, MAX_DEVIATION / np.maximum(length, 1e-30))


def _glossy_lobes(i, n, cos_i, E, inv_l, table, m, k):
    """Amplitude (M, 3), axis (M, 3), sharpness (M,), stretch (M,) and c_iso / c (M,) of the
    reflection of NDF lobe k."""
    if not len(m):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0)
    alpha = _f(table['alpha'][m])
    ggx = mi.Bool(table['ggx'][m] > 0)
    c = _f(np.maximum(cos_i, COS_EPS))
    lam_d, mu_d = _f(table['ndf_sharpness'][m, k]), _f(table['ndf_amplitude'][m, k])
    G1 = dr.select(ggx, sg.smith_g1(c, alpha, 'ggx'), sg.smith_g1(c, alpha, 'beckmann'))
    F = sg.fresnel_complex(c, mi.Color3f(*table['eta'][m].T.astype(np.float32)),
                           mi.Color3f(*table['k'][m].T.astype(np.float32)))
    lam_w = lam_d / (4.0 * c)
    ratio = lam_w * _f(inv_l)                      # lambda_w / lambda_l (0 for point lights)
    lam_r = lam_w / (1.0 + ratio)
    c_stretched = lobe_energy.correction(alpha, c, ggx, True)
    scale = mu_d * G1 / 4.0 / (1.0 + ratio) * c_stretched
    # sharpness in and across the plane of incidence, each convolved with the light's
    c_s = dr.clip(c, sg.STRETCH_MIN_COS, 1.0)
    lam_t, lam_b = lam_w * c_s, lam_w / c_s
    lam_t, lam_b = lam_t / (1.0 + lam_t * _f(inv_l)), lam_b / (1.0 + lam_b * _f(inv_l))
    stretch = dr.sqrt(dr.sqrt(lam_t / dr.maximum(lam_b, 1e-30)))
    amp = _np(mi.Color3f(*E.T.astype(np.float32)) * mi.Color3f(*table['specular'][m].T.astype(np.float32))
              * F * scale)
    axis = 2.0 * cos_i[:, None] * n - i
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return amp, axis, _np(lam_r), _np(stretch), _np(lobe_energy.correction(alpha, c, ggx, False) / c_stretched)
