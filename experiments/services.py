"""Fit and score services shared by the runner's main fits and the studies, both cached in the run's store.

:func:`fit_model` fits one model (or loads it from the fit cache, keyed by :func:`fit_key`); :func:`score_fit`
scores a fit (a cached JSON step keyed by the fit key and the scored lights).
"""

from __future__ import annotations

import contextlib
import json
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from btfbench.data.fit import Fit
from btfbench.experiments.config import ModelSpec
from btfbench.experiments.context import SPILL_BYTES, FitEntry, RunContext, fit_nbytes
from btfbench.fitting.driver import fit_btf, resolved_fit_options
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.fitting.threads import available_cores, capped
from btfbench.gpu.storage import check_precision, stored_fit
from btfbench.models import get_model, load_fit, model_of

# btfbench.fitting.evaluation (jax) is imported inside score_fit(): importing the services loads no jax.

__all__ = ["fit_options", "fit_key", "fit_model", "prefit", "cached_fit", "bytes_per_texel", "score_fit",
           "PREFIT_THREADS", "side_by_side", "spill_large"]

#: Fits :func:`prefit` runs side by side (each in its own thread; jax compiles and runs in the calling thread).
PREFIT_THREADS = 2

#: ``[fit]`` keys that belong to the LM solver (the rest are :class:`FitOptions` fields).
LM_KEYS = frozenset({"solver", "jacobian", "linear_solver", "max_iter", "tol", "damping", "compact_every", "lanes",
                     "refill"})


def fit_options(ctx: RunContext, light_mask=None, progress=True) -> FitOptions:
    """The run's ``[fit]`` section as :class:`FitOptions`."""
    cfg = dict(ctx.config.fit)
    lm = LMOptions(**{k: v for k, v in cfg.items() if k in LM_KEYS})
    rest = {k: v for k, v in cfg.items() if k not in LM_KEYS}
    return FitOptions(lm=lm, light_mask=light_mask, progress=progress, **rest)


def fit_key(btf, spec: ModelSpec, model, options: FitOptions, tag: str = "") -> dict:
    """Cache key of one fit: the data content, the model and its options, the resolved fit options, a tag.

    Keyed on the LM settings the model really uses ("auto"/None resolved), as the fit record states them.
    """
    return {"data_hash": btf.content_hash, "model": spec.id, "options": spec.options,
            "fit_options": resolved_fit_options(model, options).to_json(), "tag": tag}


def fit_model(ctx: RunContext, material: str, btf, spec: ModelSpec, light_mask=None, tag: str = "",
              record: bool = True):
    """Fit (or load from cache) one model; returns ``(fit, key, seconds, cached)``."""
    model = get_model(spec.id, **spec.options)
    options = fit_options(ctx, light_mask=None if light_mask is None else tuple(bool(b) for b in light_mask))
    key = fit_key(btf, spec, model, options, tag)
    t0 = time.perf_counter()
    prefitted = False
    if spec.id == "raw":
        fit = fit_btf(model, btf, options)
        seconds, cached = time.perf_counter() - t0, False
    else:
        path = ctx.store.fit_path(key)
        prefitted = json.dumps(key, sort_keys=True) in ctx.prefitted  # fitted by prefit in this run
        cached = Fit.is_fit(path) and not ctx.store.force and not prefitted
        if cached or prefitted:
            fit = load_fit(path)
        else:
            fit = fit_btf(model, btf, options, memo=ctx.stage_memo)
            fit.save(path, overwrite=True)
        # Fit time without jax compilation (btfbench.fitting.compile_clock): the first fit of a shape in a
        # process would otherwise carry the compile of every later one.
        seconds = float(fit.record.get("fit_wall_s", np.nan)) - float(fit.record.get("compile_s", 0.0))
    if record:
        stats = fit.record.get("convergence", {})
        ctx.store.records.append({
            "kind": "fit" if spec.id != "raw" else "raw", "material": material, "model": spec.id,
            "options": spec.options, "label": spec.label, "tag": tag, "data_hash": btf.content_hash,
            "seconds": seconds, "compile_seconds": float(fit.record.get("compile_s", 0.0)),
            "wall_seconds": float(fit.record.get("fit_wall_s", seconds)), "cached": cached, "error": None,
            "memory_bytes": model.memory_bytes(btf.height, btf.width, btf.n_views, btf.n_lights),
            "convergence": stats, "side_by_side": prefitted,
        })
    return fit, key, seconds, cached


