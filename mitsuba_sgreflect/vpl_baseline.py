"""Virtual point lights (instant radiosity, Keller 1997): the benchmark's second baseline.

The seminar compares sgreflect with a VPL renderer at 256 VPLs. This one works like this:

1. **Shoot** ``vpl_count`` photons from the scene's emitters (``Scene.sample_emitter_ray``:
   point, spot, directional and area lights) and intersect the scene. A VPL is left at every
   first hit whose BSDF has a non-delta (diffuse or glossy) component; its flux is the photon's
   weight divided by the number of photons shot (photons that leave the scene count too), and
   it keeps the surface's frame, uv, BSDF and the photon's incoming direction, so that a glossy
   VPL reflects the light in the direction it came from.
2. **Gather** at the first hit x of every camera ray, over all VPLs y_k:
   ``L(x) = sum_k V(x, y_k) f_x(x -> y_k) cos_x f_y(wi_k -> x) cos_y Phi_k / max(d^2, d_min^2)``,
   with one shadow ray per VPL and the geometry term clamped at ``d_min = clamp`` x the scene's
   bounding-box diagonal (the usual cure for the bright splotches next to VPLs; it loses a
   little energy at distances below d_min). f cos is Mitsuba's ``BSDF.eval`` on both ends.
3. **Direct light** is Mitsuba's own ``direct`` integrator, rendered at the benchmark's spp.

The gather runs in Mitsuba's sampling pipeline at ``gather_spp`` samples per pixel (jittered in
the pixel, box filter as the scenes' film says), as a Dr.Jit symbolic loop over the VPL arrays.
The VPL count reaches the kernel as an opaque value and the arrays as evaluated buffers, so a
sweep over the count compiles the gather kernel once. VPLs on delta (smooth) surfaces are not
made: instant radiosity cannot represent mirror paths.
"""
import time
from dataclasses import dataclass
from functools import lru_cache

import drjit as dr
import mitsuba as mi

from . import image_io

VPL_SEED = 3_000_000   # photon seeds: independent of the reference's and the path tracer's


@dataclass
class VPLs:
    """Virtual point lights as evaluated device arrays (world space; flux in W, RGB)."""
    count: object          # UInt32, opaque: how many VPLs the arrays hold
    position: object       # Point3f
    frame_s: object        # Vector3f: the shading frame (s, t, n) at the VPL
    frame_t: object
    frame_n: object
    wi: object             # Vector3f, in the local shading frame: towards where the photon came from
    uv: object             # Point2f, for textured BSDFs
    flux: object           # Color3f
    bsdf: object           # BSDFPtr


def scene_diagonal(scene):
    """Length of the scene's bounding-box diagonal (scene units)."""
    return float(dr.norm(scene.bbox().extents()))


def shoot(scene, count, seed=VPL_SEED):
    """``count`` photons from the scene's emitters -> the VPLs at their first non-delta hits."""
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, count)
    ray, weight, _ = scene.sample_emitter_ray(mi.Float(0.0), sampler.next_1d(), sampler.next_2d(),
                                              sampler.next_2d(), mi.Bool(True))
    si = scene.ray_intersect(ray)
    bsdf = si.bsdf(ray)
    keep = si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth) & dr.any(weight > 0)
    idx = dr.compress(keep)
    g = lambda x: dr.gather(type(x), x, idx)
    frame = si.sh_frame
    vpls = VPLs(count=dr.opaque(mi.UInt32, dr.width(idx)), position=g(si.p), frame_s=g(frame.s),
                frame_t=g(frame.t), frame_n=g(frame.n), wi=g(si.wi), uv=g(si.uv),
                flux=g(weight / count), bsdf=g(bsdf))
    dr.eval(vpls.position, vpls.frame_s, vpls.frame_t, vpls.frame_n, vpls.wi, vpls.uv, vpls.flux,
            vpls.bsdf)
    return vpls


