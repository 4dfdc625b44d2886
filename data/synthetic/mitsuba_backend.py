"""Mitsuba 3 as a ray-intersection engine: variant selection and batched ray queries on a triangle mesh.

The path tracer of :mod:`btfbench.data.synthetic.pathtrace` shades in numpy and asks Mitsuba (Embree) only
for ray intersections, so every variant that intersects rays serves it:

* ``llvm_ad_rgb`` (vectorised: one call intersects millions of rays on every core) when drjit's LLVM backend
  works.  It needs a recent LLVM: ``DRJIT_LIBLLVM_PATH`` when it is set, else the first
  ``libLLVM-19``/``libLLVM.so.19*`` found in the usual library folders (Debian's ``libllvm19``), which is then
  exported as ``DRJIT_LIBLLVM_PATH`` before drjit starts.  Whether the backend works is probed once, in a child
  process (a broken LLVM can abort the process that loads it), with a kernel that intersects rays.
* ``scalar_rgb`` otherwise: one Python call per ray, fine for the small tiles of the tests, far too slow for a
  full material.

``BTFBENCH_MITSUBA_VARIANT=scalar_rgb`` (or ``llvm_ad_rgb``) forces a variant.  Without the ``mitsuba`` package
(the optional extra ``btfbench[mitsuba]``) :func:`select_variant` raises :class:`MitsubaUnavailable` with the
reason; nothing else in btfbench imports it.
"""

from __future__ import annotations

import glob
import os
import subprocess
import sys
import threading

import numpy as np

__all__ = ["MitsubaUnavailable", "select_variant", "mitsuba_reason", "llvm_library", "MeshIntersector",
           "VARIANTS"]

# mitsuba and drjit (the optional extra btfbench[mitsuba]) are imported inside the functions that need them:
# without the extra everything else, and the reason it is missing, still works.

#: Variants the tracer can use, fastest first.
VARIANTS = ("llvm_ad_rgb", "scalar_rgb")

#: Where Debian/Ubuntu (and the LLVM apt repository) put a shared LLVM 19.
_LLVM_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19*",
               "/usr/lib/aarch64-linux-gnu/libLLVM-19.so", "/usr/lib/aarch64-linux-gnu/libLLVM.so.19*",
               "/usr/lib/llvm-19/lib/libLLVM*.so*", "/usr/lib64/libLLVM-19.so", "/usr/lib64/libLLVM.so.19*")

_PROBE = r"""
import mitsuba as mi, drjit as dr
mi.set_variant("llvm_ad_rgb")
m = mi.Mesh("probe", vertex_count=3, face_count=1)
p = mi.traverse(m)
p["vertex_positions"] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
p["faces"] = [0, 1, 2]
p.update()
scene = mi.load_dict({"type": "scene", "m": m})
x = dr.arange(mi.Float, 64) / 64.0
ray = mi.Ray3f(mi.Point3f(x * 0.5, 0.25, 1.0), mi.Vector3f(0.0, 0.0, -1.0))
hits = scene.ray_intersect_preliminary(ray)
import numpy as np
assert abs(np.array(hits.t).sum() - 64.0) < 1e-3
assert np.array(scene.ray_test(ray)).all()
print("ok")
"""

_lock = threading.Lock()
_chosen: dict[str, str] = {}


class MitsubaUnavailable(ValueError):
    """Mitsuba 3 is not installed (or not importable): the path-traced materials need ``btfbench[mitsuba]``.  A
    ``ValueError``, so the command line reports it as a usage error (one line, exit code 2)."""


def mitsuba_reason() -> str | None:
    """None when ``import mitsuba`` works, else one line saying why not (what the Mitsuba tests skip with)."""
    try:
        import mitsuba  # noqa: F401
    except Exception as exc:  # ImportError, or a broken binary wheel
        return (f"mitsuba is not importable ({type(exc).__name__}: {exc}); "
                "install the extra: pip install -e \".[mitsuba]\"")
    return None


def llvm_library() -> str | None:
    """The LLVM shared library drjit should load: ``DRJIT_LIBLLVM_PATH`` if it names a file, else the first
    LLVM 19 library found in the usual folders, else None."""
    given = os.environ.get("DRJIT_LIBLLVM_PATH")
    if given and os.path.isfile(given):
        return given
    for pattern in _LLVM_GLOBS:
        found = sorted(glob.glob(pattern))
        if found:
            return found[0]
    return None


def _llvm_works(library: str) -> bool:
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=library)
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and out.stdout.strip().endswith("ok")


