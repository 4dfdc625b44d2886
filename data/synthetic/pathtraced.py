"""Path-traced yarn materials (``yarn_twill``, ``yarn_plain``, ``yarn_knit``): scene set-up, provenance and the cache.

The geometry is :mod:`btfbench.data.synthetic.yarns`, the light transport :mod:`btfbench.data.synthetic.pathtrace`
(multiple bounces, translucent yarn shells, a Kajiya-Kay fibre highlight), the ray queries Mitsuba 3
(:mod:`btfbench.data.synthetic.mitsuba_backend`; the optional extra ``btfbench[mitsuba]``).  The radiometric
convention is the heightfield generator's (a Lambertian plane of albedo ``rho`` gives ``X rho cos(theta_l)``,
``X`` = 1.4).

Provenance: ``meta["pathtrace"]`` records the scene (material, geometry hash, triangle count), the Mitsuba
variant and versions, the path settings (``spp``, depths, exposure, jitter) and the seed.  A clean rendering is
cached by that provenance (plus the samplings and a hash of the renderer's sources) under
``$BTFBENCH_PATHTRACED_CACHE`` (default ``~/.cache/btfbench/pathtraced``; ``off`` disables it), so the same
request is rendered once.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from btfbench.data.synthetic.mitsuba_backend import MeshIntersector, variant_record
from btfbench.data.synthetic.pathtrace import PathSettings, PathTracer
from btfbench.data.synthetic.yarns import yarn_geometry

__all__ = ["PATH_TRACED_MATERIALS", "YARN_OF", "DEFAULT_SPP", "path_settings", "prepare_pathtraced", "cache_path",
           "renderer_hash", "geometry_hash"]

#: Material name -> yarn geometry (:data:`btfbench.data.synthetic.yarns.YARN_MATERIALS`).
YARN_OF = {"yarn_twill": "twill", "yarn_plain": "plain", "yarn_knit": "knit"}

#: The path-traced materials, in the order :data:`btfbench.data.synthetic.MATERIALS` lists them.
PATH_TRACED_MATERIALS = tuple(YARN_OF)

#: Camera paths per texel when none are asked for.
DEFAULT_SPP = 64

_SOURCES = ("pathtrace.py", "yarns.py", "mitsuba_backend.py", "pathtraced.py")


def path_settings(spp: int | None = None, settings=None):
    """The :class:`~btfbench.data.synthetic.pathtrace.PathSettings` of a request: ``settings`` (a PathSettings)
    with ``spp`` replaced when given, else the defaults with ``spp`` (default :data:`DEFAULT_SPP`)."""
    if settings is not None and not isinstance(settings, PathSettings):
        raise ValueError(f"path-traced materials take PathSettings, got {type(settings).__name__}")
    base = settings if settings is not None else PathSettings(spp=DEFAULT_SPP)
    return replace(base, spp=int(spp)) if spp is not None else base


def renderer_hash() -> str:
    """SHA-256 (16 hex digits) of the sources that determine a path-traced rendering."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in _SOURCES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    return h.hexdigest()[:16]


def geometry_hash(geo) -> str:
    """SHA-256 (16 hex digits) of a :class:`~btfbench.data.synthetic.pathtrace.TileGeometry`'s vertices and faces
    (recorded as ``meta["pathtrace"]["scene"]["geometry_hash"]``)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(geo.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(geo.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def prepare_pathtraced(material: str, texels: int, views: np.ndarray, lights: np.ndarray, seed: int, settings):
    """``(render_view, meta)`` of a path-traced material: ``render_view(i)`` -> ``RF_v`` ``[L, N, N, 3]``
    float32 of view ``views[i]``; ``meta["pathtrace"]`` the provenance.  Raises
    :class:`~btfbench.data.synthetic.mitsuba_backend.MitsubaUnavailable` without Mitsuba."""
    geo = yarn_geometry(YARN_OF[material], texels)
    record = variant_record()
    intersector = MeshIntersector(*geo.replicated())
    tracer = PathTracer(geo, lights, settings, intersector, seed=seed)
    lock = threading.Lock()  # drjit is driven from one thread at a time; the tracer uses every core itself

    def render(i):
        with lock:
            return tracer.render_view(views[i], i)

    meta = {"pathtrace": {
        "scene": {"material": material, "geometry": f"btfbench.data.synthetic.yarns:{YARN_OF[material]}",
                  "geometry_hash": geometry_hash(geo), "triangles": int(len(geo.faces)),
                  "replicas": int(geo.replicas)},
        **record,
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
        "spp": int(settings.spp), "seed": int(seed), "renderer": renderer_hash()}}
    return render, meta


def cache_path(material: str, texels: int, light_sampling, view_sampling, seed: int, settings) -> Path | None:
    """Where the clean rendering of this request is cached (None when the cache is off).  The key: material,
    texels, both samplings' directions, seed, path settings, Mitsuba variant and versions, renderer hash."""
    root = os.environ.get("BTFBENCH_PATHTRACED_CACHE", "")
    if root.lower() == "off":
        return None
    base = Path(root) if root else Path.home() / ".cache" / "btfbench" / "pathtraced"
    key = {"material": material, "texels": int(texels), "seed": int(seed),
           "lights": hashlib.sha256(np.ascontiguousarray(light_sampling.vectors).tobytes()).hexdigest(),
           "views": hashlib.sha256(np.ascontiguousarray(view_sampling.vectors).tobytes()).hexdigest(),
           "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
           "variant": variant_record(), "renderer": renderer_hash()}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:20]
    return base / f"{material}-{int(texels)}-{digest}.btfn"
