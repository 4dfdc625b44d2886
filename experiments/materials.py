"""The materials of a run: generated once into the run's cache (synthetic) or opened by path, and opened again
by the other processes of a run on a Dask cluster (:mod:`btfbench.experiments.cluster`).

A synthetic material is written once to ``<out>/cache/data`` in the native format (keyed by its spec and the
code version) and memory-mapped from there; a material given by path is opened with
:func:`btfbench.data.io.open_btf` and its content hash recomputed, since every cache is keyed on it.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from btfbench.data.io import load_native, open_btf, save_native
from btfbench.data.io.native import verify_content
from btfbench.experiments.config import MaterialSpec
from btfbench.experiments.context import RunContext
from btfbench.experiments.store import stable_hash

# btfbench.data.synthetic (scipy) is imported inside the function that needs it: opening a material from a path loads
# no scipy.

__all__ = ["load_material", "open_material", "synthetic_path"]


def synthetic_path(ctx: RunContext, spec: MaterialSpec) -> Path:
    """Where the synthetic material ``spec`` is cached: ``<out>/cache/data/NAME[-measured]-TEXELS-HASH.btfn``."""
    key = dict(spec.key(), code_version=ctx.store.version)
    kind = "-measured" if spec.measured_settings() is not None else ""
    return ctx.store.cache / "data" / f"{spec.synthetic}{kind}-{spec.texels}-{stable_hash(key)}.btfn"


def load_material(ctx: RunContext, spec: MaterialSpec):
    """Generate (synthetic, once) or open (path) ``spec``, verify its content hash and record the step."""
    if spec.path is not None:
        t0 = time.perf_counter()
        btf = open_btf(spec.path)
        # The fit cache is keyed on content_hash: recompute it (a native store's is checked against its sidecar)
        # so that changed data never gets a cached result.
        verify_content(btf, finite=True)  # NaN/Inf refused in the same pass as the hash
        ctx.store.records.append({"kind": "load", "material": spec.name, "path": spec.path,
                                  "data_hash": btf.content_hash, "seconds": time.perf_counter() - t0,
                                  "cached": False, "error": None})
        return btf
    # lazy: only synthetic materials need it (scipy.ndimage)
    from btfbench.data.synthetic import MAX_IN_MEMORY_TEXELS, generate, generate_to

    measured = spec.measured_settings()  # None: the clean rendering; else a measured-like capture of it
    path = synthetic_path(ctx, spec)
    cached = path.exists()
    t0 = time.perf_counter()
    clean = None
    if not cached and spec.texels > MAX_IN_MEMORY_TEXELS:
        # The paper's 256^2 x 81 x 81 (4.8 GiB of float32): rendered straight into the cache, one view at a
        # time (atomic: an interrupted run leaves no half-written store), then memory-mapped below.  The same
        # values as generate(); a measured-like material is rendered again rather than captured from the
        # cached clean one.
        generate_to(path, spec.synthetic, texels=spec.texels, sampling=spec.sampling, seed=spec.seed,
                    progress=True, measured=measured)
    elif not cached:
        clean = _clean_counterpart(ctx, spec) if measured is not None else None
        btf = generate(spec.synthetic, texels=spec.texels, sampling=spec.sampling, seed=spec.seed,
                       progress=True, measured=measured, clean=clean)
        btf.name = spec.name
        save_native(btf, path)
    btf = load_native(path, verify=True)
    btf.name = spec.name
    seconds = time.perf_counter() - t0
    ctx.store.records.append({"kind": "generate", "material": spec.name, "synthetic": spec.synthetic,
                              "texels": spec.texels, "data_hash": btf.content_hash, "seconds": seconds,
                              "cached": cached, "error": None,
                              "measured": None if measured is None else btf.meta.get("measured")})
    line = loaded_line(spec, btf, cached, seconds)
    print(line + (" from the cached clean rendering" if clean is not None else ""), file=sys.stderr, flush=True)
    return btf


def _clean_counterpart(ctx: RunContext, spec: MaterialSpec):
    """The clean rendering of the measured-like material ``spec`` when this run's cache holds it (e.g. the clean
    material of the same name, texels, seed and sampling was loaded first), verified; else None.  A measured-like
    capture of it is the capture of a new rendering, value for value (``btfbench.data.synthetic.scene_of``), and
    skips the rendering, the larger part of generating a measured-like material."""
    path = synthetic_path(ctx, dataclasses.replace(spec, measured=None))
    if not path.exists():
        return None
    return load_native(path, verify=True)


def loaded_line(spec: MaterialSpec, btf, cached: bool, seconds: float) -> str:
    """The runner's one-line progress message for a synthetic material."""
    return (f"[data] {spec.name}: {btf.n_views}x{btf.n_lights} x {btf.height}x{btf.width} "
            f"({'cached' if cached else f'generated in {seconds:.1f} s'})")


def open_material(ctx: RunContext, spec: MaterialSpec, content_hash: str):
    """Open ``spec`` again in another process of the same run, after :func:`load_material` ran (no record).

    A synthetic material is memory-mapped from the run's cache (its sidecar's hash trusted); a material by path is
    opened and hashed again.  Either way the content hash must be ``content_hash``, the one the run's caches are
    keyed on; a process that sees other data under the same path raises ``ValueError`` naming it."""
    if spec.path is not None:
        if not Path(spec.path).exists():
            raise FileNotFoundError(f"{spec.path}: material {spec.name!r} not found (every process of the run must "
                                    f"see the data path)")
        btf = open_btf(spec.path)
        verify_content(btf, finite=True)  # NaN/Inf refused in the same pass as the hash
        where = spec.path
    else:
        path = synthetic_path(ctx, spec)
        if not path.exists():
            raise FileNotFoundError(f"{path}: material {spec.name!r} not found in the run's cache (every process "
                                    f"of the run must see the output folder under the same path)")
        btf = load_native(path, verify=False)
        btf.name = spec.name
        where = str(path)
    if btf.content_hash != content_hash:
        raise ValueError(f"{where}: material {spec.name!r} hashes to {btf.content_hash} here, {content_hash} where "
                         f"the run loaded it (not the same data under the same path)")
    return btf
