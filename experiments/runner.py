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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from btfbench.experiments.config import Config, MaterialSpec, ModelSpec, load_config
from btfbench.experiments.store import Store
from btfbench.fitting.driver import fit_btf

__all__ = ["run", "cmd_run", "RunContext"]


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class FitEntry:
    material: str
    spec: ModelSpec
    fit: Any
    key: dict
    score: dict
    fit_seconds: float
    cached: bool
    bytes_per_texel: float


@dataclass
class RunContext:
    config: Config
    store: Store
    out: Path
    quick: bool
    materials: dict[str, Any] = field(default_factory=dict)
    entries: list[FitEntry] = field(default_factory=list)
    sections: dict[str, Any] = field(default_factory=dict)
    figures: dict[str, list[str]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def entry(self, material: str, label: str) -> FitEntry | None:
        for e in self.entries:
            if e.material == material and e.spec.label == label:
                return e
        return None

    def add_figure(self, section: str, path: Path) -> None:
        self.figures.setdefault(section, []).append(Path(path).relative_to(self.out).as_posix())


# --- materials -------------------------------------------------------------------------------------------
def load_material(ctx: RunContext, spec: MaterialSpec):
    from btfbench.data.io import load_native, open_btf, save_native

    if spec.path is not None:
        t0 = time.perf_counter()
        btf = open_btf(spec.path)
        ctx.store.records.append({"kind": "load", "material": spec.name, "path": spec.path,
                                  "data_hash": btf.content_hash, "seconds": time.perf_counter() - t0,
                                  "cached": False, "error": None})
        return btf
    from btfbench.data.synthetic import generate

    key = dict(spec.key(), code_version=ctx.store.version)
    from btfbench.experiments.store import stable_hash

    path = ctx.store.cache / "data" / f"{spec.synthetic}-{spec.texels}-{stable_hash(key)}.btfn"
    cached = path.exists()
    t0 = time.perf_counter()
    if not cached:
        btf = generate(spec.synthetic, texels=spec.texels, sampling=spec.sampling, seed=spec.seed,
                       progress=True)
        btf.name = spec.name
        save_native(btf, path)
    btf = load_native(path)
    btf.name = spec.name
    seconds = time.perf_counter() - t0
    ctx.store.records.append({"kind": "generate", "material": spec.name, "synthetic": spec.synthetic,
                              "texels": spec.texels, "data_hash": btf.content_hash, "seconds": seconds,
                              "cached": cached, "error": None})
    say(f"[data] {spec.name}: {btf.n_views}x{btf.n_lights} x {btf.height}x{btf.width} "
        f"({'cached' if cached else f'generated in {seconds:.1f} s'})")
    return btf


# --- fits ------------------------------------------------------------------------------------------------
def fit_options(ctx: RunContext, light_mask=None, progress=True):
    from btfbench.fitting.options import FitOptions, LMOptions

    cfg = dict(ctx.config.fit)
    lm_keys = {"solver", "jacobian", "linear_solver", "max_iter", "tol", "damping"}
    lm = LMOptions(**{k: v for k, v in cfg.items() if k in lm_keys})
    rest = {k: v for k, v in cfg.items() if k not in lm_keys}
    return FitOptions(lm=lm, light_mask=light_mask, progress=progress, **rest)


def fit_model(ctx: RunContext, material: str, btf, spec: ModelSpec, light_mask=None, tag: str = "",
              record: bool = True):
    """Fit (or load from cache) one model; returns ``(fit, key, seconds, cached)``."""
    from btfbench.fitting.driver import resolved_fit_options
    from btfbench.data.fit import Fit
    from btfbench.models import get_model, load_fit

    model = get_model(spec.id, **spec.options)
    options = fit_options(ctx, light_mask=None if light_mask is None else tuple(bool(b) for b in light_mask))
    # Keyed on the LM settings the model really uses ("auto"/None resolved), as the fit record states them.
    key = {"data_hash": btf.content_hash, "model": spec.id, "options": spec.options,
           "fit_options": resolved_fit_options(model, options).to_json(), "tag": tag}
    t0 = time.perf_counter()
    if spec.id == "raw":
        fit = fit_btf(model, btf, options)
        seconds, cached = time.perf_counter() - t0, False
    else:
        path = ctx.store.fit_path(key)
        cached = Fit.is_fit(path) and not ctx.store.force
        if cached:
            fit = load_fit(path)
            seconds = float(fit.record.get("fit_wall_s", np.nan))
        else:
            fit = fit_btf(model, btf, options)
            seconds = float(fit.record.get("fit_wall_s", time.perf_counter() - t0))
            fit.save(path, overwrite=True)
    if record:
        stats = fit.record.get("convergence", {})
        ctx.store.records.append({
            "kind": "fit" if spec.id != "raw" else "raw", "material": material, "model": spec.id,
            "options": spec.options, "label": spec.label, "tag": tag, "data_hash": btf.content_hash,
            "seconds": seconds, "cached": cached, "error": None,
            "memory_bytes": model.memory_bytes(btf.height, btf.width, btf.n_views, btf.n_lights),
            "convergence": stats,
        })
    return fit, key, seconds, cached


def score_fit(ctx: RunContext, material: str, btf, fit, key: dict, label: str, lights=None, tag=""):
    from btfbench.fitting.evaluation import score

    lights_key = None if lights is None else [int(i) for i in np.flatnonzero(lights)]

    def compute():
        return dict(score(btf, fit, lights=None if lights is None else np.flatnonzero(lights)))

    res = ctx.store.step("score", {"fit": key, "lights": lights_key}, compute,
                         labels={"material": material, "model": fit.model_id, "label": label, "tag": tag,
                                 "data_hash": btf.content_hash})
    if res.get("error"):
        raise RuntimeError(f"scoring {label} on {material} failed: {res['error']}")
    return res["value"]


def run_fits(ctx: RunContext) -> None:
    from btfbench.models import get_model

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
SECTIONS = ("table1", "figure3", "figure4", "figure5", "renders", "pareto", "stability", "budget",
            "real_data", "synthesis")


def run(config, out=None, force: bool = False, quick: bool = False, sections=SECTIONS,
        materials_override: dict | None = None, overrides: dict | None = None,
        models_filter=None) -> RunContext:
    """Run ``config`` (name or path); returns the context with every measured number.

    ``quick=True`` shrinks every synthetic material to at most 16^2 texels (and the studies accordingly).
    ``materials_override``: per-material field overrides (``{"texels": 8}``); ``overrides``: per-section
    config overrides (``{"stability": {"texels": 4}}``, merged into that section); ``models_filter``: model
    labels to keep; all three for the test suite.
    """
    from btfbench.experiments import figures, report, studies, tables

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
        "budget": studies.budget,
        "real_data": studies.real_data,
        "synthesis": studies.synthesis,
    }
    for s in sections:
        ts = time.perf_counter()
        steps[s](ctx)
        say(f"[{s}] done in {time.perf_counter() - ts:.1f} s")
    ctx.sections["total_seconds"] = time.perf_counter() - t0
    report.write_report(ctx)
    store.write_records()
    say(f"[run] {cfg.name}: wrote {out}/REPORT.md in {ctx.sections['total_seconds']:.1f} s")
    return ctx


def cmd_run(args) -> int:
    run(args.config, out=args.out, force=args.force, quick=args.quick)
    return 0
