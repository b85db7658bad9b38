"""What visibility a scene needs, decided once per scene with a few probe rays (pre-render).

The approximate modes cost a build (shadow maps, VPLs) and, for ``ism``, work in the kernel; a
light that nothing blocks on its way to the reflectors needs no shadow map, and a scene in which
nothing comes between reflectors and receivers needs no imperfect shadow maps. Each decision is
logged with its evidence. A probe can miss an occluder smaller than the probes' spacing; the
exact ``raytrace`` mode is never skipped for that reason.
"""
import logging

import numpy as np

from . import raytrace

log = logging.getLogger("sgreflect")

#: Probe rays per light (from the reflectors' light-visibility points to the light samples).
LIGHT_PROBES = 1024
#: Probe rays from surface points of the whole scene to points on the reflectors.
RECEIVER_PROBES = 2048


def _spread(n, count):
    """Up to `count` indices spread evenly over range(n)."""
    return np.unique(np.linspace(0, n - 1, min(n, count)).astype(np.int64))


def light_can_be_blocked(scene, index, emitter, starts, normals, ends):
    """True if any of LIGHT_PROBES of the shadow rays (arrays (..., 3), as the ``raytrace`` mode
    would trace them) from the reflectors toward light `index` is blocked."""
    starts, normals, ends = (a.reshape(-1, 3) for a in (starts, normals, ends))
    pick = _spread(len(starts), LIGHT_PROBES)
    blocked = int((~raytrace.unblocked(scene, starts[pick], normals[pick], ends[pick])).sum())
    log.info("sgreflect: light %d (%s): %d of %d probe rays from the reflectors blocked: %s", index,
             emitter.class_name(), blocked, len(pick),
             "variance shadow map built" if blocked else "no shadow map needed (visibility 1)")
    return blocked > 0


def receivers_can_be_blocked(scene, receivers, receiver_normals, reflectors, reflector_normals, bulge):
    """True if any segment between the receiver points (M, 3; normals (M, 3), e.g. sampled over
    every surface) and the reflector points (R, 3; facet normals (R, 3), bulge (R,)) is blocked.
    RECEIVER_PROBES pairs are tested, each receiver against reflector points spread over the list;
    pairs that lie in the receiver's tangent plane (a floor seeing itself) are left out."""
    M, R = len(receivers), len(reflectors)
    k = np.arange(RECEIVER_PROBES)
    i, j = k % M, (k * 7919 + k // M) % R
    x, y = receivers[i], reflectors[j]
    d = y - x
    dist = np.linalg.norm(d, axis=1)
    keep = np.abs(np.einsum('ij,ij->i', d, receiver_normals[i])) > 1e-3 * np.maximum(dist, 1e-30)
    side = np.sign(np.einsum('ij,ij->i', x - y, reflector_normals[j]))[:, None]
    y = y + reflector_normals[j] * side * bulge[j][:, None]
    free = raytrace.unblocked(scene, x[keep], receiver_normals[i][keep], y[keep])
    blocked = int((~free).sum())
    log.info("sgreflect: reflector -> receiver: %d of %d probe rays between surface points and "
             "reflector points blocked: %s", blocked, len(free),
             "imperfect shadow maps built" if blocked else "no imperfect shadow maps needed (visibility 1)")
    return blocked > 0
