"""The render-time kernel: one-bounce light at a receiver from every reflector (ALGORITHM.md §3.3–3.4).

For a receiver x (normal n, direction o toward the camera) and a reflector triangle T seen from x
as the spherical triangle Omega_T, with omega* the direction in which the smooth factors are taken
(the centroid direction, turned toward the lobe's axis for lobes sharp against the triangle; over
triangles seen wider than MEAN_DIRECTION_RADIUS, the lobe's mean direction over Omega_T):

  diffuse -> diffuse  L_d T(n_T.r) k_d/pi T(n.omega*) T(n.o) max(0, n . Gamma_T)   (Gamma_T exact)
  diffuse -> glossy   L_d T(n_T.r) H(omega*) R_x(omega*) S_T(p_x, lambda_x)
  glossy  -> diffuse  A O(omega*) R(omega*) k_d/pi T(n.omega*) T(n.o) max(0, n.omega*) S_T(-i_r, lambda_r)
  glossy  -> glossy   A O(omega*) R(omega*) H(omega*) R_x(omega*) mu S_T(p, lambda),
                      (p, lambda, log mu) = the product of the two lobes

with the receiver's glossy lobes p_x = reflect(o, n), lambda_x = lambda_D / (4 n.o) (one per NDF
lobe, ``sg.ndf_lobes``; their terms are summed), the smooth factor
H(w) = k_s mu_D c F(w.h) G1(n.w) G1(n.o) / (4 n.o) (c: ``lobe_energy``), the reflector's outgoing
factor O(w) = G1(n_T.r)/(n_T.r) toward r = -w (``reflected_light.outgoing_factor``, n_T its shading
normal at the centroid), the reflector lobe's shape factor R(w), the exact reflection of a point
light's NDF lobe over the model lobe toward r (``reflected_light.lobe_shape_factor``; 1 for area
lights), R_x(w) the same for each of the receiver's lobes, by reciprocity with o in the light's
place (``Receiver.lobe_shape``), each shape factor blended toward 1 by the part of its lobe the
triangle holds (``reflected_light.held_blend``), and S_T the SG integral over Omega_T
(``triangle.sg_triangle_integral``, Float64). In the two terms with one warped lobe (diffuse ->
glossy, glossy -> diffuse) the lobe is stretched as the warp stretches it (``sg.WarpStretch``:
broader in its plane of incidence, sharper across it) and S_T is taken over the mapped triangle;
the product of two lobes (glossy -> glossy) stays isotropic, with its own energy correction.
In the glossy -> diffuse term the reflector lobe's axis varies over the triangle (the vertex
normals of a curved surface, the light's direction from each vertex): the triangle is first
warped so that the axis is fixed over it, to first order, and S_T scaled by the ratio of the
solid angles (``_focused``; the smooth factors are taken at the point of T that omega* of the
warped triangle stands for, clipped into T). This is the focusing inside a triangle that makes a caustic: on the
ring the indirect image's rel L1 against the path tracer went 0.0361 -> 0.0316 (brute force
0.0302), against quadrature of the varying axis the median error 9 % -> 0.6 %
(tests/test_triangle.py). A receiver next to the triangle (seen wider than FOCUS_RADIUS) gets
it faded out: there the first-order warp was wrong. The same warp of the product lobe (glossy -> glossy, the product's
axis turning by its share of the reflector axis's turn) changed nothing on the ring (0.0316)
and made its indirect pass 54 % slower, so it is not done there. ``triangle_radiance`` evaluates one triangle: its
diffuse terms, then a symbolic loop over its lobe slots (one per light, NDF lobe and side);
``indirect`` loops over the triangles outside any tree and hands the trees to ``cut``. The terms
a scene lacks are not traced at all. A triangle's radiance, a lobe over a triangle and a tree
node's estimate are each a function of their own in the kernel (``kernel_function``), which
keeps LLVM's compile time down. Directions point away from the surface they belong to.
"""
from dataclasses import dataclass, replace
import functools
import math
import operator
from types import SimpleNamespace

import drjit as dr
import mitsuba as mi

from . import cut, direct_estimate, kernel_function, lobe_energy, materials, sg, triangle
from .reflected_light import held_blend, lobe_shape_factor, outgoing_factor, shape_factor, transmission
from .visibility import raytrace, receiver as receiver_visibility

COS_EPS = 1e-4