def prefit(ctx: RunContext, jobs, threads: int | None = None) -> None:
    """Fit ``jobs`` (``(btf, spec, light_mask, tag)`` each) into the fit cache, ``threads`` (default
    :data:`PREFIT_THREADS`) at a time, so that the ``fit_model`` calls of a study that follow load them: two
    small fits side by side keep both cores busy, and one's jax compilation overlaps the other's.  Only for
    studies that report no fit time: a fit's wall time with another beside it is not its own, and its record
    says so (``"side_by_side": true``).  Fits already cached, and ``raw``, are skipped; an error is raised here
    as ``fit_model`` would raise it."""
    threads = PREFIT_THREADS if threads is None else int(threads)
    todo = []
    for btf, spec, light_mask, tag in jobs:
        if spec.id == "raw":
            continue
        model = get_model(spec.id, **spec.options)
        options = fit_options(ctx, light_mask=None if light_mask is None else tuple(bool(b) for b in light_mask),
                              progress=False)
        key = fit_key(btf, spec, model, options, tag)
        path = ctx.store.fit_path(key)
        if Fit.is_fit(path) and not ctx.store.force:
            continue
        todo.append((btf, model, options, key, path))

    def one(job):
        btf, model, options, key, path = job
        fit_btf(model, btf, options, memo=ctx.stage_memo).save(path, overwrite=True)
        return json.dumps(key, sort_keys=True)

    ctx.prefitted.update(key for key, _ in side_by_side(ctx, one, todo, threads))


def side_by_side(ctx: RunContext, fn, jobs, threads: int | None = None) -> list:
    """``[(fn(job), records), ...]`` in the order of ``jobs``, ``threads`` (default :data:`PREFIT_THREADS`) jobs
    at a time; ``records`` are the store records each job made (``Store.buffered_records``), for the caller to
    add in that order.  Only for steps whose time no table reports (a score beside another is slower than
    alone); the first error is raised, as a loop would raise it.  Each job's fits use at most its share of the
    cores (:func:`btfbench.fitting.threads.capped`)."""
    def one(job, cores=None):
        with ctx.store.buffered_records() as records, (contextlib.nullcontext() if cores is None
                                                       else capped(cores)):
            result = fn(job)
        return result, records

    jobs = list(jobs)
    threads = PREFIT_THREADS if threads is None else int(threads)
    if len(jobs) < 2 or threads < 2:
        return [one(job) for job in jobs]
    # Each job's fits get their share of the cores (btfbench.fitting.threads), not all of them each.
    share = max(1, available_cores() // threads)
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="btfbench-side") as pool:
        return list(pool.map(lambda job: one(job, share), jobs))


def cached_fit(ctx: RunContext, btf, spec: ModelSpec, key: dict):
    """The fit :func:`fit_model` returned for ``key`` in this run, without fitting again: loaded from the fit
    cache (``raw`` is never cached: its "fit" is the data itself, taken again); for a step of this run that runs
    in another process than the fit (a Dask task)."""
    if spec.id == "raw":
        return fit_btf(get_model(spec.id, **spec.options), btf, fit_options(ctx))
    return load_fit(ctx.store.fit_path(key))


def spill_large(ctx: RunContext, entry: FitEntry) -> None:
    """Keep ``entry``'s fit on disk instead of in memory when it is large (:data:`SPILL_BYTES`): sections then
    read it back from the run's fit cache through ``ctx.fit_cache``.  ``raw`` (never cached) stays."""
    if entry.spec.id == "raw" or fit_nbytes(entry.fit) <= SPILL_BYTES:
        return
    path = ctx.store.fit_path(entry.key)
    if not Fit.is_fit(path):
        return
    entry.spill(lambda: ctx.fit_cache.get(str(path), lambda: load_fit(path)))


def bytes_per_texel(spec: ModelSpec, btf) -> float:
    """Stored bytes per texel of ``spec`` on ``btf`` (shared bases amortised over the texels)."""
    model = get_model(spec.id, **spec.options)
    return model.memory_bytes(btf.height, btf.width, btf.n_views, btf.n_lights) / (btf.height * btf.width)


def score_fit(ctx: RunContext, material: str, btf, fit, key: dict, label: str, lights=None, tag="",
              precision: str = "f32"):
    """:func:`btfbench.fitting.evaluation.score` of ``fit`` on ``btf`` (on the ``lights`` mask if given), cached.

    ``precision``: the texture storage scored (``f32``, ``f16``, ``u8``): the fit as the shader stores it
    (:func:`btfbench.gpu.storage.stored_fit`); part of the cache key except for ``f32``.
    Its record in ``records.jsonl`` carries the metric values (:data:`btfbench.fitting.evaluation.METRIC_KEYS`).
    """
    from btfbench.fitting.evaluation import METRIC_KEYS, score  # lazy: imports jax

    lights_key = None if lights is None else [int(i) for i in np.flatnonzero(lights)]
    if precision != "f32":
        check_precision(model_of(fit), precision)

    def compute():
        scored = fit
        if precision != "f32":
            scored = stored_fit(fit, precision)
        return dict(score(btf, scored, lights=None if lights is None else np.flatnonzero(lights)))

    step_key = {"fit": key, "lights": lights_key}
    if precision != "f32":
        step_key["precision"] = precision
    res = ctx.store.step("score", step_key, compute,
                         labels={"material": material, "model": fit.model_id, "label": label, "tag": tag,
                                 "data_hash": btf.content_hash}, record_keys=METRIC_KEYS)
    if res.get("error"):
        raise RuntimeError(f"scoring {label} on {material} failed: {res['error']}")
    return res["value"]