def select_variant() -> str:
    """Set and return the fastest Mitsuba variant that works here (see the module docstring); the choice is
    made once per process.  Raises :class:`MitsubaUnavailable` without Mitsuba, ``ValueError`` for a forced
    variant that is not one of :data:`VARIANTS`."""
    with _lock:
        if "variant" in _chosen:
            return _chosen["variant"]
        reason = mitsuba_reason()
        if reason is not None:
            raise MitsubaUnavailable(reason)
        forced = os.environ.get("BTFBENCH_MITSUBA_VARIANT")
        if forced and forced not in VARIANTS:
            raise ValueError(f"BTFBENCH_MITSUBA_VARIANT={forced!r}: not one of {', '.join(VARIANTS)}")
        variant = "scalar_rgb"
        library = llvm_library()
        if forced != "scalar_rgb" and library is not None and _llvm_works(library):
            os.environ["DRJIT_LIBLLVM_PATH"] = library  # before drjit starts its LLVM backend
            variant = "llvm_ad_rgb"
        elif forced == "llvm_ad_rgb":
            raise MitsubaUnavailable("BTFBENCH_MITSUBA_VARIANT=llvm_ad_rgb but drjit's LLVM backend does not work "
                                     f"here (LLVM library: {library or 'none found'}; install libllvm19)")
        import mitsuba as mi

        mi.set_variant(variant)
        _chosen["variant"] = variant
        _chosen["llvm"] = library if variant == "llvm_ad_rgb" else ""
        return variant


def variant_record() -> dict:
    """``{"variant", "llvm", "mitsuba", "drjit"}`` of the selected variant (for provenance)."""
    import drjit
    import mitsuba

    variant = select_variant()
    return {"variant": variant, "llvm": _chosen.get("llvm", ""), "mitsuba": mitsuba.__version__,
            "drjit": drjit.__version__}


class MeshIntersector:
    """One triangle mesh as a Mitsuba scene, queried with numpy batches of rays.

    ``vertices`` ``[V, 3]`` and ``faces`` ``[F, 3]`` (any frame; the tracer uses tangent space, z = normal, in
    texel units).  :meth:`intersect` returns the first hit of each ray, :meth:`occluded` whether anything
    blocks each ray.  Calls are serialised (one lock): drjit is driven from one thread at a time.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.variant = select_variant()
        import mitsuba as mi

        self._mi = mi
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.uint32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"need vertices [V, 3] and faces [F, 3], got {v.shape} and {f.shape}")
        mesh = mi.Mesh("btfbench", vertex_count=len(v), face_count=len(f), has_vertex_normals=False,
                       has_vertex_texcoords=False)
        params = mi.traverse(mesh)
        params["vertex_positions"] = v.ravel()
        params["faces"] = f.ravel()
        params.update()
        self.scene = mi.load_dict({"type": "scene", "mesh": mesh})
        self.vectorised = not self.variant.startswith("scalar")
        self._lock = threading.Lock()

    def _rays(self, origins: np.ndarray, directions: np.ndarray):
        mi = self._mi
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        return mi.Ray3f(mi.Point3f(mi.Float(o[:, 0]), mi.Float(o[:, 1]), mi.Float(o[:, 2])),
                        mi.Vector3f(mi.Float(d[:, 0]), mi.Float(d[:, 1]), mi.Float(d[:, 2])))

    def intersect(self, origins: np.ndarray, directions: np.ndarray):
        """First hits of rays ``origins``/``directions`` ``[P, 3]``: ``(t [P], face [P] int64 (-1: miss),
        b1 [P], b2 [P])``; the hit point is ``b0 v0 + b1 v1 + b2 v2`` of the face's vertices (``b0 = 1 - b1 - b2``)."""
        n = len(origins)
        if n == 0:
            return np.zeros(0), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        with self._lock:
            if self.vectorised:
                import drjit as dr

                hits = self.scene.ray_intersect_preliminary(self._rays(origins, directions))
                valid = hits.is_valid()
                dr.eval(hits.t, valid, hits.prim_index, hits.prim_uv)  # one kernel, not one per field read
                t = np.array(hits.t, dtype=np.float64)
                face = np.where(np.array(valid, dtype=bool), np.array(hits.prim_index, dtype=np.int64), -1)
                b1 = np.array(hits.prim_uv.x, dtype=np.float64)
                b2 = np.array(hits.prim_uv.y, dtype=np.float64)
            else:
                mi = self._mi
                t, face, b1, b2 = np.full(n, np.inf), np.full(n, -1, np.int64), np.zeros(n), np.zeros(n)
                for i in range(n):
                    h = self.scene.ray_intersect_preliminary(mi.Ray3f(origins[i].tolist(), directions[i].tolist()))
                    if h.is_valid():
                        t[i], face[i], b1[i], b2[i] = h.t, h.prim_index, h.prim_uv[0], h.prim_uv[1]
        t = np.where(face >= 0, t, np.inf)
        return t, face, np.where(face >= 0, b1, 0.0), np.where(face >= 0, b2, 0.0)

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """``[P]`` bool: whether the ray from each origin along its direction (``[P, 3]`` each, unbounded) hits
        the mesh."""
        n = len(origins)
        if n == 0:
            return np.zeros(0, dtype=bool)
        with self._lock:
            if self.vectorised:
                return np.array(self.scene.ray_test(self._rays(origins, directions)), dtype=bool)
            mi = self._mi
            return np.fromiter((bool(self.scene.ray_test(mi.Ray3f(o.tolist(), d.tolist())))
                                for o, d in zip(origins, directions)), dtype=bool, count=n)