@dataclass
class Receiver:
    """The receiver's material at each lane, as SG lobes and smooth factors (world space).

    lobe_sharpness, lobe_amplitude: one entry per NDF lobe (``sg.ndf_lobes``, ``sg.NDF_LOBES``),
    all around lobe_axis, stretched by lobe_stretch; an amplitude of 0 marks an unused lobe.
    lobe_correction: the stretched lobes' energy correction c (``lobe_energy``; in the amplitudes);
    lobe_iso: the amplitudes' factor where the lobes are used isotropic (c_iso / c)."""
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
    lobe_sharpness: list
    lobe_amplitude: list
    lobe_stretch: sg.WarpStretch
    lobe_correction: mi.Float
    lobe_iso: mi.Float

    def smith_g1(self, cos_theta):
        return dr.select(self.ggx, sg.smith_g1(cos_theta, self.alpha, 'ggx'),
                         sg.smith_g1(cos_theta, self.alpha, 'beckmann'))

    def diffuse_factor(self, w):
        """k_d/pi T(n.w) T(n.o) (the Lambertian part of the BRDF; no cosine)."""
        return self.diffuse * dr.inv_pi * transmission(dr.dot(self.n, w), self.diffuse_eta) \
            * transmission(self.cos_o, self.diffuse_eta)

    def glossy_factor(self, w):
        """H(w) / mu = k_s F G1 G1 / (4 n.o): the glossy BRDF times n.w over its SG lobes,
        without the lobes' amplitudes mu."""
        cos_w = dr.dot(self.n, w)
        h = dr.normalize(w + self.o)
        F = sg.fresnel_complex(dr.clip(dr.dot(w, h), 0.0, 1.0), self.eta, self.k)
        G = self.smith_g1(dr.maximum(cos_w, COS_EPS)) * self.smith_g1(self.cos_o)
        H = self.specular * F * (G / (4.0 * dr.maximum(self.cos_o, COS_EPS)))
        return dr.select(cos_w > 0, H, 0.0)

    def lobe_shape(self, w, sharpness, stretched):
        """Shape factor of the lobe of `sharpness` toward w: the exact warped NDF lobe over the
        model's (``reflected_light.lobe_shape_factor``; by reciprocity o takes the light's place),
        for the stretched lobe or, `stretched` False, the isotropic one of the glossy -> glossy
        product. The warp is exact only near the lobe's axis: seen low, a GGX 0.5 floor's lobes
        were 2-4x too dark 40-75 degrees of half vector off it."""
        c = self.lobe_correction if stretched else self.lobe_correction * self.lobe_iso
        return lobe_shape_factor(w, self.lobe_axis, self.n, sharpness, self.lobe_stretch if stretched else None, c,
                                 ~self.ggx)


def receiver_texture(si, buffers, active):
    """The factors (Color3f, Color3f) on the receiver material's diffuse and specular colours at
    si where its reflectance is a texture (``materials.texture_scale``; 1 elsewhere)."""
    key = dr.reinterpret_array(mi.UInt32, si.bsdf())
    g3 = lambda name: dr.gather(mi.Color3f, buffers['mat_' + name], key, active)
    return materials.texture_scale(si, g3('diffuse_texture'), g3('specular_texture'), active)


def receiver(si, buffers, active, textured=False, texture=None):
    """Gather the receiver material of each lane (by the BSDF's registry id) and build its lobe.
    textured: some receiver's reflectance is a texture, its colours then scaled by `texture`
    (the factors of ``receiver_texture``, e.g. averaged over a pixel) or, None, by those at si;
    False keeps the BSDF calls out of the kernel."""
    key = dr.reinterpret_array(mi.UInt32, si.bsdf())
    g3 = lambda name: dr.gather(mi.Color3f, buffers['mat_' + name], key, active)
    g1 = lambda name: dr.gather(mi.Float, buffers['mat_' + name], key, active)
    diffuse, specular = g3('diffuse'), g3('specular')
    if textured:
        scale_d, scale_s = receiver_texture(si, buffers, active) if texture is None else texture
        diffuse, specular = diffuse * scale_d, specular * scale_s
    o = si.to_world(si.wi)
    n = mi.Vector3f(si.sh_frame.n)
    cos_o = dr.dot(n, o)
    flip = (g1('twosided') > 0) & (cos_o < 0)
    n = dr.select(flip, -n, n)
    cos_o = dr.select(flip, -cos_o, cos_o)
    alpha = dr.maximum(g1('alpha'), 1e-4)
    ggx = g1('ggx') > 0
    ndf = lambda name, k: dr.gather(mi.Float, buffers['mat_ndf_' + name], key * sg.NDF_LOBES + k, active)
    correction = lobe_energy.correction(alpha, cos_o, ggx, True)
    axis = sg.reflect(o, n)                       # the warped lobes share their axis
    lams = [sg.warp_ndf_lobe(o, n, ndf('sharpness', k))[1] for k in range(sg.NDF_LOBES)]
    mus = [ndf('amplitude', k) * correction for k in range(sg.NDF_LOBES)]
    return Receiver(p=si.p, n=n, o=o, cos_o=cos_o, diffuse=diffuse, specular=specular,
                    alpha=alpha, ggx=ggx, eta=g3('eta'), k=g3('k'), diffuse_eta=g1('diffuse_eta'),
                    lobe_axis=axis, lobe_sharpness=lams, lobe_amplitude=mus,
                    lobe_stretch=sg.WarpStretch.of(axis, n, dr.sqrt(dr.clip(cos_o, sg.STRETCH_MIN_COS, 1.0))),
                    lobe_correction=correction,
                    lobe_iso=lobe_energy.correction(alpha, cos_o, ggx, False) / correction), \
        active & (cos_o > 0)


