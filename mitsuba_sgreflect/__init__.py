"""mitsuba-sgreflect: Mitsuba 3 integrator ``sgreflect``.

Direct lighting (Mitsuba's own) plus one bounce of indirect light computed analytically with
Spherical Gaussians (Xu et al. 2014). Importing the package registers ``sgreflect`` for the
current Mitsuba variant, and again whenever the variant changes.
"""
import logging

import mitsuba as mi

__version__ = "0.1.0"
SUPPORTED_MITSUBA = (">=3.9.1", "<3.10")
JIT_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb")


def _choose_variant():
    """Pick the best JIT variant when none is set yet, and say so."""
    for v in JIT_VARIANTS:
        if v in mi.variants():
            try:
                mi.set_variant(v)
            except Exception:  # e.g. no CUDA driver on this machine
                continue
            print(f"[sgreflect] no Mitsuba variant was set; using '{v}'")
            return
    raise ImportError("mitsuba_sgreflect needs a JIT variant (cuda_ad_rgb or llvm_ad_rgb); "
                      f"this Mitsuba build offers {mi.variants()}")


def register(variant=None):
    """Register ``sgreflect`` for the current variant (called on import and on variant change)."""
    variant = variant or mi.variant()
    if variant is None:
        return
    if not (variant.startswith("llvm_") or variant.startswith("cuda_")):
        # A Python integrator runs once per sample in scalar variants: refuse rather than crawl.
        mi.register_integrator("sgreflect", _refusal(
            f"the scalar variant '{variant}': a Python integrator is called once per sample there"))
        return
    if not variant.endswith("_rgb"):
        # The SG model carries RGB colours (materials, lights, lobes): no spectra, no mono, no
        # polarisation.
        mi.register_integrator("sgreflect", _refusal(
            f"the variant '{variant}': its one-bounce model works in RGB colours only"))
        return
    from .integrator import make_integrator_class
    cls = make_integrator_class()
    mi.register_integrator("sgreflect", lambda props: cls(props))


def _refusal(why):
    def factory(props):
        raise RuntimeError(f"sgreflect does not run in {why}. Use llvm_ad_rgb or cuda_ad_rgb.")
    return factory


_log = logging.getLogger("sgreflect")
if not _log.handlers:      # the pre-render decisions are meant to be read: show INFO by default
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("%(message)s"))
    _log.addHandler(_handler)
    _log.setLevel(logging.INFO)
    _log.propagate = False

if mi.variant() is None:
    _choose_variant()
register()
mi.detail.add_variant_callback(lambda old, new: register(new))
