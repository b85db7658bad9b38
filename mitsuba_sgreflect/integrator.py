"""The Mitsuba plugin ``sgreflect``: render() runs the pre-render analysis, sample() shades."""
import logging

import drjit as dr
import mitsuba as mi
import numpy as np

from . import cut, indirect_pass, one_bounce, scene_data
from .visibility import LIGHT_MODES, RECEIVER_MODES

log = logging.getLogger("sgreflect")

# name: (type, default, check, message) -- the order is the docstring's.
PROPERTIES = {
    "direct": (bool, True, None, ""),
    "indirect": (bool, True, None, ""),
    "hide_emitters": (bool, False, None, ""),
    "pieces": (int, 3, lambda v: 1 <= v <= 4, "must be 1, 2, 3 or 4"),
    "cut_error": (float, 0.01, lambda v: v >= 0, "must be >= 0"),
    "max_cut": (int, 1000, lambda v: v >= 1, "must be >= 1"),
    "tree_threshold": (int, 200, lambda v: v >= 1, "must be >= 1"),
    "cut_spacing": (int, 4, lambda v: v >= 1, "must be >= 1"),
    "light_visibility": (str, "raytrace", lambda v: v in LIGHT_MODES, f"is unknown; use one of {LIGHT_MODES}"),
    "receiver_visibility": (str, "raytrace", lambda v: v in RECEIVER_MODES,
                            f"is unknown; use one of {RECEIVER_MODES}"),
    "vsm_samples": (int, 16, lambda v: v >= 1, "must be >= 1"),
    "vsm_resolution": (int, 512, lambda v: v >= 8, "must be >= 8"),
    "vpl_count": (int, 200, lambda v: v >= 1, "must be >= 1"),
    "ism_resolution": (int, 64, lambda v: v >= 4 and v & (v - 1) == 0, "must be a power of two >= 4"),
    "effects": (str, "auto", None, ""),
    "area_samples": (int, 16, lambda v: v >= 1, "must be >= 1"),
    "edge_spp": (int, 64, lambda v: v >= 1, "must be >= 1"),
    "max_triangles": (int, 50000, lambda v: v >= 1, "must be >= 1"),
}


def read_properties(props):
    """Typed, checked integrator properties from a Mitsuba ``Properties`` (raises ValueError)."""
    out = {}
    for name, (typ, default, check, msg) in PROPERTIES.items():
        value = props.get(name, default) if name in props else default
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if typ is int and isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
            raise ValueError(f"sgreflect: property '{name}' must be a {typ.__name__}, got {value!r}")
        if check is not None and not check(value):
            raise ValueError(f"sgreflect: property '{name}' = {value!r} {msg}")
        out[name] = value
    if out["effects"] != "auto":
        scene_data.parse_effects(out["effects"])
    return out


def scene_fingerprint(scene):
    """Hash of every scene parameter; an edit through mi.traverse(...).update() changes it.

    Small parameters (colours, scalars, transforms) are hashed by value: a literal assigned in
    place of another literal can keep its JIT index. Large buffers are hashed by their JIT
    variable indices, which every assignment renews (as SceneParameters.update() itself does).
    """
    params = mi.traverse(scene)
    items = []
    for k in params.keys():
        v = params[k]
        if hasattr(v, 'matrix'):
            v = v.matrix
        if dr.is_array_v(v):
            v = tuple(np.asarray(v).ravel().tolist()) if dr.width(v) <= 64 \
                else tuple(dr.detail.collect_indices(v))
        items.append((k, v))
    return hash(tuple(items))


def _hit(si):
    """Shape id (0xFFFFFFFF: none), normal and position of the surface interactions si."""
    valid = si.is_valid()
    return (dr.select(valid, dr.reinterpret_array(mi.UInt32, si.shape), 0xFFFFFFFF),
            dr.select(valid, si.n, 0.0), dr.select(valid, si.p, 0.0))


