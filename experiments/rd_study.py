"""The run's rate-distortion study (config section ``[rate_distortion]``): every family over its size knobs and
storage precisions, bytes per texel against quality.

Per material, every family (the run's model ids, or ``families``) is fitted at each operating point of its size
knobs (:func:`btfbench.experiments.ratedistortion.sweep_options`: the knobs' sweeps from the model specs, or the
values in ``knobs``) on the material with some lights held out, and each fit is stored at each precision
(:func:`btfbench.gpu.storage.stored_fit`: the texture values rounded or quantised as the shader reads them).
Every stored fit is scored three ways, all at directions it never saw:

* image space: the evaluation protocol's frames (:mod:`btfbench.experiments.imageeval`, ``frames`` of ``size``
  pixels) rendered beside the truth: mean FLIP over the frames (and the worst frame's) and mean PSNR (dB, sRGB);
* BTF space: the PSNR of luminance (peak 1.0) over the held-out lights at every view
  (:func:`btfbench.fitting.evaluation.score`).

Held-out lights: on a synthetic material a seeded random ``holdout`` fraction (the image-space truth is the
generator itself, so the frames' directions are unseen anyway); on a material the generator cannot render off
its grid (a measured-like capture, a file) the protocol's training split (held-out views and lights,
:func:`btfbench.experiments.imageeval.training_data`), so that both scores see only held-out samples.

Bytes per texel (:func:`btfbench.experiments.ratedistortion.storage_bytes`): the stored per-texel parameters
plus the shared part (bases, decoders, per-view tables, quantisation tables) amortised over the material's
texels, and the same figure for 256 x 256 and 1024 x 1024 textures.

Outputs: ``rd.csv`` / ``rd.md`` (one row per material, operating point and precision, with its hull marks),
``rd_bd_rate.csv`` (per material and family, the Bjontegaard delta rate against PTM: the bytes a family needs
at PTM's PSNR, in percent; negative = fewer), ``rd_budget.csv`` (the cheapest operating point on the hull that
meets ``[budget] flip`` and ``[budget] psnr_db``), ``rd_<material>.png`` (one panel per quality, every family
a line through its Pareto points on a log-bytes axis, the hull marked) and the report section
:func:`rate_distortion_section`.  Fits go through :func:`btfbench.experiments.services.fit_model` (fit cache) and
every score is a cached step.

Keys (all optional; the study runs when the config has ``[rate_distortion]`` and ``enabled`` is not false):
``enabled`` (true), ``families`` (model ids; default the run's, ``raw`` left out), ``knobs`` (a table per model
id of knob = [values], replacing the spec's sweep), ``centre`` (a table per model id of knob = value: each
knob's value on the other knobs' axes, default the model's; the paper's configs set klobe's ``select =
"fixed"``, so its lobe axis is the paper's fixed k), ``combine`` (``axes``: one knob at a time around the
defaults; ``grid``: every combination), ``precisions`` (default ``["f32", "f16", "u8"]``; each family at
those its spec supports), ``frames`` (4), ``size`` (64), ``holdout`` (0.2), ``materials`` (names; default
every material), ``texels`` (a centred crop of at most this many texels a side; default the whole material),
``device`` (``auto`` | ``gl`` | ``cpu``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.experiments.config import ModelSpec
from btfbench.experiments.context import RunContext
from btfbench.experiments.image_eval_study import _device, _f  # one 'auto' device rule, one number format
from btfbench.experiments.plotting import plt, save_figure
from btfbench.experiments.ratedistortion import (STORAGE_OF, bd_rate, pareto_mask, pareto_range, rd_hull,
                                                storage_bytes, sweep_options)
from btfbench.experiments.services import fit_model, prefit, score_fit
from btfbench.experiments.step_results import RateDistortionResult
from btfbench.experiments.studies import FLIP_BUDGET, crop
from btfbench.experiments.tables import write_table
from btfbench.gpu.storage import stored_fit  # the fit each precision's shader sees
from btfbench.models import get_model
from btfbench.models.registry import spec_of

# btfbench.experiments.imageeval (scipy.ndimage) is imported inside the functions that split measured data and
# score images: `import btfbench.experiments.rd_study` loads no scipy.

__all__ = ["rate_distortion", "rate_distortion_section", "QUALITIES", "REFERENCE_FAMILY", "PSNR_BUDGET_DB",
           "DEFAULTS"]

#: The study's defaults (module docstring).
DEFAULTS = {"combine": "axes", "precisions": ["f32", "f16", "u8"], "frames": 4, "size": 64, "holdout": 0.2,
            "device": "auto"}
#: The family every BD-rate is measured against.
REFERENCE_FAMILY = "ptm"
#: Default ``[budget] psnr_db``: the held-out PSNR (dB) the cheapest model must reach.
PSNR_BUDGET_DB = 30.0
#: The quality columns: column -> (axis label, higher is better).
QUALITIES = {"flip_mean": ("mean FLIP, unseen directions", False),
             "image_psnr_db": ("image PSNR (dB), unseen directions", True),
             "heldout_psnr_db": ("held-out-light PSNR (dB), BTF space", True)}
_STYLE = {"f32": "-", "f16": "--", "u8": ":"}
_HOLDOUT_SEED = 0


def _settings(ctx: RunContext) -> dict | None:
    cfg = getattr(ctx.config, "rate_distortion", None) or {}
    if not cfg or not cfg.get("enabled", True):
        return None
    out = {**DEFAULTS, **{k: v for k, v in cfg.items() if k != "enabled"}}
    ids = list(dict.fromkeys(m.id for m in ctx.config.models if m.id != "raw"))
    out["families"] = list(cfg.get("families", ids))
    out["knobs"] = dict(cfg.get("knobs", {}))
    out["centre"] = dict(cfg.get("centre", {}))
    return out


def _points(ctx: RunContext, settings: dict) -> list[ModelSpec]:
    """Every family's operating points: the spec's knob sweeps (or ``knobs``) over the non-knob options of the
    run's first model of that family (e.g. a shorter neural schedule), each knob swept around ``centre``'s value
    (else its default), in family order."""
    specs = []
    for family in settings["families"]:
        spec = spec_of(family)
        knob_names = {o.name for o in spec.knobs}
        run_model = next((m for m in ctx.config.models if m.id == family), None)
        base = {k: v for k, v in (run_model.options if run_model else {}).items() if k not in knob_names}
        base.update(settings["centre"].get(family, {}))
        for options in sweep_options(spec, base, settings["knobs"].get(family), settings["combine"]):
            specs.append(ModelSpec(family, options))
    return specs


def _split(btf, holdout: float):
    """``(train_btf, fitted light mask, held-out light mask)`` of ``btf`` (module docstring)."""
    from btfbench.experiments.imageeval import training_data
    from btfbench.experiments.imageeval.truth import RENDERED_KINDS, truth_kind

    if truth_kind(btf) not in RENDERED_KINDS:  # measured data: the protocol's training split
        train, mask = training_data(btf)
        fitted = np.asarray(mask, bool)
        return train, fitted, ~fitted
    rng = np.random.default_rng(_HOLDOUT_SEED)
    held = np.zeros(btf.n_lights, bool)
    held[rng.choice(btf.n_lights, size=max(1, int(round(holdout * btf.n_lights))), replace=False)] = True
    return btf, ~held, held


def _point_name(spec: ModelSpec) -> str:
    """The operating point by its family and every knob's value, e.g. ``klobe(lobes=2,select=fixed)``; ``ptm``
    for a family without knobs (the fit's other options are in its cache record)."""
    knobs = ",".join(f"{o.name}={spec.options.get(o.name, o.default)}" for o in spec_of(spec.id).knobs)
    return f"{spec.id}({knobs})" if knobs else spec.id


def _image_scores(ctx: RunContext, mname: str, btf, stored, keys, labels, settings, device) -> dict:
    """Per label the protocol's summary row (``flip_mean``, ``flip_worst``, ``psnr_mean``, ...), one cached step
    per material; empty after a failure (named in the run's notes)."""
    from btfbench.experiments.imageeval import PROTOCOL, evaluate

    key = {"data_hash": btf.content_hash, "fits": keys, "labels": labels, "frames": int(settings["frames"]),
           "size": int(settings["size"]), "protocol": PROTOCOL, "device": device}

    def compute():
        result = evaluate(btf, stored, int(settings["frames"]), int(settings["size"]), labels=labels, device=device)
        return {"data_hash": btf.content_hash, "summary": result.summary.to_dict("records"),
                "timings": result.info.get("timings", {})}

    res = ctx.store.step("rate_distortion_image", key, compute, labels={"material": mname, "models": labels})
    if res.get("error"):
        ctx.notes.append(f"rate-distortion image scores of {mname} failed: {res['error']}")
        return {}
    return {r["model"]: r for r in res["value"]["summary"]}


def _material_rows(ctx: RunContext, mname: str, btf, specs, settings, device) -> list[dict]:
    train, fitted, held = _split(btf, float(settings["holdout"]))
    tag = "rate_distortion"
    prefit(ctx, [(train, spec, fitted, tag) for spec in specs])
    stored, keys, labels, rows = [], [], [], []
    for spec in specs:
        fit, key, _, _ = fit_model(ctx, mname, train, spec, light_mask=fitted, tag=tag)
        model = get_model(spec.id, **spec.options)
        n_lights = len((fit.record or {}).get("fitted_lights") or range(int(fitted.sum())))
        supported = spec_of(spec.id).precisions
        for precision in [p for p in settings["precisions"] if p in supported]:  # e.g. raw has no 8-bit form
            label = f"{_point_name(spec)}@{precision}"
            sc = score_fit(ctx, mname, btf, fit, key, label, lights=held, tag=f"{tag}-heldout", precision=precision)
            size = storage_bytes(model, btf.height, btf.width, len(fit.view_sampling), n_lights,
                                 STORAGE_OF[precision])
            stored.append(stored_fit(fit, precision))
            keys.append(dict(key, precision=precision))
            labels.append(label)
            rows.append({"material": mname, "family": spec.id, "model": _point_name(spec),
                         "precision": precision, "bytes_per_texel": size.bytes_per_texel,
                         "bytes_per_texel_256": size.per_texel_amortised[256 * 256],
                         "bytes_per_texel_1024": size.per_texel_amortised[1024 * 1024],
                         "per_texel_bytes": size.per_texel, "shared_bytes": size.shared,
                         "heldout_psnr_db": sc.get("psnr"),
                         "heldout_mean_abs_luminance_error": sc.get("mean_abs_luminance_error"),
                         "label": label})
    image = _image_scores(ctx, mname, btf, stored, keys, labels, settings, device)
    for row in rows:
        s = image.get(row["label"], {})
        row["flip_mean"] = s.get("flip_mean", np.nan)
        row["flip_worst"] = s.get("flip_worst", np.nan)
        row["image_psnr_db"] = s.get("psnr_mean", np.nan)
    return rows


def _mark_hulls(df: pd.DataFrame) -> pd.DataFrame:
    """Per material and quality, ``hull_<quality>``: on the upper convex hull of (log bytes, quality) over every
    family and precision (FLIP negated: lower is better)."""
    df = df.copy()
    for col, (_, higher) in QUALITIES.items():
        df[f"hull_{col}"] = False
        for _, idx in df.groupby("material", sort=False).groups.items():
            q = pd.to_numeric(df.loc[idx, col], errors="coerce").to_numpy(float)
            df.loc[idx, f"hull_{col}"] = rd_hull(df.loc[idx, "bytes_per_texel"].to_numpy(float), q if higher else -q)
    return df


def _bd_rates(df: pd.DataFrame) -> pd.DataFrame:
    """Per material and family, the Bjontegaard delta rate against :data:`REFERENCE_FAMILY` in percent (bytes at
    equal PSNR over the range both cover; all the family's points, every precision, reduced to their Pareto
    points), at the material's size and at 1024 x 1024, for the held-out and the image PSNR.
    ``family_heldout_psnr_range_db`` / ``ptm_heldout_psnr_range_db``: the held-out PSNR range of each curve's
    Pareto points at the material's size (:func:`pareto_range`), the ranges the BD-rate needs to overlap."""
    rows = []
    for mname, sub in df.groupby("material", sort=False):
        ref = sub[sub["family"] == REFERENCE_FAMILY]
        if not len(ref):
            continue
        for family, fam in sub.groupby("family", sort=False):
            if family == REFERENCE_FAMILY:
                continue
            row = {"material": mname, "family": family, "points": len(fam)}
            for q in ("heldout_psnr_db", "image_psnr_db"):
                for bytes_col, suffix in (("bytes_per_texel", ""), ("bytes_per_texel_1024", "_1024")):
                    row[f"bd_rate_{q.removesuffix('_db')}{suffix}_pct"] = bd_rate(
                        ref[bytes_col].to_numpy(float), ref[q].to_numpy(float),
                        fam[bytes_col].to_numpy(float), fam[q].to_numpy(float))
            fq = fam["heldout_psnr_db"].to_numpy(float)
            rq = ref["heldout_psnr_db"].to_numpy(float)
            # Where the PSNR ranges do not overlap (a family whose smallest point already beats PTM), the
            # Bjontegaard rate is undefined; the bytes of the family's cheapest point that reaches PTM's best
            # held-out PSNR, against PTM's cheapest point there, still say who is cheaper.
            best = np.nanmax(rq)
            ptm_bytes = float(ref.loc[rq >= best, "bytes_per_texel"].min())
            reach = fam.loc[fq >= best, "bytes_per_texel"]
            row["bytes_to_reach_ptm_pct"] = 100.0 * (float(reach.min()) / ptm_bytes - 1.0) if len(reach) else np.nan
            # The held-out PSNR ranges the BD-rate compares: those of each curve's Pareto points.
            for who, curve in (("family", fam), ("ptm", ref)):
                lo, hi = pareto_range(curve["bytes_per_texel"].to_numpy(float),
                                      curve["heldout_psnr_db"].to_numpy(float))
                row[f"{who}_heldout_psnr_range_db"] = f"{lo:.2f}..{hi:.2f}"
            rows.append(row)
    return pd.DataFrame(rows)


def _budget_choice(df: pd.DataFrame, flip_budget: float, psnr_budget: float) -> pd.DataFrame:
    """Per material and budget, the cheapest hull point that meets it (and the cheapest point of all that does,
    when that one lies below the hull)."""
    crits = [("flip_mean", f"flip_mean <= {flip_budget:g}", lambda q: q <= flip_budget),
             ("image_psnr_db", f"image_psnr_db >= {psnr_budget:g}", lambda q: q >= psnr_budget),
             ("heldout_psnr_db", f"heldout_psnr_db >= {psnr_budget:g}", lambda q: q >= psnr_budget)]
    rows = []
    for mname, sub in df.groupby("material", sort=False):
        sub = sub.sort_values("bytes_per_texel", kind="stable")
        for col, text, meets in crits:
            q = pd.to_numeric(sub[col], errors="coerce")
            ok = sub[meets(q).fillna(False).to_numpy(bool)]
            hull = ok[ok[f"hull_{col}"]]
            best = hull.iloc[0] if len(hull) else None
            cheapest = ok.iloc[0] if len(ok) else None
            rows.append({"material": mname, "criterion": text,
                         "hull_choice": None if best is None else f"{best['model']}@{best['precision']}",
                         "bytes_per_texel": np.nan if best is None else best["bytes_per_texel"],
                         "quality": np.nan if best is None else best[col],
                         "cheapest_any": None if cheapest is None
                         else f"{cheapest['model']}@{cheapest['precision']}",
                         "cheapest_any_bytes_per_texel": np.nan if cheapest is None else cheapest["bytes_per_texel"]})
    return pd.DataFrame(rows)


def _figure(ctx: RunContext, mname: str, sub: pd.DataFrame) -> None:
    """``rd_<material>.png``: per quality a panel, bytes per texel (log) against it; every family and precision
    a line through its Pareto points (its other points as faint markers), the hull over all of them in black."""
    panels = [c for c in QUALITIES if np.isfinite(pd.to_numeric(sub[c], errors="coerce")).any()]
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.0), squeeze=False)
    families = list(dict.fromkeys(sub["family"]))
    colours = {f: plt.get_cmap("tab10")(i % 10) for i, f in enumerate(families)}
    for ax, col in zip(axes[0], panels):
        label, higher = QUALITIES[col]
        for (family, precision), g in sub.groupby(["family", "precision"], sort=False):
            x = g["bytes_per_texel"].to_numpy(float)
            y = pd.to_numeric(g[col], errors="coerce").to_numpy(float)
            front = pareto_mask(x, y if higher else -y)
            order = np.argsort(x[front])
            ax.plot(x[front][order], y[front][order], _STYLE.get(precision, "-"), color=colours[family], marker="o",
                    ms=4, lw=1.3, label=f"{family} {precision}")
            ax.scatter(x[~front], y[~front], s=10, color=colours[family], alpha=0.35)
        hull = sub[sub[f"hull_{col}"]].sort_values("bytes_per_texel")
        ax.plot(hull["bytes_per_texel"], hull[col], color="black", lw=0.9, ls=(0, (4, 2)), marker="*", ms=9,
                mfc="none", label="hull")
        ax.set_xscale("log")
        ax.set_xlabel("bytes per texel (shared part amortised)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.25)
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 8), fontsize=7, frameon=False)
    fig.suptitle(f"{mname}: rate-distortion (solid f32, dashed f16, dotted u8; stars: the hull)", fontsize=9)
    fig.tight_layout(rect=(0, 0.06 * (1 + (len(names) - 1) // 8), 1, 1))
    path = ctx.out / f"rd_{mname}.png"
    save_figure(fig, path)
    ctx.add_figure("rate_distortion", path)


def rate_distortion(ctx: RunContext) -> RateDistortionResult:
    """The rate-distortion study of the run (module docstring)."""
    settings = _settings(ctx)
    if settings is None:
        return RateDistortionResult(table=None, bd_rate=None, budget=None,
                                    note="not configured (no [rate_distortion] section)")
    device = _device(settings["device"])
    specs = _points(ctx, settings)
    rows = []
    for mname, full in ctx.materials.items():
        if settings.get("materials") and mname not in settings["materials"]:
            continue
        btf = crop(full, int(settings["texels"])) if settings.get("texels") else full
        rows += _material_rows(ctx, mname, btf, specs, settings, device)
    if not rows:
        return RateDistortionResult(table=pd.DataFrame(), bd_rate=pd.DataFrame(), budget=pd.DataFrame(),
                                    note="no material was studied")
    df = _mark_hulls(pd.DataFrame(rows).drop(columns=["label"]))
    budget_cfg = ctx.config.budget
    flip_budget = float(budget_cfg.get("flip", FLIP_BUDGET))
    psnr_budget = float(budget_cfg.get("psnr_db", PSNR_BUDGET_DB))
    bd = _bd_rates(df)
    choice = _budget_choice(df, flip_budget, psnr_budget)
    write_table(df, ctx.out, "rd", floatfmt=".4g", latex=False)
    if len(bd):
        write_table(bd, ctx.out, "rd_bd_rate", floatfmt=".4g", latex=False)
    write_table(choice, ctx.out, "rd_budget", floatfmt=".4g", latex=False)
    for mname, sub in df.groupby("material", sort=False):
        _figure(ctx, mname, sub)
    return RateDistortionResult(table=df, bd_rate=bd, budget=choice, note=None, device=device,
                                frames=int(settings["frames"]), size=int(settings["size"]),
                                holdout=float(settings["holdout"]), precisions=list(settings["precisions"]),
                                flip_budget=flip_budget, psnr_budget=psnr_budget)


# --- the report section ----------------------------------------------------------------------------------

def _findings(r: RateDistortionResult) -> list[str]:
    """Per material: the hull's families, the cheapest point within each budget, each family's BD-rate."""
    out = []
    for mname, sub in r.table.groupby("material", sort=False):
        hull = sub[sub["hull_heldout_psnr_db"]].sort_values("bytes_per_texel")
        text = (f"**{mname}.** On the held-out-PSNR hull, cheapest first: "
                + ", ".join(f"{h.model}@{h.precision} ({_f(h.bytes_per_texel, '.4g')} B, "
                            f"{_f(h.heldout_psnr_db, '.1f')} dB)" for h in hull.itertuples()) + ".")
        picks = r.budget[r.budget["material"] == mname]
        parts = [f"{p.criterion}: {p.hull_choice} ({_f(p.bytes_per_texel, '.4g')} B/texel)"
                 if isinstance(p.hull_choice, str) else f"{p.criterion}: no operating point meets it"
                 for p in picks.itertuples()]
        if parts:
            text += " The cheapest model this scene needs, from the hull: " + "; ".join(parts) + "."
        bd = r.bd_rate[r.bd_rate["material"] == mname] if r.bd_rate is not None and len(r.bd_rate) else []
        if len(bd):
            text += (" BD-rate against PTM at equal held-out PSNR: "
                     + ", ".join(f"{b.family} {_f(b.bd_rate_heldout_psnr_pct, '+.0f')} %" if np.isfinite(
                         b.bd_rate_heldout_psnr_pct) else f"{b.family} n/a (no common PSNR range: "
                         f"{b.family_heldout_psnr_range_db} dB vs PTM's {b.ptm_heldout_psnr_range_db})"
                         for b in bd.itertuples()) + ".")
        if len(bd):
            text += (" Bytes of each family's cheapest point reaching PTM's best held-out PSNR, against PTM's: "
                     + ", ".join(f"{b.family} {_f(b.bytes_to_reach_ptm_pct, '+.0f')} %" if np.isfinite(
                         b.bytes_to_reach_ptm_pct) else f"{b.family} never reaches it" for b in bd.itertuples())
                     + ".")
        out.append(text)
    return out


def rate_distortion_section(ctx: RunContext) -> str:
    """``## Rate-distortion``: the protocol in one paragraph, the hull points, BD-rates, budget picks, charts."""
    r = getattr(ctx.results, "rate_distortion", None)
    if r is None or r.table is None:
        return ""
    lines = ["## Rate-distortion: bytes per texel against quality", ""]
    if not len(r.table):
        return "\n".join(lines + ["No material was studied (see the notes).", ""])
    n_points = r.table.groupby("material", sort=False).size()
    lines += [f"Every family over its size knobs (the model specs' sweeps unless the config names values) and "
              f"storage precisions ({', '.join(r.precisions)}: the texture values rounded to half or quantised to "
              "8 bits with a scale and offset per parameter channel, so the scores are of what the shader reads); "
              f"{int(n_points.iloc[0])} rows (operating points x precisions) per material. "
              f"Each fit leaves lights out: a seeded {int(round(100 * r.holdout))} % on synthetic materials, the "
              "evaluation protocol's held-out views and lights on measured-like ones. Quality: the image-space "
              f"evaluation's mean FLIP and PSNR over {r.frames} frames of {r.size}x{r.size} pixels at unseen "
              f"directions ({'OpenGL' if r.device == 'gl' else 'CPU reference'} renderer) and the luminance PSNR "
              "over the held-out lights in BTF space. Bytes per texel: per-texel parameters plus the shared part "
              "(bases, decoders, per-view tables, quantisation tables) amortised over the material's texels; "
              "`rd.csv` also gives the figure for 256x256 and 1024x1024 textures. The hull is the upper convex "
              "hull of (log bytes, quality) over every family and precision; BD-rate (Bjontegaard, PCHIP) is the "
              "mean bytes difference against PTM at equal PSNR over the PSNR range both cover (negative: fewer "
              "bytes; n/a where the ranges do not overlap; the `*_psnr_range_db` columns give the held-out PSNR "
              "range of each curve's Pareto points, the points the BD-rate compares); `bytes_to_reach_ptm_pct`: "
              "the bytes of the family's cheapest point at or above PTM's best held-out PSNR against PTM's "
              "cheapest point there.", ""]
    hull_cols = [f"hull_{c}" for c in QUALITIES]
    on_hull = r.table[r.table[hull_cols].any(axis=1)]
    show = on_hull[["material", "model", "precision", "bytes_per_texel", "bytes_per_texel_1024", "flip_mean",
                    "image_psnr_db", "heldout_psnr_db"] + hull_cols]
    lines += ["Operating points on a hull (every point in `rd.csv`):", "", show.to_markdown(index=False,
                                                                                             floatfmt=".4g"), ""]
    if r.bd_rate is not None and len(r.bd_rate):
        lines += ["BD-rate per family against PTM (percent bytes at equal PSNR; `_1024`: bytes at 1024x1024):", "",
                  r.bd_rate.to_markdown(index=False, floatfmt=".4g"), ""]
    lines += [f"The cheapest model a scene needs, picked from the hull at a FLIP budget of {r.flip_budget:g} and "
              f"a PSNR budget of {r.psnr_budget:g} dB (`[budget] flip`, `psnr_db`); `cheapest_any` is the cheapest "
              "point of all that meets it, where it lies below the hull:", "",
              r.budget.to_markdown(index=False, floatfmt=".4g"), ""]
    lines += _findings(r) + [""]
    lines += [f"![{p}]({p})" for p in ctx.figures.get("rate_distortion", [])] + [""]
    return "\n".join(lines)