#: A lobe whose value at the triangle's closest direction is below this fraction of its peak
#: is skipped (its contribution is bounded by CULL x peak x solid angle).
CULL = 1e-5
#: Triangles seen from the receiver with an angular radius above this (rad) take their smooth
#: factors in the SG-weighted mean direction over the triangle (``_lobe_over_triangle``).
MEAN_DIRECTION_RADIUS = 0.3
_COS_MEAN_DIRECTION_RADIUS = math.cos(MEAN_DIRECTION_RADIUS)


@dataclass
class _Reflector:
    """One reflector triangle as seen from the receivers (world space, Float64 vertices)."""
    a: list             # vertices minus the receiver position (mi.Vector3d)
    centroid: mi.Point3f
    targets: object     # () -> where the shadow rays toward the triangle end (scene_data._visibility_targets)
    normal: mi.Vector3f
    w: mi.Vector3f      # omega*: unit direction from the receiver to the centroid
    cos_radius: mi.Float  # cosine of the angular radius of the triangle seen from the receiver
    height: mi.Float    # signed distance of the receiver from the triangle's plane
    off_plane: mi.Bool  # the receiver is clearly off that plane (else it sees no solid angle)


def _reflector(buffers, i, x, p, active):
    v = [dr.gather(mi.Point3d, buffers[f'v{k}'], i, active) for k in range(3)]
    centroid = (v[0] + v[1] + v[2]) * (1.0 / 3.0)
    a = [vk - x for vk in v]
    centroid_f = mi.Point3f(centroid)
    normal = dr.gather(mi.Vector3f, buffers['normal'], i, active)
    d = centroid_f - p
    dist = dr.norm(d)
    radius = mi.Float(dr.sqrt(dr.maximum(dr.maximum(dr.squared_norm(v[0] - centroid),
                                                    dr.squared_norm(v[1] - centroid)),
                                         dr.squared_norm(v[2] - centroid))))
    sin_r = dr.minimum(radius / dr.maximum(dist, 1e-30), 1.0)
    h = -dr.dot(d, normal)

    def targets():
        """Its four visibility targets (``scene_data._visibility_targets``: the centroid and a
        point toward each vertex, of the lit part where it is partly lit), lifted off a curved
        surface's facet."""
        bulge = dr.gather(mi.Float, buffers['bulge'], i, active)
        return [raytrace.lifted(dr.gather(mi.Point3f, buffers['vis_target'], 4 * i + k, active), normal, bulge, p)
                for k in range(4)]
    return _Reflector(a=a, centroid=centroid_f, targets=targets, normal=normal, w=d / dr.maximum(dist, 1e-30),
                      cos_radius=dr.safe_sqrt(1.0 - sin_r * sin_r), height=h,
                      off_plane=dr.abs(h) > 1e-5 * dist)


def _may_reach(T, axis, sharpness, log_amplitude=0.0):
    """False where the lobe is below CULL of its peak over the whole triangle (a cheap bound)."""
    cos_axis = dr.clip(dr.dot(T.w, axis), -1.0, 1.0)
    sin_axis = dr.safe_sqrt(1.0 - cos_axis * cos_axis)
    sin_r = dr.safe_sqrt(1.0 - T.cos_radius * T.cos_radius)
    # cos(max(0, angle(axis, w) - radius)), without the arc cosines
    c_up = dr.select(cos_axis >= T.cos_radius, 1.0, cos_axis * T.cos_radius + sin_axis * sin_r)
    return log_amplitude + sharpness * (c_up - 1.0) > dr.log(CULL)


