"""The render-time kernel: one-bounce light at a receiver from every reflector (ALGORITHM.md §3.3–3.4).

For a receiver x (normal n, direction o toward the camera) and a reflector triangle T seen from x
as the spherical triangle Omega_T, with omega* the direction from x to T's centroid (the smooth
factors are taken there):

  diffuse -> diffuse  L_d T(n_T.r) k_d/pi T(n.omega*) T(n.o) max(0, n . Gamma_T)   (Gamma_T exact)
  diffuse -> glossy   L_d T(n_T.r) H(omega*) S_T(p_x, lambda_x)
  glossy  -> diffuse  A k_d/pi T(n.omega*) T(n.o) max(0, n.omega*) S_T(-i_r, lambda_r)
  glossy  -> glossy   A H(omega*) mu S_T(p, lambda),  (p, lambda, log mu) = product of the two lobes

with the receiver's glossy lobe p_x = reflect(o, n), lambda_x = lambda_D / (4 n.o), its smooth factor
H(w) = k_s mu_D F(w.h) G1(n.w) G1(n.o) / (4 n.o), and S_T the SG integral over Omega_T
(``triangle.sg_triangle_integral``, Float64). Reflectors are looped over in symbolic Dr.Jit loops,
one loop for the diffusely lit triangles and one for the glossy lobes; the terms a scene lacks are
not traced at all. Directions point away from the surface they belong to.
"""
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from . import sg, triangle
from .reflected_light import transmission

COS_EPS = 1e-4


@dataclass
class Receiver:
    """The receiver's material at each lane, as SG lobe and smooth factors (world space)."""
    p: mi.Point3f
    n: mi.Vector3f
    o: mi.Vector3f
    cos_o: mi.Float
    diffuse: mi.Color3f
    specular: mi.Color3f
    alpha: mi.Float
    ggx: mi.Bool
    eta: mi.Color3f
    k: mi.Color3f
    diffuse_eta: mi.Float
    lobe_axis: mi.Vector3f
    lobe_sharpness: mi.Float
    lobe_amplitude: mi.Float

    def smith_g1(self, cos_theta):
        return dr.select(self.ggx, sg.smith_g1(cos_theta, self.alpha, 'ggx'),
                         sg.smith_g1(cos_theta, self.alpha, 'beckmann'))

    def diffuse_factor(self, w):
        """k_d/pi T(n.w) T(n.o) (the Lambertian part of the BRDF; no cosine)."""
        return self.diffuse * dr.inv_pi * transmission(dr.dot(self.n, w), self.diffuse_eta) \
            * transmission(self.cos_o, self.diffuse_eta)

    def glossy_factor(self, w):
        """H(w) = k_s mu_D F G1 G1 / (4 n.o): the glossy BRDF times n.w, over its SG lobe."""
        cos_w = dr.dot(self.n, w)
        h = dr.normalize(w + self.o)
        F = sg.fresnel_complex(dr.clip(dr.dot(w, h), 0.0, 1.0), self.eta, self.k)
        G = self.smith_g1(dr.maximum(cos_w, COS_EPS)) * self.smith_g1(self.cos_o)
        H = self.specular * F * (self.lobe_amplitude * G / (4.0 * dr.maximum(self.cos_o, COS_EPS)))
        return dr.select(cos_w > 0, H, 0.0)


def receiver(si, buffers, active):
    """Gather the receiver material of each lane (by the BSDF's registry id) and build its lobe."""
    key = dr.reinterpret_array(mi.UInt32, si.bsdf())
    g3 = lambda name: dr.gather(mi.Color3f, buffers['mat_' + name], key, active)
    g1 = lambda name: dr.gather(mi.Float, buffers['mat_' + name], key, active)
    o = si.to_world(si.wi)
    n = mi.Vector3f(si.sh_frame.n)
    cos_o = dr.dot(n, o)
    flip = (g1('twosided') > 0) & (cos_o < 0)
    n = dr.select(flip, -n, n)
    cos_o = dr.select(flip, -cos_o, cos_o)
    alpha = dr.maximum(g1('alpha'), 1e-4)
    ggx = g1('ggx') > 0
    lam_b, mu_b = sg.ndf_sg(alpha, 'beckmann')
    lam_g, mu_g = sg.ndf_sg(alpha, 'ggx')
    axis, lam = sg.warp_ndf_lobe(o, n, dr.select(ggx, lam_g, lam_b))
    return Receiver(p=si.p, n=n, o=o, cos_o=cos_o, diffuse=g3('diffuse'), specular=g3('specular'),
                    alpha=alpha, ggx=ggx, eta=g3('eta'), k=g3('k'), diffuse_eta=g1('diffuse_eta'),
                    lobe_axis=axis, lobe_sharpness=lam, lobe_amplitude=dr.select(ggx, mu_g, mu_b)), \
        active & (cos_o > 0)


