"""``btfbench run CONFIG``: the paper's table and figures plus the beyond-the-paper studies.

Pipeline (each step cached, see :mod:`btfbench.experiments.store`):

1. materials: generate (synthetic) or open (path) every configured BTF; synthetic ones are written once to
   ``<out>/cache/data`` in the native format and memory-mapped from there;
2. fits: every (material, model, options) is fitted (or loaded from the fit cache) and scored;
3. outputs: Table 1 (CSV, Markdown, LaTeX), Figures 3-5, renders, speed/memory-vs-accuracy charts, the
   stability table, the cheapest-model study, real RTI data with held-out lights, texture synthesis memory,
   ``records.jsonl`` and ``REPORT.md``.

With a Dask ``client`` the same steps run as tasks on its cluster (:mod:`btfbench.experiments.cluster`): a
material, a fit, a score and a section each one task, in the same cache and with the same records and report.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

from btfbench.data.files import read_marker, write_marker
from btfbench.experiments import (figures, generalisation, image_eval_study, neural_training, rd_study, report,
                                  studies, tables)
from btfbench.experiments.cluster import run_steps
from btfbench.experiments.config import load_config
from btfbench.experiments.context import FitEntry, RunContext
from btfbench.experiments.materials import load_material
from btfbench.experiments.services import bytes_per_texel, fit_model, score_fit, spill_large
from btfbench.experiments.step_results import ViewHoldoutResult
from btfbench.experiments.store import Store

__all__ = ["run", "RunContext", "load_material", "select_materials", "SECTIONS", "SECTION_STEPS", "SECTION_NEEDS"]


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- fits ------------------------------------------------------------------------------------------------
def run_fits(ctx: RunContext) -> None:
    clock = ctx.clock
    for mname, btf in ctx.materials.items():
        for spec in ctx.config.models:
            with clock.stage("fit", f"{mname} {spec.label}"):
                fit, key, seconds, cached = fit_model(ctx, mname, btf, spec)
            with clock.stage("score", f"{mname} {spec.label}"):
                sc = score_fit(ctx, mname, btf, fit, key, spec.label)
            entry = FitEntry(mname, spec, fit, key, sc, seconds, cached, bytes_per_texel(spec, btf))
            spill_large(ctx, entry)
            ctx.entries.append(entry)
            say(entry.summary())


# --- entry points ----------------------------------------------------------------------------------------
def select_materials(cfg, materials) -> tuple[str, ...] | None:
    """Keep only the materials named in ``materials`` (an iterable of names; None: all) in ``cfg``, in the
    config's order; returns the names (None for all).  A name the config lacks, or an empty selection, is a
    ``ValueError`` naming the config and its materials."""
    if materials is None:
        return None
    chosen = tuple(dict.fromkeys(str(m) for m in materials))
    names = [m.name for m in cfg.materials]
    unknown = [m for m in chosen if m not in names]
    if unknown or not chosen:
        where = cfg.source if cfg.source else cfg.name
        what = ", ".join(map(repr, unknown)) if unknown else "named"
        raise ValueError(f"{where}: no material {what} (the config's materials: {', '.join(names)})")
    cfg.materials = [m for m in cfg.materials if m.name in chosen]
    return chosen


SECTIONS = ("table1", "figure3", "figure4", "figure5", "neural_training", "renders", "image_eval", "pareto",
            "stability", "view_holdout", "budget", "rate_distortion", "real_data", "synthesis")


def _view_holdout(ctx: RunContext):
    """Held-out views for the stability study's models on its crop size (every other azimuth fitted)."""
    cfg = ctx.config.stability
    only = cfg.get("models")
    specs = [m for m in ctx.config.models if m.id != "raw" and (not only or m.label in only)]
    return ViewHoldoutResult(generalisation.view_holdout_study(ctx, models=specs, texels=int(cfg.get("texels", 16))))


#: The output sections: each takes the run context (materials, fitted entries, earlier results) and returns its
#: typed result (:mod:`btfbench.experiments.step_results`), or None when it writes figures only.
SECTION_STEPS = {
    "table1": tables.table1,
    "figure3": figures.figure3,
    "figure4": figures.figure4,
    "figure5": figures.figure5,
    "neural_training": neural_training.neural_training,
    "renders": figures.renders,
    "image_eval": image_eval_study.image_eval,
    "pareto": figures.pareto,
    "stability": studies.stability,
    "view_holdout": _view_holdout,
    "budget": studies.budget,
    "rate_distortion": rd_study.rate_distortion,
    "real_data": studies.real_data,
    "synthesis": studies.synthesis,
}

#: The earlier sections whose results (``ctx.results``) a section reads, besides the materials and the fitted
#: entries every section may read: on a Dask cluster a section waits for these and sees only them.
SECTION_NEEDS = {
    "pareto": ("table1", "renders", "image_eval"),
    "stability": ("renders",),
    "budget": ("table1", "image_eval"),
}