def _peak_direction(T, axis, sharpness):
    """Representative direction omega* for the smooth factors of one lobe over triangle T.

    The centroid direction for broad lobes; for lobes sharp against the triangle's angular
    radius r, the direction of the triangle nearest the lobe's axis (the centroid direction turned
    toward the axis by at most r), where the SG's mass lies. The blend weight is
    lambda r^2 / (1 + lambda r^2).
    """
    sin_r = dr.safe_sqrt(1.0 - T.cos_radius * T.cos_radius)
    r = dr.atan2(sin_r, T.cos_radius)
    cos_a = dr.clip(dr.dot(T.w, axis), -1.0, 1.0)
    angle = dr.acos(cos_a)
    t = sharpness * r * r / (1.0 + sharpness * r * r)
    step = dr.minimum(angle, r) * t
    # unit vector in the plane of (w, axis), perpendicular to w
    perp = axis - cos_a * T.w
    perp_n = dr.norm(perp)
    turn = dr.select(perp_n > 1e-7, perp / dr.maximum(perp_n, 1e-7), 0.0)
    return dr.normalize(T.w * dr.cos(step) + turn * dr.sin(step))


def _cos_to_farthest(w, vertices):
    """Cosine of the angle between unit direction w (Vector3f) and the farthest of the vertex
    directions (any length, any precision): the angular radius of the cone around w holding them."""
    unit = lambda v: mi.Vector3f(v) * dr.rsqrt(dr.maximum(mi.Float(dr.squared_norm(v)), 1e-30))
    return functools.reduce(dr.minimum, [dr.dot(w, unit(v)) for v in vertices])


def _mapped(T, stretch):
    """Triangle T as a stretched lobe sees it: its vertices mapped by M^-1 (``sg.WarpStretch``),
    its centroid direction and angular radius (to the farthest vertex) taken anew."""
    a = [stretch.pre(ak) for ak in T.a]
    w = dr.normalize(stretch.pre(T.w))
    return replace(T, a=a, w=w, cos_radius=_cos_to_farthest(w, a))


#: A warped triangle (``_focused``) holding less than this fraction of the triangle's solid angle
#: counts as focused to a point: its integral is the triangle's solid angle times the lobe at the
#: warped centroid.
FOCUS_MIN_RATIO = 1e-4
#: The warp (``_focused``) is whole over triangles seen within FOCUS_RADIUS[0] (rad; the angular
#: radius, ``_Reflector.cos_radius``), fades out (linearly in the cosine) to none at
#: FOCUS_RADIUS[1]. A first-order warp of the vertex directions assumes the axis varies linearly
#: over the triangle as the receiver sees it; a receiver next to the triangle sees most of its
#: solid angle in the few directions toward the nearest part, where the axis hardly varies, and
#: the warp's one ratio of solid angles there was wrong: next to the seminar's GGX triangle's
#: foot the floor got 0.50 of the path tracer's caustic at 0.002 from it and 0.88 at 0.03 (0.85
#: and 0.94 faded out), where the seminar's triangle lost most of its error (its indirect rel MSE
#: 1.61e-5 -> 1.04e-5, the ring's 4.70e-5 -> 4.60e-5, the sharp triangle's unchanged).
FOCUS_RADIUS = (MEAN_DIRECTION_RADIUS, 1.0)
_FOCUS_COS = tuple(math.cos(r) for r in FOCUS_RADIUS)


@dataclass
class _Focus:
    """A reflector triangle seen through the variation of a lobe's axis over it (``_focused``)."""
    T: _Reflector       # the warped triangle (unit vertex directions), where the lobe's axis is fixed
    omega: mi.Float     # Omega_T [sr]
    jacobian: mi.Float  # Omega_T / Omega_T'
    point: mi.Bool      # the warped triangle has collapsed (FOCUS_MIN_RATIO)
    back: object        # omega' (a direction of the warped triangle) -> the direction of T it stands for

    def integral(self, S_warped, lobe_at_centre):
        """The lobe's integral over T from its integral over the warped triangle, or, where that
        collapsed, from the lobe's value at the warped centroid."""
        return dr.select(self.point, self.omega * lobe_at_centre, S_warped * self.jacobian)


