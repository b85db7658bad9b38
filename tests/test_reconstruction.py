"""The indirect pass applies the film's reconstruction filter (``indirect_pass.reconstruct``):
its arithmetic against Mitsuba's own image block, and the indirect image on a Gaussian film
(hdrfilm's default) against Mitsuba's path tracer."""
import drjit as dr
import numpy as np
import pytest
import mitsuba as mi

from conftest import indirect_reference, plane_and_panel, render, rough_conductor, relative_l1
from mitsuba_sgreflect import indirect_pass


def _image_block(rfilter, size, px, py, values):
    """Mitsuba's ImageBlock (`rfilter`, size (w, h)) fed samples at film positions px, py with
    `values` (n, 3), developed (value / weight)."""
    block = mi.ImageBlock(size=mi.ScalarVector2u(*size), offset=mi.ScalarPoint2i(0, 0), channel_count=4,
                          rfilter=rfilter, border=False)
    f = lambda a: mi.Float(np.asarray(a, np.float32))
    block.put(mi.Point2f(f(px), f(py)), [f(values[:, c]) for c in range(3)] + [dr.ones(mi.Float, len(px))])
    t = np.array(block.tensor(), np.float64)
    return t[..., :3] / t[..., 3:]


@pytest.mark.parametrize("name", ["gaussian", "tent", "lanczos"])
def test_reconstruct_is_mitsubas_film(name):
    """Smooth pixels hold one value each, edge pixels k x k sub-samples of their own: the film
    Mitsuba's image block develops from samples spread densely over the smooth pixels (constant
    there) and from the sub-samples."""
    rfilter = mi.load_dict({"type": name})
    rng = np.random.default_rng(3)
    h, w, k, dense = 7, 9, 4, 32
    img = rng.random((h, w, 3))
    edge = rng.random((h, w)) < 0.3
    ey, ex = np.nonzero(edge)
    g = (np.arange(k) + 0.5) / k
    oy, ox = (a.ravel() for a in np.meshgrid(g, g, indexing='ij'))
    px, py = (ex[:, None] + ox).ravel(), (ey[:, None] + oy).ravel()
    values = rng.random((len(px), 3))
    img[edge] = values.reshape(-1, k * k, 3).mean(axis=1)
    ours = indirect_pass.reconstruct(img, rfilter, edge, (values, px, py, k))

    sy, sx = np.nonzero(~edge)
    d = (np.arange(dense) + 0.5) / dense
    dy, dx = (a.ravel() for a in np.meshgrid(d, d, indexing='ij'))
    all_px = np.concatenate([(sx[:, None] + dx).ravel(), px])
    all_py = np.concatenate([(sy[:, None] + dy).ravel(), py])
    # a smooth pixel's dense samples weigh (dense / k)^2 times less each than an edge pixel's own
    all_values = np.concatenate([np.repeat(img[~edge], dense * dense, axis=0), values])
    weight = np.concatenate([np.full(len(sx) * dense * dense, (k / dense) ** 2), np.ones(len(px))])
    num = _image_block(rfilter, (w, h), all_px, all_py, all_values * weight[:, None])
    den = _image_block(rfilter, (w, h), all_px, all_py, np.repeat(weight[:, None], 3, axis=1))
    ref = num / den
    assert np.abs(ours - ref).max() < 2e-3


def test_a_box_filter_leaves_the_box_filtered_image():
    img = np.random.default_rng(1).random((5, 6, 3))
    assert np.array_equal(indirect_pass.reconstruct(img, mi.load_dict({"type": "box"})), img)


def test_the_indirect_image_on_a_gaussian_film_agrees_with_the_path_tracer():
    """hdrfilm's default filter spreads a silhouette over about two pixels in Mitsuba's film; the
    indirect pass's box-filtered image put there as it is had twice the error (rel L1 0.089
    against 0.046 reconstructed)."""
    def scene(rfilter):
        s = plane_and_panel(rough_conductor(0.2, "ggx", "Au"), res=16)
        s["sensor"]["film"]["rfilter"] = {"type": rfilter}
        return mi.load_dict(s)
    props = {"type": "sgreflect", "direct": False}
    film = scene("gaussian")
    ref = indirect_reference(film, 4096)
    ours, as_box = render(film, props, spp=1), render(scene("box"), props, spp=1)
    error, box_error = relative_l1(ours, ref), relative_l1(as_box, ref)
    print(f"rel L1 against the path tracer: {error:.4f} reconstructed, {box_error:.4f} box-filtered")
    assert error < 0.7 * box_error and error < 0.07
