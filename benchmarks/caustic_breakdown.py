"""Take one caustic pixel apart: which approximation of the glossy -> diffuse term costs what.

At the receiver seen through one pixel centre, the light its diffuse lobe gets from the glossy
lobes of sgreflect's reflector triangles (the ``glossy_diffuse`` term), evaluated five ways:

1. Monte Carlo: BSDF samples at the receiver, the reflector's glossy lobes lit by Mitsuba's
   light sampling (the truth, with its standard error);
2. quadrature over the triangles (k x k points each, those the receiver sees), Mitsuba's BSDF
   with the exact light direction at every point;
3. the same with the light direction and shading normal of each triangle's centroid (the
   model's "constant incidence", ALGORITHM.md §3.2);
4. the same with the model's SG radiance of each triangle (the GGX/Beckmann SG fit, warped and
   stretched, ``sg.WarpStretch``), without and with its shape factor
   (``reflected_light.shape_factor``) at every point,
   and then with its smooth factors (the reflector's outgoing factor, the receiver's BSDF and
   cosine) taken in one direction per triangle: the model's omega* (``one_bounce._peak_direction``),
   or the SG-weighted mean direction over the triangle, each without and with the shape factor
   there too (blended by the part of the lobe the triangle holds, as the model does);
5. the model itself (``sgreflect`` with ``effects=glossy_diffuse``, this pixel), without the
   reflector tree (brute force) and with it.

    .venv/bin/python benchmarks/caustic_breakdown.py scenes/glossy_ring.xml --pixel 45 64

Steps 2-4 use the receiver's own BSDF (Mitsuba's, diffuse lobes only) at every point, so they
differ only on the reflector's side; 4 -> 5 is the SG integral over the spherical triangle with
the receiver's smooth factors taken in one direction. Point, spot and directional lights only;
visibility from the light is not tested in 2-4 (pick a pixel whose reflectors are lit).
"""
import argparse

import numpy as np
import mitsuba as mi
import drjit as dr

from error_by_term import DIFFUSE, GLOSSY, component_context

def _vec(a):
    return mi.Vector3f(*np.asarray(a, np.float32).T)


def monte_carlo(scene, ray, samples):
    """(mean rgb, standard error of the channel mean) of the glossy -> diffuse light at the receiver."""
    ray = mi.Ray3f(mi.Point3f(*[dr.full(mi.Float, c[0], samples) for c in ray.o]),
                   mi.Vector3f(*[dr.full(mi.Float, c[0], samples) for c in ray.d]))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(7, samples)
    si = scene.ray_intersect(ray)
    bs, _ = si.bsdf(ray).sample(mi.BSDFContext(), si, sampler.next_1d(), sampler.next_2d(), si.is_valid())
    ok = si.is_valid() & (bs.pdf > 0)
    w = si.bsdf(ray).eval(component_context(DIFFUSE), si, bs.wo, ok) / dr.maximum(bs.pdf, 1e-30)
    ray2 = si.spawn_ray(si.to_world(bs.wo))
    si2 = scene.ray_intersect(ray2, ok)
    ok &= si2.is_valid()
    ds, light = scene.sample_emitter_direction(si2, sampler.next_2d(), True, ok)
    f = si2.bsdf(ray2).eval(component_context(GLOSSY), si2, si2.to_local(ds.d), ok)
    c = np.asarray(dr.select(ok, w * f * light, 0.0).numpy(), np.float64).reshape(3, -1)
    return c.mean(axis=1), c.mean(axis=0).std() / np.sqrt(samples)