def _focused(T, axis, deviation):
    """Triangle T warped so that the lobe's axis is the same over it, to first order.

    The axis of a curved (or nearby-lit) reflector's lobe differs from vertex to vertex: p_k =
    p - d_k at vertex k (p: `axis`, as seen from the receiver; d_k: the vertex's deviation,
    ``reflected_light.vertex_axis_deviation``, which points away from the reflector like the lobe's
    own axis). The lobe toward
    direction w, exp(lambda (w.p(w) - 1)), is then the fixed lobe at w' = Q(w)^T w, Q(w) the
    rotation taking p to p(w). With w' taken linear over the triangle (each vertex direction
    rotated by its own Q_k^T, the rotation taking p_k to p), the integral over Omega_T is the
    integral of the fixed lobe over the warped triangle Omega_T' times Omega_T / Omega_T'. That is
    the focusing within a triangle that makes a caustic: where the reflected axes converge on the
    receiver the warped triangle shrinks around the axis, and the receiver sees the whole triangle
    at the lobe's peak. Float64 (the deviations are small differences of directions)."""
    p = mi.Vector3d(axis)
    has_axis = dr.squared_norm(p) > 0                   # (inactive lanes gather none)
    p = dr.select(has_axis, dr.normalize(p), 0.0)
    w = [dr.normalize(a) for a in T.a]
    fade = dr.clip((T.cos_radius - _FOCUS_COS[1]) / (_FOCUS_COS[0] - _FOCUS_COS[1]), 0.0, 1.0)
    deviation = [d_k * fade for d_k in deviation]
    warped = []
    for w_k, d_k in zip(w, deviation):
        p_k = dr.normalize(p - mi.Vector3d(d_k))
        # rotation taking p_k to p: v -> c v + u x v + u (u.v) / (1 + c), u = p_k x p, c = p_k.p
        u, c = dr.cross(p_k, p), dr.dot(p_k, p)
        rotated = c * w_k + dr.cross(u, w_k) + u * (dr.dot(u, w_k) / dr.maximum(1.0 + c, 1e-12))
        warped.append(dr.select(has_axis & (c > -0.5), rotated, w_k))
    omega = triangle.solid_angle(*T.a)
    omega_w = triangle.solid_angle(*warped)
    point = omega_w <= FOCUS_MIN_RATIO * omega
    centre = mi.Vector3f(dr.normalize(warped[0] + warped[1] + warped[2]))
    volume = dr.dot(warped[0], dr.cross(warped[1], warped[2]))

    def back(direction):
        """The direction of T at the same (gnomonic) barycentric coordinates in the warped
        triangle as `direction` (clipped to the triangle; its centroid where it collapsed)."""
        q = mi.Vector3d(direction)
        inv_volume = dr.select(point, 0.0, dr.rcp(volume))
        beta = [dr.dot(q, dr.cross(warped[(k + 1) % 3], warped[(k + 2) % 3])) * inv_volume for k in range(3)]
        beta = [dr.select(point, 1.0, dr.maximum(b_k, 0.0)) for b_k in beta]
        mapped = beta[0] * w[0] + beta[1] * w[1] + beta[2] * w[2]
        return mi.Vector3f(dr.select(dr.squared_norm(mapped) > 0, dr.normalize(mapped), T.w))
    return _Focus(T=replace(T, a=warped, w=centre, cos_radius=_cos_to_farthest(centre, warped)),
                  omega=mi.Float(omega), jacobian=mi.Float(omega / dr.maximum(omega_w, 1e-300)), point=point,
                  back=back)


def _may_reach_stretched(T, axis, sharpness, stretch):
    """``_may_reach`` for a stretched lobe (``sg.stretched_sg_max`` beyond the angle between the
    axis and the triangle's bounding cone)."""
    angle = sg.angle_between(T.w, axis) - dr.acos(dr.clip(T.cos_radius, -1.0, 1.0))
    return sg.stretched_sg_max(sharpness, stretch.s, angle) > CULL