def make_integrator_class():
    """The integrator class for the current variant (mi.SamplingIntegrator differs per variant)."""

    class SGReflectIntegrator(mi.SamplingIntegrator):
        r"""
        SG one-bounce interreflection (``sgreflect``)
        ----------------------------------------------

        Direct lighting (Mitsuba's own ``direct`` integrator) plus one bounce of indirect light
        computed analytically with Spherical Gaussians (Xu et al. 2014): every reflector triangle's
        reflected light is an SG lobe (glossy) or a constant (diffuse) per light sample, multiplied
        with the receiver's BRDF lobe and integrated in closed form over the triangle's spherical
        projection. The indirect part is noise-free: it is shaded at pixel centres, supersampled
        on edges (``edge_spp``), and added to the direct image.

        .. pluginparameters::

         * - direct
           - |bool|
           - Include direct lighting, equal to Mitsuba's ``direct``. (Default: true)
         * - indirect
           - |bool|
           - Include the SG one-bounce indirect light. (Default: true)
         * - hide_emitters
           - |bool|
           - Hide directly visible emitters, as in Mitsuba. (Default: false)
         * - pieces
           - |int|
           - Linear pieces (1-4) of the SG-over-spherical-triangle integral. (Default: 3)
         * - cut_error
           - |float|
           - A cut through the reflector tree stops refining a node once its error bound is below
             this fraction of the receiver's estimated total (its one-bounce light, plus its
             direct light where ``direct`` is on); 0 refines to every triangle (brute force:
             ``max_cut`` and ``cut_spacing`` then do not apply). (Default: 0.01)
         * - max_cut
           - |int|
           - Largest cut per receiver, in tree nodes and triangles. (Default: 1000)
         * - tree_threshold
           - |int|
           - Meshes with at least this many reflector triangles (after subdivision) get a
             reflector tree; smaller ones are evaluated triangle by triangle. (Default: 200)
         * - cut_spacing
           - |int|
           - 1: every pixel selects its own cut. k > 1: cuts are selected at every k-th pixel
             centre (the vertices of a mesh over the image, the paper's per-vertex cuts), and a
             pixel between them evaluates the merge of its grid triangle's three cuts where
             they lie on its own surface: as accurate against brute force, and 1.5-1.9x faster
             where cuts are large (a ring, 2e4 triangles). (Default: 4)
         * - light_visibility
           - |string|
           - Light -> reflector visibility, at ``vsm_samples`` points per reflector triangle:
             ``raytrace`` (a shadow ray from each), ``vsm`` (variance shadow maps from the
             lights, built only for lights that probe rays find can be blocked) or ``none``.
             (Default: raytrace)
         * - receiver_visibility
           - |string|
           - Reflector -> receiver visibility: ``raytrace`` (the fraction of 4 shadow rays,
             toward each reflector triangle's centroid and vertices, that arrive; 4 per tree node,
             toward its grandchildren's representatives, a node they disagree on is refined), ``ism`` (imperfect shadow maps of
             ``vpl_count`` virtual point lights on the reflectors, three blended per triangle or
             node; skipped where probe rays find nothing can block) or ``none``.
             (Default: raytrace)
         * - vsm_samples
           - |int|
           - Points per reflector triangle at which light visibility is tested. (Default: 16)
         * - vsm_resolution
           - |int|
           - Texels per side of each variance shadow map (a cube map face for point and area
             lights). (Default: 512)
         * - vpl_count, ism_resolution
           - |int|
           - Virtual point lights of the imperfect shadow maps, and texels per side of each of
             their two paraboloid maps (a power of two). (Defaults: 200, 64)
         * - effects
           - |string|
           - ``auto`` (the terms the scene's materials and lights call for), ``all``, ``none``, or
             a comma-separated subset of ``diffuse_diffuse``, ``diffuse_glossy``,
             ``glossy_diffuse``, ``glossy_glossy`` (reflector_receiver). (Default: auto)
         * - area_samples
           - |int|
           - Samples per area light (each with its own shadow test), merged into one SG light per
             reflector triangle. (Default: 16)
         * - edge_spp
           - |int|
           - The indirect light is shaded once at each pixel centre; a pixel on a silhouette or
             crease is the mean of this many sub-samples (a k x k grid), each taking the light of
             the pixel centres around it on its own surface. Where there is none, at most 4 x 4 of
             them are shaded and the others copy the one shaded in their cell. (Default: 64)
         * - max_triangles
           - |int|
           - Cap on the reflector triangles that subdivision adds to the lit input triangles (a
             dense mesh's own triangles do not count against it): a tenth of it for the subdivision
             toward the lights (and the first splits along shadow boundaries), half of it more
             for the subdivision toward nearby glossy surfaces, the rest for splitting and cutting
             the triangles along the sharp shadow boundaries of point, spot and directional
             lights. (Default: 50000)
        """

        def __init__(self, props):
            super().__init__(props)
            self.opts = read_properties(props)
            self.hide_emitters = self.opts["hide_emitters"]
            self.direct_integrator = mi.load_dict({"type": "direct", "hide_emitters": self.hide_emitters})
            self._scene = None
            self._fingerprint = None
            self._lens_reported = set()        # sensors whose aperture was reported (render())
            self.data = None
            self._indirect_in_sample = True    # False while render() runs the direct pass alone
            self._in_base_render = False
            # opaque, so that changing them does not compile the kernel again
            self._cut_error = dr.opaque(mi.Float, self.opts["cut_error"])
            # brute force (cut_error 0) refines to every triangle whatever max_cut says
            self._max_cut = dr.opaque(mi.Float, self.opts["max_cut"] if self.opts["cut_error"] > 0 else np.inf)

        def properties(self):
            """The properties as a dict for mi.load_dict, e.g. to build a variant of this integrator."""
            return {"type": "sgreflect", **self.opts}

        def prepare(self, scene):
            """Run the pre-render analysis if the scene is new or has changed since the last render."""
            fp = scene_fingerprint(scene)
            if scene is self._scene and fp == self._fingerprint:
                return
            settings = scene_data.Settings(light_visibility=self.opts["light_visibility"],
                                           receiver_visibility=self.opts["receiver_visibility"],
                                           vsm_resolution=self.opts["vsm_resolution"],
                                           vpl_count=self.opts["vpl_count"],
                                           ism_resolution=self.opts["ism_resolution"],
                                           area_samples=self.opts["area_samples"],
                                           visibility_samples=self.opts["vsm_samples"],
                                           max_triangles=self.opts["max_triangles"],
                                           effects=self.opts["effects"],
                                           tree_threshold=self.opts["tree_threshold"])
            self.data = scene_data.prepare(scene, settings) if self.opts["indirect"] else None
            self._scene, self._fingerprint = scene, fp

        def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
            if self._in_base_render:
                # Re-entered: nanobind's trampoline sends the first call of the C++ base method
                # back to this override; from here it reaches the C++ pipeline.
                return mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, develop, evaluate)
            if isinstance(sensor, int):
                sensor = scene.sensors()[sensor]
            self.prepare(scene)
            # Direct light: Mitsuba's pipeline (calling the C++ base from this very frame).
            # Indirect light: indirect_pass (pixel centres, supersampled edges). Without
            # `develop` (no image to add to), both go through sample() per Monte Carlo sample.
            single = not develop or not self.opts["indirect"]
            self._indirect_in_sample = single
            img = None
            if single or self.opts["direct"]:
                try:
                    self._in_base_render = True
                    img = mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, develop, evaluate)
                finally:
                    self._in_base_render = False
                    self._indirect_in_sample = True
            if single:
                return img
            if sensor.needs_aperture_sample() and sensor not in self._lens_reported:
                self._lens_reported.add(sensor)
                log.warning("sgreflect: sensor '%s' (%s) has an aperture; the one-bounce light is rendered "
                            "through its centre, without the depth of field of the direct light",
                            sensor.id(), sensor.class_name())
            texture_fn = (lambda ray: self._texture(scene, ray)) if self.data.textured_receivers else None
            ind = indirect_pass.render(
                lambda ray, cuts, texture: self._shade_indirect(scene, ray, cuts=cuts, texture=texture)[0],
                lambda ray: self._surface(scene, ray), sensor, self.opts["edge_spp"], self._shared_cut_pass(),
                texture_fn, None if img is None else np.asarray(img, np.float64)[..., :3])
            if img is None:
                return mi.TensorXf(ind)
            channels = img.shape[2]
            full = np.zeros(ind.shape[:2] + (channels,), np.float32)
            full[..., :3] = ind                 # film channels beyond RGB (alpha, ...) get nothing
            return img + mi.TensorXf(full)

        def _shared_cut_pass(self):
            """The pixel pass with cuts every ``cut_spacing`` pixels, or None (a cut per pixel;
            brute force, cut_error 0, has nothing to share)."""
            if self.opts["cut_spacing"] == 1 or not self.data.n_roots or self.opts["cut_error"] == 0:
                return None
            cap = cut.record_capacity(self.opts["max_cut"], self.data.n_roots)
            return indirect_pass.SharedCutPass(self.opts["cut_spacing"], cap, self.data.leaf_first)

        @staticmethod
        def _surface(scene, ray):
            """Shape id (0xFFFFFFFF: none), normal and position of each ray's first hit."""
            return _hit(scene.ray_intersect(ray))

        def _texture(self, scene, ray):
            """Shape id, normal and position of each ray's first hit (as ``_surface``), and the
            factors (Color3f, Color3f) on its colours where its reflectance is a texture
            (``one_bounce.receiver_texture``)."""
            si = scene.ray_intersect(ray)
            return (*_hit(si), *one_bounce.receiver_texture(si, self.data.buffers, si.is_valid()))

        def _shade_indirect(self, scene, ray, active=True, cuts=None, texture=None):
            """Indirect radiance, shape id, normal, validity of the first hit of each ray, and the
            number of reflector elements (tree nodes and triangles) its cut evaluated. cuts: see
            ``one_bounce.indirect``; texture: see ``one_bounce.receiver``."""
            si = scene.ray_intersect(ray, active)
            valid = mi.Bool(active) & si.is_valid()
            rec, on = one_bounce.receiver(si, self.data.buffers, valid, self.data.textured_receivers, texture)
            L, size = one_bounce.indirect(scene, si, self.data, rec, on, self.opts["pieces"],
                                          self.data.receiver_visibility, self._cut_error, self._max_cut, cuts,
                                          with_direct=self.opts["direct"])
            shape = dr.select(valid, dr.reinterpret_array(mi.UInt32, si.shape), 0xFFFFFFFF)
            return L, shape, dr.select(valid, si.n, 0.0), valid, size

        def cut_size_image(self, scene, sensor=0):
            """(h, w) numpy array: elements evaluated per receiver at each pixel centre (0: no receiver)."""
            if isinstance(sensor, int):
                sensor = scene.sensors()[sensor]
            self.prepare(scene)
            return indirect_pass.pixel_centres(lambda ray: self._shade_indirect(scene, ray)[4], sensor)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            L = mi.Spectrum(0.0)
            valid = mi.Bool(active)
            if self.opts["direct"]:
                L, valid, _ = self.direct_integrator.sample(scene, sampler, ray, medium, active)
            if self.opts["indirect"] and self._indirect_in_sample:
                Li, _, _, hit, _ = self._shade_indirect(scene, ray, active)
                L += dr.select(dr.isfinite(Li), Li, 0.0)     # in Mitsuba's sample loop: zeroed unreported
                if not self.opts["direct"]:
                    valid = hit
            return L, valid, []

        def aov_names(self):
            return []

        def to_string(self):
            opts = ", ".join(f"{k}={v!r}" for k, v in self.opts.items())
            return f"SGReflectIntegrator[{opts}]"

    return SGReflectIntegrator
