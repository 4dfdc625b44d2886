"""``btfbench run CONFIG``: the paper's table and figures plus the beyond-the-paper studies.

Pipeline (each step cached, see :mod:`btfbench.experiments.store`):

1. materials: generate (synthetic) or open (path) every configured BTF; synthetic ones are written once to
   ``<out>/cache/data`` in the native format and memory-mapped from there;
2. fits: every (material, model, options) is fitted (or loaded from the fit cache) and scored;
3. outputs: Table 1 (CSV, Markdown, LaTeX), Figures 3-5, renders, speed/memory-vs-accuracy charts, the
   stability table, the cheapest-model study, real RTI data with held-out lights, texture synthesis memory,
   ``records.jsonl`` and ``REPORT.md``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from btfbench.data.io import load_native, open_btf, save_native
from btfbench.data.io.native import verify_content
from btfbench.experiments import figures, generalisation, report, studies, tables
from btfbench.experiments.config import MaterialSpec, load_config
from btfbench.experiments.context import FitEntry, RunContext
from btfbench.experiments.services import fit_model, score_fit
from btfbench.experiments.step_results import ViewHoldoutResult
from btfbench.experiments.store import Store, stable_hash
from btfbench.models import get_model

__all__ = ["run", "RunContext"]


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- materials -------------------------------------------------------------------------------------------
def load_material(ctx: RunContext, spec: MaterialSpec):
    if spec.path is not None:
        t0 = time.perf_counter()
        btf = open_btf(spec.path)
        # The fit cache is keyed on content_hash: recompute it (a native store's is checked against its sidecar)
        # so that changed data never gets a cached result.
        verify_content(btf)
        ctx.store.records.append({"kind": "load", "material": spec.name, "path": spec.path,
                                  "data_hash": btf.content_hash, "seconds": time.perf_counter() - t0,
                                  "cached": False, "error": None})
        return btf
    from btfbench.data.synthetic import generate  # lazy: only synthetic materials need it (scipy.ndimage)

    key = dict(spec.key(), code_version=ctx.store.version)
    measured = spec.measured_settings()  # None: the clean rendering; else a measured-like capture of it
    kind = "-measured" if measured is not None else ""
    path = ctx.store.cache / "data" / f"{spec.synthetic}{kind}-{spec.texels}-{stable_hash(key)}.btfn"
    cached = path.exists()
    t0 = time.perf_counter()
    if not cached:
        btf = generate(spec.synthetic, texels=spec.texels, sampling=spec.sampling, seed=spec.seed,
                       progress=True, measured=measured)
        btf.name = spec.name
        save_native(btf, path)
    btf = load_native(path, verify=True)
    btf.name = spec.name
    seconds = time.perf_counter() - t0
    ctx.store.records.append({"kind": "generate", "material": spec.name, "synthetic": spec.synthetic,
                              "texels": spec.texels, "data_hash": btf.content_hash, "seconds": seconds,
                              "cached": cached, "error": None,
                              "measured": None if measured is None else btf.meta.get("measured")})
    say(f"[data] {spec.name}: {btf.n_views}x{btf.n_lights} x {btf.height}x{btf.width} "
        f"({'cached' if cached else f'generated in {seconds:.1f} s'})")
    return btf


# --- fits ------------------------------------------------------------------------------------------------
def run_fits(ctx: RunContext) -> None:
    for mname, btf in ctx.materials.items():
        for spec in ctx.config.models:
            fit, key, seconds, cached = fit_model(ctx, mname, btf, spec)
            sc = score_fit(ctx, mname, btf, fit, key, spec.label)
            model = get_model(spec.id, **spec.options)
            bpt = model.memory_bytes(btf.height, btf.width, btf.n_views, btf.n_lights) / (btf.height * btf.width)
            ctx.entries.append(FitEntry(mname, spec, fit, key, sc, seconds, cached, bpt))
            say(f"[fit] {mname} {spec.label}: mean |dY| = {sc['mean_abs_luminance_error']:.5f}, "
                f"{bpt:.0f} B/texel, {'cached' if cached else f'{seconds:.1f} s'}")


# --- entry points ----------------------------------------------------------------------------------------
SECTIONS = ("table1", "figure3", "figure4", "figure5", "renders", "pareto", "stability", "view_holdout",
            "budget", "real_data", "synthesis")


def _view_holdout(ctx: RunContext):
    """Held-out views for the stability study's models on its crop size (every other azimuth fitted)."""
    cfg = ctx.config.stability
    only = cfg.get("models")
    specs = [m for m in ctx.config.models if m.id != "raw" and (not only or m.label in only)]
    return ViewHoldoutResult(generalisation.view_holdout_study(ctx, models=specs, texels=int(cfg.get("texels", 16))))


def run(config, out=None, force: bool = False, quick: bool = False, sections=SECTIONS,
        materials_override: dict | None = None, overrides: dict | None = None,
        models_filter=None) -> RunContext:
    """Run ``config`` (name or path); returns the context with every measured number.

    ``quick=True`` shrinks every synthetic material to at most 16^2 texels (and the studies accordingly).
    ``materials_override``: per-material field overrides (``{"texels": 8}``); ``overrides``: per-section
    config overrides (``{"stability": {"texels": 4}}``, merged into that section); ``models_filter``: model
    labels to keep; all three for the test suite.
    """
    cfg = load_config(config)
    if models_filter is not None:
        cfg.models = [m for m in cfg.models if m.label in set(models_filter)]
    for section, values in (overrides or {}).items():
        current = getattr(cfg, section)
        if not isinstance(current, dict):
            raise ValueError(f"cannot override config section {section!r}")
        setattr(cfg, section, {**current, **values})
    if quick or materials_override:
        over = dict(materials_override or {})
        if quick:
            over.setdefault("texels", 16)
        cfg.materials = [dataclasses.replace(m, **{k: (min(v, m.texels) if k == "texels" else v)
                                                   for k, v in over.items()}) if m.synthetic else m
                         for m in cfg.materials]
    name = cfg.name + ("-quick" if quick and not cfg.name.endswith("quick") else "")
    out = Path(out) if out else Path("results") / name
    out.mkdir(parents=True, exist_ok=True)
    store = Store(out, force=force)
    ctx = RunContext(config=cfg, store=store, out=out, quick=quick)
    t0 = time.perf_counter()
    for m in cfg.materials:
        ctx.materials[m.name] = load_material(ctx, m)
    run_fits(ctx)
    steps = {
        "table1": tables.table1,
        "figure3": figures.figure3,
        "figure4": figures.figure4,
        "figure5": figures.figure5,
        "renders": figures.renders,
        "pareto": figures.pareto,
        "stability": studies.stability,
        "view_holdout": _view_holdout,
        "budget": studies.budget,
        "real_data": studies.real_data,
        "synthesis": studies.synthesis,
    }
    for s in sections:
        ts = time.perf_counter()
        result = steps[s](ctx)
        if result is not None:  # figure5 writes figures only
            setattr(ctx.results, s, result)
        say(f"[{s}] done in {time.perf_counter() - ts:.1f} s")
    ctx.results.total_seconds = time.perf_counter() - t0
    report.write_report(ctx)
    store.write_records()
    say(f"[run] {cfg.name}: wrote {out}/REPORT.md in {ctx.results.total_seconds:.1f} s")
    return ctx