def _lobe_over_triangle(T, axis, sharpness, pieces, active, stretch=None):
    """(S_T, omega) of one lobe over triangle T: the SG integral (Float) and the direction in which
    the term's smooth factors are taken. For a stretched lobe T is ``_mapped`` by its stretch, and
    the integral and direction are computed for the isotropic lobe there; omega is mapped back.

    omega is ``_peak_direction``'s omega*, except over triangles seen wider than
    MEAN_DIRECTION_RADIUS, where the smooth factors vary too much across the triangle for a
    heuristic direction: there it is the SG-weighted mean direction m = int_T w G(w) dw, the
    gradient of F(q) = int_T exp(w.q - lambda) dw at q = lambda p, by forward differences of S_T
    along the lobe's own frame (steps of 0.003 max(1, sqrt(lambda)) in q: the step's bias, from
    the second moment, was up to 6 degrees at 0.1). S_T and the three stepped integrals are one
    symbolic loop over a single traced S_T, which runs once on the other lanes, and the whole is a
    function of its own in the kernel (``kernel_function``). Measured against quadrature: within 0.5 degrees
    of the mean direction, where omega* was up to 75 degrees off (tests/test_triangle.py); at a
    caustic point near the ring's foot the model went from -16.4 % to -6.9 % of the truth
    (benchmarks/caustic_breakdown.py).
    """
    S, omega = kernel_function.call(functools.partial(_isotropic_lobe_over_triangle, pieces=pieces),
                                    T.a, T.w, T.cos_radius, mi.Vector3d(axis), mi.Float64(sharpness), active=active)
    omega = dr.select(active, omega, T.w)       # the call leaves 0 on the other lanes
    return S, omega if stretch is None else dr.normalize(stretch.post(omega))


def _isotropic_lobe_over_triangle(a, w, cos_radius, axis, lam, active, pieces):
    """``_lobe_over_triangle`` for the isotropic lobe (axis: unit, Vector3d; lam: Float64) over
    the triangle with vertices a (minus the receiver), centroid direction w and cos_radius."""
    T = SimpleNamespace(a=a, w=w, cos_radius=cos_radius)
    wide_view = T.cos_radius < _COS_MEAN_DIRECTION_RADIUS
    across = mi.coordinate_system(axis)
    h = 0.003 * dr.maximum(dr.sqrt(lam), 1.0)
    run = lambda k, S: active & ((k == 0) | ((k < 4) & (S > 0) & wide_view))

    def body(k, S, m):
        # k = 0: S_T itself; k = 1, 2, 3: F after a step h along across[0], across[1], the axis
        step, along = k > 0, k == 3
        e = mi.Vector3d(dr.select(k == 1, across[0], dr.select(k == 2, across[1], axis)))
        lam_k = dr.select(step, dr.select(along, lam + h, dr.sqrt(lam * lam + h * h)), lam)
        # exp(|q + h e| - lambda): h exactly along the axis, h^2 / (|q + h e| + lambda) across it
        grow = dr.select(step, dr.select(along, h, h * h / (lam_k + lam)), 0.0)
        axis_k = dr.select(step, (axis * lam + e * h) / lam_k, axis)
        F = dr.exp(grow) * mi.Float64(_sg_integral(T, axis_k, lam_k, pieces, run(k, S)))
        return k + 1, dr.select(step, S, mi.Float(F)), dr.select(step, m + e * ((F - mi.Float64(S)) / h), m)

    _, S, m = dr.while_loop((mi.UInt32(0), mi.Float(0.0), mi.Vector3d(0.0)), lambda k, S, m: run(k, S), body,
                            labels=('k', 'S', 'm'), label='sgreflect_lobe_over_triangle')
    # normalised in Float64: for S near Float32's underflow the square of m in Float32 is
    # subnormal, which the calling thread keeps and rsqrt turns into inf (NaN pixels once)
    wide = active & (S > 0) & wide_view & (dr.squared_norm(m) > 0)
    return S, dr.select(wide, mi.Vector3f(dr.normalize(m)), _peak_direction(T, mi.Vector3f(axis), mi.Float(lam)))


def _sg_integral(T, axis, sharpness, pieces, active):
    """S_T for the lanes in `active` (Float32 result); a real branch, so whole skipped packets cost nothing."""
    return dr.if_stmt((mi.Vector3d(axis), mi.Float64(sharpness)), active,
                      lambda ax, lam: mi.Float(triangle.sg_triangle_integral(*T.a, ax, lam, pieces)),
                      lambda ax, lam: mi.Float(0.0))


