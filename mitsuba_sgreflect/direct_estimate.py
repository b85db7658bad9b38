"""A noise-free estimate of the direct light at receivers, for the cut's threshold (``cut``).

Lightcuts holds a cut's error to a fraction of the pixel's total radiance, which is what the
image shows and what its relative error is measured against. The one-bounce light is a small
part of what most receivers send toward the camera (the median pixel of the glossy ring: 3 %),
so a threshold on it alone refines where the full image cannot show the difference. This
estimate is Mitsuba's emitter sampling (``Scene.sample_emitter_direction``, shadow rays
included) at a fixed GRID x GRID set of samples, the same at every receiver: a deterministic,
noise-free function of the receiver, exact for point, spot and directional lights and a
GRID^2-point quadrature over the area and environment lights, each of whose samples brings at
most the radiance it sees (so a glossy receiver's sharp lobe through one sample does not stand
for the whole light).
"""
import drjit as dr
import mitsuba as mi

#: Samples per axis of the fixed grid of emitter samples.
GRID = 2


def direct_light(scene, si, active):
    """Mean over RGB (Float) of the direct light the surfaces at `si` reflect toward si.wi (their
    own emission left out: with ``hide_emitters`` the image does not show it)."""
    ctx = mi.BSDFContext()
    bsdf = si.bsdf()
    L = mi.Color3f(0.0)
    for i in range(GRID):
        for j in range(GRID):
            sample = mi.Point2f((i + 0.5) / GRID, (j + 0.5) / GRID)
            ds, weight = scene.sample_emitter_direction(si, sample, True, active)
            f = weight * bsdf.eval(ctx, si, si.to_local(ds.d), active & (ds.pdf != 0.0))
            # a sample of an area or environment light brings at most the radiance it sees
            # (weight x pdf): the reflected light is at most the incident one, and one of GRID^2
            # samples inside a sharp lobe would otherwise stand for the whole light
            f = dr.select(ds.delta, f, dr.minimum(f, weight * ds.pdf))
            L += f * (1.0 / (GRID * GRID))
    L = dr.select(active, L, 0.0)
    return dr.select(dr.isfinite(L.x + L.y + L.z), (L.x + L.y + L.z) * (1.0 / 3.0), 0.0)
