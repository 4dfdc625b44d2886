"""The fit driver: the one place that decides *how* a model is fitted to a BTF.

:func:`fit_btf` resolves the LM settings once (:func:`resolved_fit_options`: the model's ``lm_defaults``
fill the ``"auto"`` / ``None`` fields), hands exactly those settings to the model and stores the same object
in the record.  Models with independent texels are fed chunks of texel rows (:func:`btfbench.data.chunks.iter_chunks`)
through ``fit_chunk``; models that couple texels stream the BTF themselves (``fit_stream``).

Memory: only the current chunk (``FitOptions.chunk_texels`` texels, see :mod:`btfbench.data.chunks`) and the
assembled parameter arrays are held in RAM, so a memmapped native BTF far larger than RAM fits chunk by chunk.

Colour (pinned convention, :mod:`btfbench.models.base`): :func:`btfbench.data.chunks.field_colour` over the
fitted samples of the field (over the fitted lights per view for per-view models, over all views and fitted
lights for per-texel models).

No NaN/Inf is ever stored: non-finite input samples are replaced by 0 before fitting (counted in
``record["nonfinite_samples"]``), and any non-finite parameter a model still returns is replaced by 0 and
flagged in ``stats["fallback"]`` (counted in ``record["convergence"]["fallback_count"]``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import sys
import threading
import time

import numpy as np

from btfbench.data.chunks import field_colour, iter_chunks, light_indices, prefetch, tile_bounds
from btfbench.data.fit import STAT_NAMES, Fit
from btfbench.data.provenance import code_version
from btfbench.fitting.compile_clock import compile_clock, counting_into, open_clocks
from btfbench.fitting.memo import StageMemo, using
from btfbench.fitting.threads import available_cores, lending
from btfbench.fitting.options import INDEPENDENT_CHUNK_TEXELS, MAX_FIT_THREADS, STREAM_CHUNK_TEXELS, FitOptions

# tqdm is imported inside the function that shows the progress bar: a quiet fit loads no tqdm.

__all__ = ["fit_btf", "assemble_fit", "fit_tile", "place_tile", "empty_fit_arrays", "fitted_lights",
           "resolved_fit_options", "fit_threads", "make_record", "sanitize_params", "convergence_summary"]


def fitted_lights(btf, options: FitOptions) -> np.ndarray:
    """Indices ``[L']`` of the lights ``options.light_mask`` keeps (all when it is None)."""
    return light_indices(btf.n_lights, options.light_mask)


def resolved_fit_options(model, options: FitOptions | None = None) -> FitOptions:
    """``options`` with the LM settings ``model`` really uses: ``"auto"`` / ``None`` fields of ``options.lm``
    filled from ``model.lm_defaults``, then :data:`btfbench.fitting.options.GENERIC_LM`; an unset
    ``chunk_texels`` filled by the model's kind (:data:`~btfbench.fitting.options.INDEPENDENT_CHUNK_TEXELS` or
    :data:`~btfbench.fitting.options.STREAM_CHUNK_TEXELS`).

    The only place LM settings are resolved: the fit runs with this object, the record stores it and the
    experiment cache keys on it.
    """
    options = options or FitOptions()
    chunk = options.chunk_texels
    if chunk is None:
        chunk = STREAM_CHUNK_TEXELS if model.couples_texels else INDEPENDENT_CHUNK_TEXELS
    return dataclasses.replace(options, lm=options.lm.resolved(**model.lm_defaults), chunk_texels=int(chunk))


def sanitize_params(params: dict, fallback: np.ndarray, per_view: bool) -> int:
    """Replace non-finite entries of per-texel params ``[V, N, ...]``/``[N, ...]`` by 0, in place.

    Sets ``fallback`` (``[V, N]`` / ``[N]`` bool) where a texel had any; returns the number of such texels.
    """
    lead = 2 if per_view else 1
    replaced = np.zeros(fallback.shape, dtype=bool)
    for arr in params.values():
        bad = ~np.isfinite(arr)
        if bad.any():
            replaced |= bad.reshape(arr.shape[:lead] + (-1,)).any(axis=-1)
            arr[bad] = 0
    fallback |= replaced
    return int(replaced.sum())


def convergence_summary(stats: dict) -> dict:
    conv = stats.get("converged")
    it = stats.get("iterations")
    fb = stats.get("fallback")
    loss = stats.get("loss")
    return {
        "converged_fraction": None if conv is None else float(np.mean(conv)),
        "mean_iterations": None if it is None else float(np.mean(it)),
        "fallback_count": None if fb is None else int(np.sum(fb)),
        "mean_loss": None if loss is None else float(np.mean(loss)),
    }


def make_record(model, btf, options: FitOptions, stats: dict, wall_s: float, nonfinite: int = 0) -> dict:
    """The fit record: model, resolved options, data hash, code version, fit time, convergence, held-out lights.

    ``options`` must be resolved (:func:`resolved_fit_options`); the record stores them as they ran.
    """
    lights = fitted_lights(btf, options)
    heldout = np.setdiff1d(np.arange(btf.n_lights), lights)
    return {
        "model": model.id,
        "label": model.label,
        "model_options": model.options(),
        "fit_options": options.to_json(),
        "data_name": btf.name,
        "data_hash": btf.content_hash,
        "data_shape": [btf.n_views, btf.n_lights, btf.height, btf.width],
        "code_version": code_version(),
        "fit_wall_s": float(wall_s),
        "convergence": convergence_summary(stats),
        "nonfinite_samples": int(nonfinite),
        "fitted_lights": lights.tolist(),
        "heldout_lights": heldout.tolist(),
        "memory_bytes": int(model.memory_bytes(btf.height, btf.width, btf.n_views, len(lights))),
    }


def _stat_dtype(name: str):
    return {"converged": bool, "fallback": bool, "iterations": np.int32}.get(name, np.float32)


def _fit_layout(model, btf, options: FitOptions, rows: int):
    """Zeroed ``(params, stats, colour)`` for ``rows`` texel rows of ``btf`` (``[V, rows, W, ...]`` per view)."""
    n_fit_lights = len(fitted_lights(btf, options))
    lead = (btf.n_views, rows, btf.width) if model.per_view else (rows, btf.width)
    params = {name: np.zeros(lead + tuple(shape), dtype=np.float32)
              for name, shape in model.param_shapes(n_fit_lights).items()}
    stats = {name: np.zeros(lead, dtype=_stat_dtype(name)) for name in STAT_NAMES}
    colour = None if model.rgb_native else np.zeros(lead + (3,), dtype=np.float32)
    return params, stats, colour


def place_tile(model, target: tuple, part: tuple, y0: int, y1: int) -> None:
    """Copy a tile's ``(params, stats, colour)`` (rows ``y0:y1``, from :func:`fit_tile`) into the full
    ``target`` arrays, in place."""
    rows = (slice(None), slice(y0, y1)) if model.per_view else (slice(y0, y1),)
    for dst, src in zip(target, part):
        if dst is None:
            continue
        if isinstance(dst, dict):
            for name in dst:
                dst[name][rows] = src[name]
        else:
            dst[rows] = src


def _tile_chunks(btf, options: FitOptions, y0: int, y1: int):
    """The chunks of :func:`btfbench.data.chunks.iter_chunks` over the rows ``y0:y1`` (fitted lights only)."""
    return iter_chunks(btf, fitted_lights(btf, options), options.chunk_texels, y0=y0, y1=y1)


def fit_tile(model, btf, options: FitOptions, y0: int, y1: int, chunks=None, session=None, lend: int = 1):
    """Fit the texel rows ``y0:y1`` (a tile of :func:`btfbench.data.chunks.tile_bounds`) of an independent-texel
    model; returns ``(params, stats, colour, nonfinite)`` for those rows only (``[V, y1 - y0, W, ...]`` or
    ``[y1 - y0, W, ...]``).

    ``options`` must be resolved (:func:`resolved_fit_options`).  The chunks are those of
    :func:`btfbench.data.chunks.iter_chunks` over all rows, so a fit assembled from tiles -- in one process
    (:func:`fit_btf`) or on a cluster (:mod:`btfbench.fitting.distributed`) -- is bit for bit the same.
    ``chunks``: those chunks already read (:func:`fit_btf` reads the next tile while this one is fitted).
    ``session``: the fit's :class:`btfbench.fitting.memo.MemoSession`, active on this thread while the model
    fits the chunks (``None``: no memo); ``lend``: threads lent to the model (:mod:`btfbench.fitting.threads`).
    """
    lights = fitted_lights(btf, options)
    views = np.asarray(btf.views, dtype=np.float32)
    light_vecs = np.asarray(btf.lights[lights], dtype=np.float32)
    width, n_views = btf.width, btf.n_views
    params, stats, colour = _fit_layout(model, btf, options, y1 - y0)
    nonfinite = 0
    for chunk in (_tile_chunks(btf, options, y0, y1) if chunks is None else chunks):
        n = chunk.lum.shape[-1]
        rows = chunk.y1 - chunk.y0
        r0, r1 = chunk.y0 - y0, chunk.y1 - y0
        with using(session), lending(lend):
            p, s = model.fit_chunk(chunk.lum, views, light_vecs, options)
        p = {k: np.array(v, dtype=np.float32) for k, v in p.items()}
        s = {k: np.asarray(v) for k, v in s.items()}
        fb = np.array(s.get("fallback", np.zeros(p[next(iter(p))].shape[:2 if model.per_view else 1], bool)),
                      dtype=bool)
        sanitize_params(p, fb, model.per_view)
        s["fallback"] = fb
        s["loss"] = np.where(np.isfinite(s.get("loss", 0.0)), s.get("loss", 0.0), np.inf).astype(np.float32)
        nonfinite += chunk.nonfinite
        if model.per_view:
            for name, arr in p.items():
                params[name][:, r0:r1] = arr.reshape((n_views, rows, width) + arr.shape[2:])
            for name in stats:
                stats[name][:, r0:r1] = np.broadcast_to(s[name], (n_views, n)).reshape(n_views, rows, width)
            if colour is not None:
                colour[:, r0:r1] = field_colour(chunk.rgb, chunk.lum, (1,)).reshape(n_views, rows, width, 3)
        else:
            for name, arr in p.items():
                params[name][r0:r1] = arr.reshape((rows, width) + arr.shape[1:])
            for name in stats:
                stats[name][r0:r1] = np.broadcast_to(s[name], (n,)).reshape(rows, width)
            if colour is not None:
                colour[r0:r1] = field_colour(chunk.rgb, chunk.lum, (0, 1)).reshape(rows, width, 3)
    return params, stats, colour, nonfinite


def empty_fit_arrays(model, btf, options: FitOptions):
    """Zeroed full-size ``(params, stats, colour)`` of a fit of ``model`` to ``btf`` (tiles are placed in)."""
    return _fit_layout(model, btf, options, btf.height)


def _in_dask_task() -> bool:
    """Whether this code runs as a task on a Dask worker (whose worker threads are its unit of parallelism)."""
    distributed = sys.modules.get("distributed")
    if distributed is None:
        return False
    try:
        distributed.get_worker()
    except (ValueError, AttributeError):
        return False
    return True


def fit_threads(options: FitOptions, n_tiles: int) -> int:
    """Threads a fit of ``n_tiles`` tiles uses: ``options.threads``, or for 0 one per available core
    (:func:`btfbench.fitting.threads.available_cores`, at most :data:`btfbench.fitting.options.MAX_FIT_THREADS`),
    and 1 in a task on a Dask worker (a cluster gets its parallelism from its workers: ``btfbench run --workers
    N`` starts one single-threaded worker per core); never more than the tiles."""
    wanted = int(options.threads)
    if wanted <= 0 and _in_dask_task():
        wanted = 1
    if wanted <= 0:
        wanted = min(available_cores(), MAX_FIT_THREADS)
    return max(1, min(wanted, int(n_tiles)))


def _fit_chunks(model, btf, options: FitOptions, session=None):
    """Tile loop over independent texels (:func:`btfbench.data.chunks.tile_bounds`, one chunk per tile, the
    tiling of a distributed fit): ``(params, stats, colour, nonfinite, threads, lent)``, the arrays as in
    :class:`Fit`.

    One tile: fitted here while nothing else runs, the fit threads lent to the model (``lent``,
    :mod:`btfbench.fitting.threads`: klobe solves its batches side by side).  Several: ``threads``
    (:func:`fit_threads`) worker threads each take the next tile, fit it (:func:`fit_tile`) and place it; XLA
    runs a computation on the calling thread and releases the GIL, so on a 2-core CPU two tiles side by side
    fitted klobe k = 2 1.44x faster than one after the other (one XLA CPU computation of the batch-last LM keeps about one core busy).  The tiles are
    read in order by one background thread (:func:`btfbench.data.chunks.prefetch`, one tile ahead), so a data
    source is never read by two threads at once and at most ``threads + 1`` tiles are in memory.  Every tile is
    fitted by the same code on the same chunks whatever the thread that takes it, so the result does not depend
    on ``threads`` (tested bit for bit).  An error in any tile stops the others after their current tile and is
    raised here; so is Ctrl-C."""
    target = empty_fit_arrays(model, btf, options)
    bounds = tile_bounds(btf.height, btf.width, options.chunk_texels)
    threads = fit_threads(options, len(bounds))
    # One tile: the fit threads it leaves idle are lent to the model (btfbench.fitting.threads).
    lend = fit_threads(options, MAX_FIT_THREADS) if len(bounds) == 1 else 1
    bar = None
    if options.progress:
        from tqdm import tqdm

        bar = tqdm(total=btf.height * btf.width, unit="texel", desc=f"fit {model.label}", leave=False,
                   disable=None)  # None: no bar when stderr is not a terminal (a log file)
    nonfinite = 0
    lock = threading.Lock()

    def fit_one(y0, y1, chunks):
        nonlocal nonfinite
        *part, tile_nonfinite = fit_tile(model, btf, options, y0, y1, chunks=chunks, session=session, lend=lend)
        with lock:
            place_tile(model, target, part, y0, y1)
            nonfinite += tile_nonfinite
            if bar is not None:
                bar.update((y1 - y0) * btf.width)

    try:
        reads = (list(_tile_chunks(btf, options, y0, y1)) for y0, y1 in bounds)
        with contextlib.closing(prefetch(reads, depth=1)) as tiles:
            work = zip(bounds, tiles)
            if threads == 1:
                for (y0, y1), chunks in work:
                    fit_one(y0, y1, chunks)
            else:
                _run_threads(fit_one, work, threads)
    finally:
        if bar is not None:
            bar.close()
    return (*target, nonfinite, threads, lend)


def _run_threads(fit_one, work, threads: int) -> None:
    """``fit_one(y0, y1, chunks)`` for every ``((y0, y1), chunks)`` of the iterator ``work`` on ``threads``
    daemon threads that count their compiles into this thread's clocks; the first error (or Ctrl-C here) stops
    the others after the tile they are fitting, and is raised."""
    clocks = open_clocks()
    take = threading.Lock()
    stop = threading.Event()
    errors: queue.Queue = queue.Queue()

    def worker():
        try:
            with counting_into(clocks):
                while not stop.is_set():
                    with take:  # the prefetch generator is advanced by one thread at a time
                        item = next(work, None)
                    if item is None:
                        return
                    (y0, y1), chunks = item
                    fit_one(y0, y1, chunks)
                    del item, chunks
        except BaseException as exc:  # raised in the calling thread
            stop.set()
            errors.put(exc)

    pool = [threading.Thread(target=worker, name=f"btfbench-fit-{i}", daemon=True) for i in range(threads)]
    for t in pool:
        t.start()
    try:
        for t in pool:
            while t.is_alive():
                t.join(timeout=0.2)  # a bounded wait, so that Ctrl-C reaches this thread
    except BaseException:
        stop.set()
        for t in pool:
            t.join()
        raise
    if not errors.empty():
        raise errors.get()


def fit_btf(model, btf, options: FitOptions | None = None, memo: StageMemo | None = None) -> Fit:
    """Fit ``model`` to ``btf``; returns a :class:`btfbench.data.fit.Fit`.  Never raises for a bad texel.

    Parameter arrays: ``[V, H, W, *shape]`` (per-view models) or ``[H, W, *shape]``; stats ``converged``,
    ``iterations``, ``loss``, ``fallback``: ``[V, H, W]`` or ``[H, W]``; colour ``[V, H, W, 3]`` or ``[H, W, 3]``.
    ``options.light_mask`` restricts the fit to some lights (held out ones are listed in the record).

    ``memo``: intermediate states shared with the other fits made with it (:mod:`btfbench.fitting.memo`; klobe's
    stages).  Where this fit continued from another's states, ``fit_wall_s`` and ``compile_s`` add that fit's
    to this one's own (``own_wall_s``, ``own_compile_s``), and ``continued_from`` names it.
    """
    options = resolved_fit_options(model, options)
    fitted_lights(btf, options)  # validate the light mask before any work
    session = None if memo is None or model.couples_texels else memo.session(model.label)
    t0 = time.perf_counter()
    extra = None
    with compile_clock() as clock:
        if model.couples_texels:
            result = model.fit_stream(btf, options)
            params, stats, colour, nonfinite = result[:4]
            extra = getattr(result, "record", None)
        else:
            params, stats, colour, nonfinite, threads, lend = _fit_chunks(model, btf, options, session)
            extra = {"fit_threads": int(threads), "lent_threads": int(lend)}
    wall = time.perf_counter() - t0
    # compile_s: wall seconds of jax compilation inside the fit, in any of its threads
    # (btfbench.fitting.compile_clock); fit_wall_s includes it.
    compile_s = float(clock.seconds)
    extra = {**(extra or {}), "compile_s": compile_s}
    if session is not None:
        sources = session.continued_from()
        if sources:
            extra.update(own_wall_s=wall, own_compile_s=compile_s, continued_from=sources,
                         compile_s=compile_s + sum(s["compile_s"] for s in sources))
            wall += sum(s["fit_wall_s"] for s in sources)
        session.finish(wall, extra["compile_s"])
    return assemble_fit(model, btf, options, params, stats, colour, nonfinite, wall, extra)


def assemble_fit(model, btf, options: FitOptions, params, stats, colour, nonfinite: int, wall_s: float,
                 extra_record: dict | None = None) -> Fit:
    """The :class:`Fit` of ``model`` on ``btf`` from its arrays, with the record (``options`` resolved);
    ``extra_record``: model-specific record entries (:class:`btfbench.models.base.StreamFit`), with those of
    ``model.record_entries(params)``, under the driver's own keys."""
    extra_record = {**model.record_entries(params), **(extra_record or {})}
    return Fit(
        model_id=model.id,
        options=model.options(),
        params=params,
        colour=colour,
        view_sampling=btf.view_sampling,
        light_sampling=btf.light_sampling,
        per_view=bool(model.per_view),
        shared=tuple(model.shared_shapes(len(fitted_lights(btf, options)))),
        stats=stats,
        record={**extra_record, **make_record(model, btf, options, stats, wall_s, nonfinite)},
    )
