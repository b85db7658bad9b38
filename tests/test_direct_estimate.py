"""The cut threshold's direct-light estimate (``direct_estimate``) against Mitsuba's ``direct``
integrator, evaluated on the same pixel-centre rays."""
import drjit as dr
import numpy as np
import pytest
import mitsuba as mi

from conftest import plane_and_panel, rough_conductor
from test_integrator import LIGHTS
from mitsuba_sgreflect import direct_estimate, indirect_pass


def _glossy_scene(light, floor_alpha=0.4):
    """A glossy panel over a glossy floor, so the BSDF's angular dependence counts."""
    return mi.load_dict(plane_and_panel(rough_conductor(0.3, "ggx", "Au"), light=LIGHTS[light], res=24,
                                        floor=rough_conductor(floor_alpha, "beckmann", "Cu")))


def _estimate(scene):
    def value(ray):
        si = scene.ray_intersect(ray)
        return direct_estimate.direct_light(scene, si, si.is_valid())
    return indirect_pass.pixel_centres(value, scene.sensors()[0])


def _mitsuba_direct(scene, emitter_samples, passes):
    """Mitsuba's direct light (emitter sampling only; mean over RGB) on the pixel-centre rays."""
    integ = mi.load_dict({"type": "direct", "emitter_samples": emitter_samples, "bsdf_samples": 0})
    sampler = mi.load_dict({"type": "independent"})
    total = 0.0
    for k in range(passes):
        def value(ray, seed=k):
            sampler.seed(seed, dr.width(ray.o))
            L, _, _ = integ.sample(scene, sampler, ray)
            return (L.x + L.y + L.z) / 3.0
        total = total + indirect_pass.pixel_centres(value, scene.sensors()[0])
    return total / passes


@pytest.mark.parametrize("light", ["point", "spot", "directional"])
def test_the_estimate_is_exact_for_delta_lights(light):
    scene = _glossy_scene(light)
    ours, ref = _estimate(scene), _mitsuba_direct(scene, 1, 1)
    assert np.all(np.isfinite(ours)) and ref.max() > 0
    assert np.abs(ours - ref).max() <= 1e-4 * ref.max()


@pytest.mark.parametrize("light, floor_alpha", [("area", 0.4), ("area", 0.02), ("envmap", 0.4)])
def test_the_estimate_of_area_and_environment_lights_is_close_or_low(light, floor_alpha):
    """Four fixed samples: a midpoint rule over the small rectangle light, four importance samples
    of the constant environment (which the panel and floor cut). Where they are off (a floor
    sharp enough to show the light's mirror image, the environment), the estimate must err low:
    too high, it would let the cut be coarser than cut_error allows."""
    scene = _glossy_scene(light, floor_alpha)
    ours, ref = _estimate(scene), _mitsuba_direct(scene, 64, 16)
    lit = ref > 0.01 * ref.max()
    ratio = ours[lit] / ref[lit]
    l1 = np.abs(ours - ref)[lit].sum() / ref[lit].sum()
    print(f"{light}, floor alpha {floor_alpha}: rel L1 of the estimate {l1:.3f}, "
          f"quantiles 10/50/90/99 of estimate / reference {np.quantile(ratio, [0.1, 0.5, 0.9, 0.99]).round(2)}")
    assert np.all(np.isfinite(ours)) and np.all(ours >= 0)
    assert np.quantile(ratio, 0.99) < 1.25
    if light == "area" and floor_alpha > 0.1:
        assert l1 < 0.05
    else:
        assert np.median(ratio) > 0.2