def reflector_points(data, k):
    """Quadrature points on every triangle with a glossy lobe: (points (M, 3), triangle (M,),
    area weight (M,), face normals (N, 3), vertices (N, 3, 3))."""
    from mitsuba_sgreflect import geometry
    b = data.buffers
    V = np.stack([np.asarray(b[f'v{j}'].numpy()).reshape(-1, 3) for j in range(3)], axis=1)
    S = dr.width(b['slot_side'])
    amp = np.asarray(b['lobe_amplitude'].numpy()).reshape(-1, S, 3)[:len(V)]
    glossy = np.nonzero(amp.max(axis=(1, 2)) > 0)[0]
    cross = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / np.maximum(2 * area, 1e-30)[:, None]
    bary = geometry.stratified_barycentrics(k * k)
    P = np.einsum('sk,nkj->nsj', bary, V[glossy]).reshape(-1, 3)
    tri = np.repeat(glossy, len(bary))
    return P, tri, area[tri] / len(bary), normal, V, amp, S


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--pixel", type=int, nargs=2, metavar=("ROW", "COL"), required=True)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--k", type=int, default=40, help="quadrature points per triangle: k*k")
    ap.add_argument("--samples", type=int, default=1 << 22, help="Monte Carlo samples")
    args = ap.parse_args()
    mi.set_variant("llvm_ad_rgb")
    import mitsuba_sgreflect  # noqa: F401  (registers 'sgreflect')
    from mitsuba_sgreflect import compare, one_bounce, reflected_light, scene_data, sg

    scene = compare.load_scene(args.scene, {'resx': args.res, 'resy': args.res})
    if not all(mi.has_flag(e.flags(), mi.EmitterFlags.Delta) for e in scene.emitters()):
        raise SystemExit("caustic_breakdown: every light must be a point, spot or directional light (the "
                         "quadrature takes one light direction per point)")
    row, col = args.pixel
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.0, mi.Point2f((col + 0.5) / args.res, (row + 0.5) / args.res),
                                           mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    x = np.asarray(si.p.numpy(), np.float64).ravel()
    mc, mc_err = monte_carlo(scene, ray, args.samples)

    data = scene_data.prepare(scene, scene_data.Settings(effects="glossy_diffuse"))
    P, tri, dA, normal, V, amp, S = reflector_points(data, args.k)
    d = P - x
    dist = np.linalg.norm(d, axis=1)
    w = d / dist[:, None]
    M = len(P)

    def receiver_f(d):
        """The receiver's diffuse BSDF times its cosine toward directions d (K, 3), Mitsuba's own."""
        si_d = dr.gather(mi.SurfaceInteraction3f, si, dr.zeros(mi.UInt32, len(d)))
        return np.asarray(si_d.bsdf().eval(component_context(DIFFUSE), si_d, si_d.to_local(_vec(d))).numpy()).reshape(3, -1).T

    f_x = receiver_f(w)
    si_x = dr.gather(mi.SurfaceInteraction3f, si, dr.zeros(mi.UInt32, M))
    # which points the receiver sees, and the reflector's surface there
    hit = scene.ray_intersect(si_x.spawn_ray(_vec(w)))
    seen = np.abs(np.asarray(hit.t.numpy()) - dist) < 1e-3 * np.maximum(dist, 1e-3)
    seen &= np.einsum('ij,ij->i', -w, normal[tri]) > 0
    dw = np.abs(np.einsum('ij,ij->i', w, normal[tri])) / dist ** 2 * dA * seen

    def through_bsdf(at_centroid):
        it = mi.SurfaceInteraction3f(hit)
        q = V[tri].mean(axis=1) if at_centroid else P
        if at_centroid:          # the mean of the shading normals over the triangle's points
            n_s = np.asarray(hit.sh_frame.n.numpy()).reshape(3, -1).T * seen[:, None]
            n_c = np.zeros((len(V), 3))
            np.add.at(n_c, tri, n_s)
            n_c /= np.maximum(np.linalg.norm(n_c, axis=1, keepdims=True), 1e-30)
            it.sh_frame = mi.Frame3f(_vec(n_c[tri]))
        it.wi = it.to_local(_vec(-w))
        probe = dr.zeros(mi.Interaction3f, M)
        probe.p = mi.Point3f(*q.astype(np.float32).T)
        L = np.zeros((M, 3))
        for emitter in scene.emitters():
            ds, light = emitter.sample_direction(probe, mi.Point2f(0.5, 0.5))
            f = it.bsdf().eval(component_context(GLOSSY), it, it.to_local(ds.d))
            L += np.asarray((f * light).numpy()).reshape(3, -1).T
        return np.einsum('ij,ij,i->j', L, f_x, dw)

    b = data.buffers
    axis = np.asarray(b['lobe_axis'].numpy()).reshape(-1, S, 3)[:len(V)]
    lam = np.asarray(b['lobe_sharpness'].numpy()).reshape(-1, S)[:len(V)]
    stretch_s = np.asarray(b['lobe_stretch'].numpy()).reshape(-1, S)[:len(V)]
    side = np.asarray(b['slot_side'].numpy())
    N = len(V)
    alpha = dr.gather(mi.Float, b['reflector_alpha'], mi.UInt32(np.arange(N)))
    ggx = dr.gather(mi.Float, b['reflector_ggx'], mi.UInt32(np.arange(N))) > 0
    n_s = np.asarray(b['shading_normal'].numpy()).reshape(-1, 3)
    outgoing = lambda s, d, t: np.asarray(reflected_light.outgoing_factor(
        mi.Float(-side[s] * np.einsum('ij,ij->i', n_s[t], d)), dr.gather(mi.Float, alpha, mi.UInt32(t)),
        dr.gather(mi.Bool, ggx, mi.UInt32(t))).numpy())

    def stretch(s, t):
        """The sg.WarpStretch of slot s's lobes of triangles t, as seen from the receiver."""
        return sg.WarpStretch.of(_vec(-axis[t, s]), _vec(n_s[t]), mi.Float(stretch_s[t, s].astype(np.float32)))

    def lobe(s, t, d):
        """The model's (stretched, unit-amplitude) lobe of slot s of triangles t toward directions d."""
        pre = np.asarray(stretch(s, t).pre(_vec(d)).numpy(), np.float64).reshape(3, -1).T
        length = np.maximum(np.linalg.norm(pre, axis=1), 1e-30)
        return np.exp(lam[t, s] * (np.einsum('ij,ij->i', pre, -axis[t, s]) / length - 1)) / length ** 3

    def shape(s, t, d, held):
        """The model's shape factor of slot s's lobes of triangles t toward directions d
        (``reflected_light.shape_factor``), blended toward 1 by `held` (the unit lobe's integral
        over the triangle; 0: the factor itself); 0 where d is undefined (no lobe)."""
        ti = mi.UInt32(t)
        factor = reflected_light.shape_factor(b, mi.UInt32(s), mi.Bool(True), _vec(-axis[t, s]), _vec(side[s] * n_s[t]),
                                              mi.Float(lam[t, s].astype(np.float32)), dr.gather(mi.Float, alpha, ti),
                                              dr.gather(mi.Bool, ggx, ti))
        return np.nan_to_num(np.asarray(factor(_vec(d), stretch(s, t), mi.Float(np.broadcast_to(np.asarray(held, np.float32), len(t)).copy())).numpy()))

    # the model's SG radiance: with its smooth factors at every point, and in one direction per
    # triangle (omega*, the model's over narrow triangles, and the SG-weighted mean direction, its
    # over triangles seen wider than one_bounce.MEAN_DIRECTION_RADIUS)
    p_x = dr.gather(mi.Point3f, si.p, dr.zeros(mi.UInt32, N))
    view = one_bounce._reflector(b, mi.UInt32(np.arange(N)), mi.Point3d(p_x), p_x, mi.Bool(True))
    model_sg, model_sg_shaped = np.zeros(3), np.zeros(3)
    one_dir = {k: np.zeros(3) for k in ("omega*", "mean", "omega* shaped", "mean shaped")}
    for s in range(S):
        live = (amp[tri, s].max(axis=1) > 0) & (lam[tri, s] < 1e30)
        g = np.where(live, lobe(s, tri, w), 0.0)
        model_sg += np.einsum('ij,i,ij,i->j', amp[tri, s], g * outgoing(s, w, tri), f_x, dw)
        model_sg_shaped += np.einsum('ij,i,ij,i->j', amp[tri, s], g * outgoing(s, w, tri) * shape(s, tri, w, 0.0),
                                     f_x, dw)
        mass = np.zeros((N, 3))
        np.add.at(mass, tri, amp[tri, s] * (g * dw)[:, None])
        held = np.zeros(N)
        np.add.at(held, tri, g * dw)
        mean = np.zeros((N, 3))
        np.add.at(mean, tri, w * (g * dw)[:, None])
        st = stretch(s, np.arange(N))
        peak = st.post(one_bounce._peak_direction(one_bounce._mapped(view, st), _vec(-axis[:, s]),
                                                  mi.Float(lam[:, s].astype(np.float32))))
        peak = dr.normalize(peak)
        for name, d in (("omega*", np.asarray(peak.numpy()).reshape(3, -1).T),
                        ("mean", mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-30))):
            factors = np.einsum('ij,i,ij->ij', mass, outgoing(s, d, np.arange(N)), receiver_f(d))
            one_dir[name] += factors.sum(axis=0)
            one_dir[name + " shaped"] += np.einsum('ij,i->j', factors, shape(s, np.arange(N), d, held))

    def model(**cut):
        integrator = mi.load_dict({"type": "sgreflect", "direct": False, "effects": "glossy_diffuse",
                                   "edge_spp": 1, **cut})
        return np.asarray(mi.render(scene, integrator=integrator, spp=1), np.float64)[row, col, :3]

    truth = mc.mean()
    print(f"{args.scene} pixel ({row}, {col}) at {np.round(x, 4)}; {len(V)} reflector triangles, "
          f"{int(seen.sum())} of {M} quadrature points seen")
    print("| what is evaluated at the receiver | value | against the truth |")
    print("|---|---|---|")
    print(f"| Monte Carlo, {args.samples} samples | {truth:.5f} ± {mc_err:.5f} | — |")
    for name, v in [("quadrature, Mitsuba's BSDF, exact light direction", through_bsdf(False)),
                    ("quadrature, Mitsuba's BSDF, light direction and shading normal at each centroid",
                     through_bsdf(True)),
                    ("quadrature of the model's SG radiance per triangle", model_sg),
                    ("the same times its shape factor at every point", model_sg_shaped),
                    ("the same, its smooth factors in one direction per triangle: omega* (the model's "
                     "over narrow triangles)", one_dir["omega*"]),
                    ("the same, in the SG-weighted mean direction over each triangle (the model's over "
                     "wide ones)", one_dir["mean"]),
                    ("the same with the shape factor: in omega*", one_dir["omega* shaped"]),
                    ("the same with the shape factor: in the mean direction", one_dir["mean shaped"]),
                    ("the model without the tree (sgreflect, tree_threshold = 10^9)", model(tree_threshold=10 ** 9)),
                    ("the model (sgreflect, this pixel)", model())]:
        print(f"| {name} | {v.mean():.5f} | {100 * (v.mean() / truth - 1):+.1f} % |")


if __name__ == "__main__":
    main()