def triangle_radiance(scene, si, data, rec, t, active, pieces, visibility):
    """Exact one-bounce radiance (Color3f) at the receivers from reflector triangle `t` (UInt32 per
    lane): the diffuse terms from its diffusely reflected radiance, then the glossy terms of each
    of its lobe slots (a symbolic loop; empty slots cost a gather). Visibility is traced once per
    triangle, by the first term that can reach the receiver."""
    b, fx = data.buffers, data.effects
    x = mi.Point3d(rec.p)
    T = _reflector(b, t, x, rec.p, active)
    # a triangle wholly behind the receiver's tangent plane sends it nothing, as a tree node's
    # bounding box there does (``cut``): the SG integral over it would count the lobes' tails
    # below the horizon, and the smooth factors' one direction per triangle can lie above it
    # (brute force took 2 % of a grazing-lit panel's light from the floor behind it)
    n = mi.Vector3d(rec.n)
    height = functools.reduce(dr.maximum, [dr.dot(n, ak) for ak in T.a])
    reach = functools.reduce(dr.maximum, [dr.norm(ak) for ak in T.a])
    on = active & T.off_plane & (height > 1e-6 * reach)
    has_diffuse = on & dr.any(rec.diffuse > 0)
    has_glossy = on & dr.any(rec.specular > 0)
    seen = mi.Float(-1.0)                # -1: not traced yet

    def visibility_for(seen, need):
        need &= seen < 0
        return dr.select(need, receiver_visibility(scene, si, rec.n, b, t, T.targets, visibility, need), seen)

    L = mi.Color3f(0.0)
    if fx['diffuse_diffuse'] or fx['diffuse_glossy']:
        Ld = dr.select(T.height > 0, dr.gather(mi.Color3f, b['radiance_front'], t, on),
                       dr.gather(mi.Color3f, b['radiance_back'], t, on))
        Ld *= transmission(dr.abs(dr.dot(T.normal, T.w)), dr.gather(mi.Float, b['tri_diffuse_eta'], t, on))
        lit = dr.any(Ld > 0)
        dd = has_diffuse & lit if fx['diffuse_diffuse'] else mi.Bool(False)
        dg = [has_glossy & lit & (mu > 0) & _may_reach_stretched(T, rec.lobe_axis, lam, rec.lobe_stretch)
              if fx['diffuse_glossy'] else mi.Bool(False) for lam, mu in zip(rec.lobe_sharpness, rec.lobe_amplitude)]
        seen = visibility_for(seen, functools.reduce(operator.or_, dg, dd))
        term = mi.Color3f(0.0)
        if fx['diffuse_diffuse']:
            gamma = mi.Vector3f(triangle.vector_irradiance(*T.a))
            term += dr.select(dd, rec.diffuse_factor(T.w) * dr.maximum(dr.dot(rec.n, gamma), 0.0), 0.0)
        if fx['diffuse_glossy']:
            T_x = _mapped(T, rec.lobe_stretch)
            for lam, mu, on_k in zip(rec.lobe_sharpness, rec.lobe_amplitude, dg):
                S, w = _lobe_over_triangle(T_x, rec.lobe_axis, lam, pieces, on_k & (seen > 0), rec.lobe_stretch)
                term += rec.glossy_factor(w) * held_blend(rec.lobe_shape(w, lam, True), S, lam) * (mu * S)
        L += Ld * term * dr.maximum(seen, 0.0)

    if fx['glossy_diffuse'] or fx['glossy_glossy']:
        n_s = dr.gather(mi.Vector3f, b['shading_normal'], t, on)
        alpha = dr.gather(mi.Float, b['reflector_alpha'], t, on)
        ggx = dr.gather(mi.Float, b['reflector_ggx'], t, on) > 0

        def body(s, seen, acc):
            j = t * data.n_slots + s
            A = dr.gather(mi.Color3f, b['lobe_amplitude'], j, on)
            side = dr.gather(mi.Float, b['slot_side'], s, on)
            lit = on & dr.any(A > 0) & (T.height * side > 0)
            toward = lambda w: outgoing_factor(-side * dr.dot(n_s, w), alpha, ggx)   # w: receiver -> reflector
            axis = -dr.gather(mi.Vector3f, b['lobe_axis'], j, lit)        # as seen from the receiver
            lam = dr.gather(mi.Float, b['lobe_sharpness'], j, lit)
            iso = dr.gather(mi.Float, b['lobe_iso'], j, lit)
            stretch = sg.WarpStretch.of(axis, n_s, dr.gather(mi.Float, b['lobe_stretch'], j, lit))
            shape = shape_factor(b, s, lit, axis, side * n_s, lam, alpha, ggx)
            gd = mi.Bool(False)
            if fx['glossy_diffuse']:
                deviation = [dr.gather(mi.Vector3f, b[f'lobe_deviation{k}'], j, lit) for k in range(3)]
                focus = _focused(T, axis, deviation)
                gd = lit & has_diffuse & _may_reach_stretched(focus.T, axis, lam, stretch)
            gg = [mi.Bool(False)] * sg.NDF_LOBES
            if fx['glossy_glossy']:
                for k, (lam_x, mu) in enumerate(zip(rec.lobe_sharpness, rec.lobe_amplitude)):
                    p, lam_p, log_mu = sg.sg_product(axis, lam, rec.lobe_axis, lam_x)
                    gg[k] = lit & has_glossy & (mu > 0) & _may_reach(T, p, lam_p, log_mu)
            seen = visibility_for(seen, functools.reduce(operator.or_, gg, gd))
            term = mi.Color3f(0.0)
            if fx['glossy_diffuse']:
                S, w_focus = _lobe_over_triangle(_mapped(focus.T, stretch), axis, lam, pieces, gd & (seen > 0),
                                                 stretch)
                S = focus.integral(S, dr.exp(sg.stretched_sg_log(focus.T.w, axis, lam, stretch)))
                w = focus.back(w_focus)
                term += rec.diffuse_factor(w) * (dr.maximum(dr.dot(rec.n, w), 0.0) * toward(w)
                                                 * shape(w_focus, stretch, S) * S)
            if fx['glossy_glossy']:
                for lam_x, mu, on_k in zip(rec.lobe_sharpness, rec.lobe_amplitude, gg):
                    # the product lobe in Float64: its sharpness and log-amplitude come from
                    # differences of large numbers (ALGORITHM.md §2.2)
                    p, lam_p, log_mu = sg.sg_product(mi.Vector3d(axis), mi.Float64(lam),
                                                     mi.Vector3d(rec.lobe_axis), mi.Float64(lam_x))
                    S, w = _lobe_over_triangle(T, p, lam_p, pieces, on_k & (seen > 0))
                    weight = mi.Float(dr.exp(log_mu))
                    term += rec.glossy_factor(w) * held_blend(rec.lobe_shape(w, lam_x, False), S * weight, lam_x) \
                        * (mu * rec.lobe_iso * iso * toward(w) * shape(w, None, S * weight) * S * weight)
            return s + 1, seen, acc + A * term * dr.maximum(seen, 0.0)
        _, _, L = dr.while_loop((mi.UInt32(0), seen, L), lambda s, seen, acc: on & (s < data.n_slots), body,
                                labels=('s', 'seen', 'L'), label='sgreflect_lobe_slots')
    return L