def gather(scene, si, vpls, d_min, active):
    """Radiance (Color3f) that the VPLs send to the camera from the surface interactions ``si``
    (``si.wi`` towards the camera); ``d_min`` (scene units) clamps the geometry term."""
    ctx = mi.BSDFContext()
    bsdf_x = si.bsdf()
    d_min2 = dr.square(d_min)

    def cond(k, L):
        return active & (k < vpls.count)

    def body(k, L):
        g = lambda x: dr.gather(type(x), x, k)
        si_y = dr.zeros(mi.SurfaceInteraction3f)
        si_y.p = p = g(vpls.position)
        si_y.sh_frame = mi.Frame3f(g(vpls.frame_s), g(vpls.frame_t), g(vpls.frame_n))
        si_y.n = si_y.sh_frame.n
        si_y.wi = g(vpls.wi)
        si_y.uv = g(vpls.uv)
        bsdf_y = g(vpls.bsdf)
        d = p - si.p
        dist2 = dr.squared_norm(d)
        w = d * dr.rsqrt(dist2)                                   # x -> y
        f_x = bsdf_x.eval(ctx, si, si.to_local(w), active)        # f cos at the receiver
        f_y = bsdf_y.eval(ctx, si_y, si_y.to_local(-w), active)   # f cos at the VPL
        visible = active & ~scene.ray_test(si.spawn_ray_to(p), active)
        contribution = f_x * f_y * g(vpls.flux) / dr.maximum(dist2, d_min2)
        return k + 1, L + dr.select(visible & dr.all(dr.isfinite(contribution)), contribution, 0.0)

    _, L = dr.while_loop((mi.UInt32(0), mi.Color3f(0.0)), cond, body, labels=("k", "L"))
    return L


@lru_cache(maxsize=None)
def _gather_integrator_class(variant):
    """The gather pass as a Mitsuba SamplingIntegrator (the base class differs per variant)."""

    class VPLGather(mi.SamplingIntegrator):
        """Indirect light from ``self.vpls`` at the first hit of each camera ray."""

        def __init__(self, props):
            super().__init__(props)
            self.vpls = None
            self.d_min = None

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(ray, active)
            valid = mi.Bool(active) & si.is_valid()
            return gather(scene, si, self.vpls, self.d_min, valid), valid, []

    return VPLGather


class VPLBaseline:
    """Instant radiosity with ``vpl_count`` photons plus Mitsuba's ``direct``.

    ``clamp``: d_min as a fraction of the scene diagonal (default 2 %); ``gather_spp``: samples
    per pixel of the gather pass.
    """

    def __init__(self, vpl_count=256, clamp=0.02, gather_spp=4):
        if vpl_count < 1 or clamp < 0 or gather_spp < 1:
            raise ValueError("vpl_count and gather_spp must be >= 1 and clamp >= 0")
        self.vpl_count, self.clamp, self.gather_spp = int(vpl_count), float(clamp), int(gather_spp)
        self.direct = mi.load_dict({"type": "direct"})
        self.gatherer = _gather_integrator_class(mi.variant())(mi.Properties())

    def render(self, scene, spp, seed=0):
        """Render; returns (full image, indirect image, wall seconds) as float32 (H, W, 3) numpy
        arrays. The direct pass gets ``spp`` samples and ``seed`` (so its image is Mitsuba
        ``direct``'s at that seed); the photons get VPL_SEED + ``seed``."""
        t0 = time.perf_counter()
        self.gatherer.vpls = shoot(scene, self.vpl_count, VPL_SEED + seed)
        self.gatherer.d_min = dr.opaque(mi.Float, self.clamp * scene_diagonal(scene))
        direct = mi.render(scene, integrator=self.direct, spp=spp, seed=seed)
        if self.vpl_count_made():
            indirect = mi.render(scene, integrator=self.gatherer, spp=self.gather_spp, seed=seed)
        else:           # no photon hit a non-delta surface (few photons, a small target)
            indirect = dr.zeros(mi.TensorXf, direct.shape)
        full = direct + indirect
        dr.eval(full, indirect)
        dr.sync_thread()
        seconds = time.perf_counter() - t0
        return image_io.as_rgb(full), image_io.as_rgb(indirect), seconds

    def vpl_count_made(self):
        """VPLs the last render made (photons that hit a non-delta surface)."""
        return dr.width(self.gatherer.vpls.position) if self.gatherer.vpls is not None else 0