def _triangle(buffers, i, active):
    v = [dr.gather(mi.Point3d, buffers[f'v{k}'], i, active) for k in range(3)]
    centroid = mi.Point3f((v[0] + v[1] + v[2]) * (1.0 / 3.0))
    normal = dr.gather(mi.Vector3f, buffers['normal'], i, active)
    return v, centroid, normal


def _off_plane(to_rec, normal):
    """Signed distance of the receiver from the reflector's plane, and whether it is clearly off it.

    A receiver in the plane (on the reflector itself or a coplanar neighbour) sees no solid angle;
    the margin absorbs the float32 error of the hit point.
    """
    h = dr.dot(to_rec, normal)
    return h, dr.abs(h) > 1e-5 * dr.norm(to_rec)


def _visible(scene, si, centroid, visibility, active):
    """Reflector -> receiver visibility: a shadow ray toward the triangle's centroid."""
    if visibility == 'none':
        return mi.Bool(True)
    return ~scene.ray_test(si.spawn_ray_to(centroid), active)


def indirect(scene, si, data, rec, active, pieces, visibility):
    """One-bounce radiance at the receivers (Color3f), summed over both reflector loops."""
    b, fx = data.buffers, data.effects
    x = mi.Point3d(rec.p)
    L = mi.Color3f(0.0)
    lobe_x = (mi.Vector3d(rec.lobe_axis), mi.Float64(rec.lobe_sharpness))

    if fx['diffuse_diffuse'] or fx['diffuse_glossy']:
        def body(i, acc):
            v, c, nT = _triangle(b, i, active)
            a0, a1, a2 = v[0] - x, v[1] - x, v[2] - x
            to_rec = rec.p - c
            h, off = _off_plane(to_rec, nT)
            front = h > 0
            Ld = dr.select(front, dr.gather(mi.Color3f, b['radiance_front'], i, active),
                           dr.gather(mi.Color3f, b['radiance_back'], i, active))
            w = dr.normalize(-to_rec)                       # omega*: receiver -> centroid
            Ld *= transmission(dr.abs(dr.dot(nT, w)), dr.gather(mi.Float, b['tri_diffuse_eta'], i, active))
            on = active & off & dr.any(Ld > 0)
            on &= _visible(scene, si, c, visibility, on)
            term = mi.Color3f(0.0)
            if fx['diffuse_diffuse']:
                gamma = mi.Vector3f(triangle.vector_irradiance(a0, a1, a2))
                term += rec.diffuse_factor(w) * dr.maximum(dr.dot(rec.n, gamma), 0.0)
            if fx['diffuse_glossy']:
                S = mi.Float(triangle.sg_triangle_integral(a0, a1, a2, *lobe_x, pieces))
                term += rec.glossy_factor(w) * S
            acc = dr.select(on, acc + Ld * term, acc)
            return i + 1, acc
        _, L = dr.while_loop((mi.UInt32(0), L), lambda i, acc: active & (i < data.n_triangles), body,
                             labels=('i', 'L'), label='sgreflect_diffuse_reflectors')

    if fx['glossy_diffuse'] or fx['glossy_glossy']:
        def body(j, acc):
            on = mi.Bool(active)
            t = dr.gather(mi.UInt32, b['lobe_tri'], j, on)
            v, c, nT = _triangle(b, t, on)
            a0, a1, a2 = v[0] - x, v[1] - x, v[2] - x
            to_rec = rec.p - c
            h, off = _off_plane(to_rec, nT)
            on &= off & (h * dr.gather(mi.Float, b['lobe_side'], j, on) > 0)
            axis = -dr.gather(mi.Vector3f, b['lobe_axis'], j, on)        # as seen from the receiver
            lam = dr.gather(mi.Float, b['lobe_sharpness'], j, on)
            A = dr.gather(mi.Color3f, b['lobe_amplitude'], j, on)
            w = dr.normalize(-to_rec)
            on &= _visible(scene, si, c, visibility, on)
            term = mi.Color3f(0.0)
            if fx['glossy_diffuse']:
                S = mi.Float(triangle.sg_triangle_integral(a0, a1, a2, mi.Vector3d(axis), mi.Float64(lam), pieces))
                term += rec.diffuse_factor(w) * (dr.maximum(dr.dot(rec.n, w), 0.0) * S)
            if fx['glossy_glossy']:
                p, lam_p, log_mu = sg.sg_product(mi.Vector3d(axis), mi.Float64(lam), *lobe_x)
                S = mi.Float(triangle.sg_triangle_integral(a0, a1, a2, p, lam_p, pieces) * dr.exp(log_mu))
                term += rec.glossy_factor(w) * S
            acc = dr.select(on, acc + A * term, acc)
            return j + 1, acc
        _, L = dr.while_loop((mi.UInt32(0), L), lambda j, acc: active & (j < data.n_lobes), body,
                             labels=('j', 'L'), label='sgreflect_glossy_lobes')
    return L