def run(config, out=None, force: bool = False, quick: bool = False, sections=SECTIONS,
        materials_override: dict | None = None, overrides: dict | None = None,
        models_filter=None, client=None, on_step=None, materials=None) -> RunContext:
    """Run ``config`` (name or path); returns the context with every measured number.

    ``client``: a ``distributed.Client``: the steps (materials, fits, scores, sections) run as tasks on its
    cluster (:func:`btfbench.experiments.cluster.run_steps`), into the same step cache, with the same report and
    records; ``on_step(done, total, label)`` is then called as each task finishes.

    ``quick=True`` shrinks every synthetic material to at most 16^2 texels (and the studies accordingly).
    ``materials_override``: per-material field overrides (``{"texels": 8}``); ``overrides``: per-section
    config overrides (``{"stability": {"texels": 4}}``, merged into that section); ``models_filter``: model
    labels to keep; all three for the test suite.  ``materials``: names of the config's materials to run (the
    others are left out; ``btfbench run --materials``), checked before anything runs.
    """
    cfg = load_config(config)
    chosen = select_materials(cfg, materials)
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
    identity = run_identity(cfg, quick, sections, overrides, models_filter)
    open_run_folder(out, identity)
    store = Store(out, force=force)
    ctx = RunContext(config=cfg, store=store, out=out, quick=quick, materials_filter=chosen)
    t0 = time.perf_counter()
    clock = ctx.clock
    if client is None:
        for m in cfg.materials:
            with clock.stage("data", m.name):
                ctx.materials[m.name] = load_material(ctx, m)
        run_fits(ctx)
        for s in sections:
            with clock.stage(s):
                result = SECTION_STEPS[s](ctx)
            if result is not None:  # figure5 writes figures only
                setattr(ctx.results, s, result)
            say(f"[{s}] done in {clock.times[-1].seconds:.1f} s")
    else:
        run_steps(ctx, client, sections, steps=SECTION_STEPS, needs=SECTION_NEEDS, on_step=on_step)
    ctx.results.total_seconds = time.perf_counter() - t0
    # one record per timed stage ("cached": None -- a stage is a measurement of this run, never a cache entry)
    ctx.store.records.extend({"kind": "stage", "stage": t.stage, "item": t.item, "seconds": t.seconds,
                              "peak_rss_bytes": t.peak_bytes, "cached": None} for t in clock.times)
    report.write_report(ctx)
    store.write_records()
    write_marker(out, "run", complete=True, identity=identity)
    say(f"[run] {cfg.name}: wrote {out}/REPORT.md in {ctx.results.total_seconds:.1f} s")
    return ctx


#: Top-level files of a run folder that a run writes (tables, figures, records, the report); ``cache/`` is kept.
_RUN_OUTPUT_SUFFIXES = (".png", ".csv", ".md", ".tex", ".jsonl")


def run_identity(cfg, quick, sections, overrides, models_filter) -> str:
    """A digest of what a run computes (the resolved config, ``quick``, sections, overrides): two runs with the
    same identity write the same outputs, so one may resume the other."""
    body = json.dumps([dataclasses.asdict(cfg), bool(quick), list(sections), overrides, models_filter],
                      sort_keys=True, default=str)
    return hashlib.sha256(body.encode()).hexdigest()[:16]


def open_run_folder(out: Path, identity: str) -> None:
    """Make ``out`` the folder of a run of ``identity``, before any work.

    Refused (``ValueError`` naming it): a file, or a non-empty folder that is not a run folder (no run marker,
    :func:`btfbench.data.files.write_marker`, and none of a run's files).  The folder is marked incomplete until
    the run ends (the marker's ``complete``).  A folder last written by a run of another identity -- finished or
    interrupted -- starts clean: its tables, figures, records and report are removed (the step cache stays and is
    keyed by content), so a folder never mixes the outputs of two runs; a run of the same identity resumes."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a folder (a run writes a folder of tables and figures)")
    if out.is_dir() and any(out.iterdir()):
        marker = read_marker(out)
        legacy = marker is None and ((out / "REPORT.md").is_file() or (out / "records.jsonl").is_file()
                                     or (out / "cache" / "steps").is_dir())
        if marker is not None and marker.get("kind") != "run" or marker is None and not legacy:
            raise ValueError(f"--out {out}: a non-empty folder that is not a btfbench run folder (no run marker); "
                             f"choose a new or empty folder")
        if legacy or marker.get("identity") != identity:
            for f in out.iterdir():
                if f.is_file() and not f.is_symlink() and f.suffix in _RUN_OUTPUT_SUFFIXES:
                    f.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_marker(out, "run", complete=False, identity=identity)
