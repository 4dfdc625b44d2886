"""A fit's measured light set as a :class:`btfbench.data.directions.Sampling`, and the 4-nearest light weights
over it (Meseth et al. 2003, section 5.4), in numpy.

What the renderers (:mod:`btfbench.gpu`: light cube maps, texture packing), the evaluation protocol (view
interpolation) and the light-interpolating models (``raw``, ``pca``) share: directions are unit vectors
``[..., 3]`` in the tangent frame (z = normal), pointing away from the surface.
"""

from __future__ import annotations

import functools

import numpy as np

from btfbench.data.directions import SAMPLINGS, Sampling, from_vectors, nearest4
from btfbench.data.fit import Fit

__all__ = ["SNAP_DEGREES", "light_sampling_of", "light_weights_host"]

#: A query light within this angle (degrees) of a measured light takes that sample alone, so evaluating at
#: the measured directions reproduces the stored values exactly despite float32 round-off in the angles.
SNAP_DEGREES = 1e-3


@functools.lru_cache(maxsize=32)
def _sampling_from_bytes(raw: bytes, count: int) -> Sampling:
    dirs = np.frombuffer(raw, dtype=np.float32).reshape(count, 3).astype(np.float64)
    for factory in SAMPLINGS.values():
        s = factory()
        if len(s) == count and np.allclose(s.vectors, dirs, atol=1e-5):
            return s
    return from_vectors(dirs, name="measured")


def light_sampling_of(source) -> Sampling:
    """The :class:`Sampling` the light dimension of parameters refers to.

    ``source``: a measured light set ``[L, 3]`` (a named ring sampling when it is one), or a
    :class:`btfbench.data.fit.Fit`: its ``params["light_dirs"]`` ``[V, L, 3]`` (pca, raw) when present and
    different from ``fit.light_sampling`` (a fit with held-out lights keeps only the fitted ones; field 0's set,
    the same in every field), else ``fit.light_sampling``.
    """
    if isinstance(source, Fit):
        dirs = source.params.get("light_dirs")
        s = source.light_sampling
        if dirs is None:
            return s
        d = np.asarray(dirs, np.float64).reshape(-1, np.shape(dirs)[-2], 3)[0]
        if len(s) == len(d) and np.allclose(s.vectors, d, atol=1e-5):
            return s
        source = d
    d = np.ascontiguousarray(np.asarray(source, dtype=np.float32).reshape(-1, 3))
    return _sampling_from_bytes(d.tobytes(), d.shape[0])


def light_weights_host(sampling: Sampling, lights) -> tuple[np.ndarray, np.ndarray]:
    """numpy: ``nearest4`` ids ``[..., 4]`` (int32) and weights ``[..., 4]`` (float32), snapped at measured lights."""
    lights = np.asarray(lights, dtype=np.float64)
    ids, w = nearest4(sampling, lights)
    flat = lights.reshape(-1, 3)
    norm = np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)
    cos = (flat / norm) @ sampling.vectors.T
    best = np.argmax(cos, axis=1)
    snap = cos[np.arange(len(best)), best] >= np.cos(np.deg2rad(SNAP_DEGREES))
    ids = ids.reshape(-1, 4)
    w = w.reshape(-1, 4)
    ids = np.where(snap[:, None], best[:, None], ids)
    w = np.where(snap[:, None], np.array([1.0, 0.0, 0.0, 0.0]), w)
    shape = lights.shape[:-1] + (4,)
    return ids.reshape(shape).astype(np.int32), w.reshape(shape).astype(np.float32)