def indirect(scene, si, data, rec, active, pieces, visibility, cut_error, max_cut, cuts=None, with_direct=False):
    """One-bounce radiance at the receivers (Color3f) and the number of elements evaluated per
    receiver (Float): every loose triangle exactly, then through each reflector tree a cut of
    the receiver's own (``cut.tree_radiance``; ``cuts`` may be a ``cut.CutRecord`` to keep it)
    or, with ``cuts`` a ``cut.SharedCuts``, the merge of three cuts selected elsewhere, refined
    where it is too coarse for the receiver (``cut.merged_cut_radiance``).
    with_direct: the image holds the direct light too, so the cut's threshold is taken against
    the receiver's direct light (``direct_estimate``) plus its one-bounce light."""
    if not any(data.effects.values()):          # nothing reflects (every reflector in shadow)
        zero = dr.select(active, mi.Float(0.0), 0.0)
        return mi.Color3f(zero), zero

    def leaf(t, act):       # a function of its own in the kernel (``kernel_function``)
        return kernel_function.call(lambda si, rec, t, active: triangle_radiance(scene, si, data, rec, t, active,
                                                                                 pieces, visibility),
                                    si, rec, t, active=act)

    def body(t, acc):
        return t + 1, acc + leaf(t, active)
    _, L = dr.while_loop((mi.UInt32(0), mi.Color3f(0.0)), lambda t, acc: active & (t < data.n_loose), body,
                         labels=('t', 'L'), label='sgreflect_loose_triangles')
    count = dr.select(active, mi.Float(data.n_loose), 0.0)
    if data.n_roots:
        if isinstance(cuts, cut.SharedCuts):
            L, size = cut.merged_cut_radiance(scene, si, data, rec, L, leaf, active, visibility, cuts, cut_error,
                                              max_cut)
        else:
            direct = direct_estimate.direct_light(scene, si, active) if with_direct else mi.Float(0.0)
            L, size = cut.tree_radiance(scene, si, data, rec, L, leaf, active, cut_error, max_cut, visibility,
                                        direct, cuts)
        count += size
    return L, count
