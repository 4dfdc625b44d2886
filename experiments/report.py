"""``REPORT.md``: the tables and figures of a run with one paragraph per finding, written from its numbers.

Every number in the report comes from the run's context (measured in this run or loaded from its cache);
wall-clock timings are the only values expected to change between reruns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from btfbench.data.files import atomic_write_text
from btfbench.experiments.context import RunContext
from btfbench.experiments.image_eval_study import image_eval_section
from btfbench.experiments.neural_training import neural_training_section
from btfbench.experiments.rd_study import rate_distortion_section
from btfbench.experiments.pathtraced_study import pathtraced_section
from btfbench.experiments.stages import stage_table
from btfbench.experiments.step_results import Table1Result
from btfbench.data.quality import OUTLIER_RATIO, OUTLIER_Z
from btfbench.experiments.studies import COLLAPSE_DB, LOBE_TOLERANCE_DB, TAIL_GUARD, lobe_criterion
from btfbench.experiments.tables import PAPER_TABLE1, REFERENCE_MODEL
from btfbench.fitting.options import GENERIC_LM
from btfbench.models.registry import SPECS

__all__ = ["SECTIONS", "render_report", "write_report"]


def _f(x, fmt=".4f"):
    try:
        if x is None or (isinstance(x, float) and np.isnan(x)):
            return "n/a"
        return format(float(x), fmt)
    except (TypeError, ValueError):
        return str(x)


def _md(df: pd.DataFrame | None, floatfmt=".4g") -> str:
    if df is None or len(df) == 0:
        return "_(no rows)_"
    return df.to_markdown(index=False, floatfmt=floatfmt)


def _figs(ctx, section: str) -> str:
    return "\n".join(f"![{p}]({p})" for p in ctx.figures.get(section, []))


def _table1_findings(t1: Table1Result) -> list[str]:
    df = t1.entries
    out = []
    for mname, sub in df.groupby("material", sort=False):
        err = dict(zip(sub["model"], sub["mean_abs_luminance_error"]))
        k2, ptm, laf = err.get("klobe(lobes=2)"), err.get("ptm"), err.get("lafortune(lobes=2)")
        if None in (k2, ptm, laf):
            continue
        order = k2 < ptm < laf
        text = (f"**{mname}.** klobe(k=2) reaches a mean luminance error of {_f(k2)}, PTM {_f(ptm)} and "
                f"Lafortune (2 lobes) {_f(laf)}: klobe is {_f(ptm / k2, '.2f')}x lower than PTM and "
                f"{_f(laf / k2, '.2f')}x lower than Lafortune. The paper's ordering klobe < PTM < Lafortune "
                f"{'holds' if order else 'does NOT hold'} on this material.")
        pname = sub["paper_material"].iloc[0] if "paper_material" in sub else mname
        paper = PAPER_TABLE1.get(pname)
        if paper:
            text += (f" The paper measured {_f(paper['klobe(lobes=2)'])} / {_f(paper['ptm'])} / "
                     f"{_f(paper['lafortune(lobes=2)'])} on the real Bonn {pname} BTF (ratios "
                     f"{_f(paper['ptm'] / paper['klobe(lobes=2)'], '.2f')}x and "
                     f"{_f(paper['lafortune(lobes=2)'] / paper['klobe(lobes=2)'], '.2f')}x); our material is a "
                     f"synthetic stand-in, so only orderings and ratios are comparable, not absolute values.")
        # the paper's fixed k only (klobe(lobes=K)); a per-field choice (select=cv) or other options are not a k
        ks = sorted((int(m[len("klobe(lobes="):-1]), e) for m, e in err.items()
                    if m.startswith("klobe(lobes=") and m.endswith(")") and m[len("klobe(lobes="):-1].isdigit())
        if len(ks) > 1:
            mono = all(b[1] <= a[1] + 1e-9 for a, b in zip(ks, ks[1:]))
            text += (" klobe error by lobe count: " + ", ".join(f"k={k}: {_f(e)}" for k, e in ks)
                     + (" (never worse with more lobes)." if mono else " (NOT monotone: more lobes fit worse "
                        "somewhere, see the stability table)."))
        out.append(text)
    return out


def _measured_findings(side: pd.DataFrame) -> list[str]:
    """One sentence per material of the clean-vs-measured table: the ratios to klobe on each and the paper's."""
    out = []
    ratio_cols = [c for c in side.columns if c.endswith(f" / {REFERENCE_MODEL} clean")]
    for r in side.to_dict("records"):
        parts = []
        for col in ratio_cols:
            model = col.split(" / ")[0]
            stem = f"{model} / {REFERENCE_MODEL}"
            parts.append(f"{model}/klobe {_f(r[f'{stem} clean'], '.2f')}x clean, "
                         f"{_f(r[f'{stem} measured-like'], '.2f')}x measured-like, "
                         f"{_f(r[f'{stem} paper'], '.2f')}x in the paper")
        k_clean, k_meas = r.get(f"{REFERENCE_MODEL} clean"), r.get(f"{REFERENCE_MODEL} measured-like")
        k_paper = r.get(f"{REFERENCE_MODEL} paper")
        out.append(f"**{r['material']} (clean vs measured-like).** klobe(k=2) mean |dY| {_f(k_clean)} clean, "
                   f"{_f(k_meas)} measured-like, {_f(k_paper)} in the paper; " + "; ".join(parts) + ".")
    return out


def _command(ctx: RunContext) -> str:
    cfg = ctx.config
    name = cfg.source.stem if cfg.source else cfg.name
    cmd = f"btfbench run {name}" + (" --quick" if ctx.quick else "")
    if getattr(ctx, "materials_filter", None):
        cmd += " --materials " + ",".join(ctx.materials_filter)
    default = Path("results") / (cfg.name + ("-quick" if ctx.quick and not cfg.name.endswith("quick") else ""))
    try:
        out = ctx.out.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        out = ctx.out
    return cmd if Path(out) == default else f"{cmd} --out {out.as_posix()}"


def _lm_text(prefs: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in {**GENERIC_LM, **prefs}.items())


def _header(ctx: RunContext) -> str:
    """Title, description, materials and models, the fit and LM settings, the command that regenerates it."""
    cfg = ctx.config
    lines = [f"# btfbench report: {cfg.name}", ""]
    if cfg.description:
        lines += [cfg.description, ""]
    mats = ", ".join(f"{n} ({b.height}x{b.width} texels, {b.n_views} views x {b.n_lights} lights)"
                     for n, b in ctx.materials.items())
    fit_cfg = ", ".join(f"{k} = {v}" for k, v in sorted(dict(cfg.fit).items()))
    own = "; ".join(f"{mid}: {_lm_text(spec.lm_defaults)}" for mid, spec in sorted(SPECS.items()) if spec.lm_defaults)
    lines += [f"Materials: {mats}. Models: {', '.join(m.label for m in cfg.models)}.", "",
              f"Fit settings (`[fit]`): {fit_cfg or 'the defaults'}. LM settings left unset are each model's own "
              f"({own}; the others: {_lm_text({})}); every fit record in the cache states the values used.", "",
              "Regenerate with `" + _command(ctx) + "`; only wall-clock timings change between reruns.", ""]
    return "\n".join(lines)


def _table1_section(ctx: RunContext) -> str:
    """Table 1 (the paper's layout and all models), its findings and the clean-vs-measured comparison."""
    lines = ["## Table 1: average luminance difference between data and model", ""]
    t1 = ctx.results.table1
    if t1 is not None:
        lines += [_md(t1.paper_layout, ".5f"), "", "All models (memory per texel in bytes, float32; fit time "
                  "in seconds on this machine; the tail of |dY| over the same samples as the mean: its 99th "
                  "percentile, its maximum and the fraction of samples above 0.1):", "", _md(t1.all, ".5g"), ""]
        lines += _table1_findings(t1)
        lines += [""]
        if t1.clean_vs_measured is not None:
            lines += ["### Clean and measured-like captures side by side", "",
                      "A measured-like capture is the clean rendering after what a gonioreflectometer adds "
                      "(`btfbench.data.synthetic.measured`, each step's source in its docstring): per-view "
                      "sub-texel registration error, Poisson shot and Gaussian read noise, clipped highlights and "
                      "8-bit sRGB JPEG; models are fitted to and scored against the capture itself, as the paper "
                      "scored against its measured data.", "", _md(t1.clean_vs_measured, ".4g"), ""]
            lines += _measured_findings(t1.clean_vs_measured) + [""]
    return "\n".join(lines)


def _figure3_section(ctx: RunContext) -> str:
    """Figure 3: one biquadratic per reflectance field against one per light field."""
    if ctx.results.figure3 is None:
        return ""
    df = ctx.results.figure3.table
    lines = ["## Figure 3: BTF asymmetry (reflectance fields vs light fields)", "", _figs(ctx, "figure3"), "",
             _md(df.drop(columns=["texel"]), ".4f"), ""]
    wins = [(r.material, r.ptm_per_reflectance_field, r.ptm_per_light_field) for r in df.itertuples()]
    txt = "; ".join(f"{m}: {_f(a)} per reflectance field vs {_f(b)} per light field "
                    f"({_f(b / a, '.2f')}x)" for m, a, b in wins)
    better = all(a < b for _, a, b in wins)
    disc = "; ".join(f"{r.material}: E_v {_f(r.discontinuity_E_v, '.3f')} vs E_l {_f(r.discontinuity_E_l, '.3f')}"
                     for r in df.itertuples())
    lines += [f"The same biquadratic fitted per 4D slice: {txt}. Fitting reflectance fields is "
              f"{'better on every material' if better else 'not better on every material'}, the paper's "
              f"reason (section 4.1) for choosing them. Ring discontinuity of the energy series "
              f"(mean relative jump between azimuthal neighbours): {disc}.", ""]
    return "\n".join(lines)


def _figure4_section(ctx: RunContext) -> str:
    """Figure 4: original, klobe and PTM images per view, and their errors from overhead to grazing."""
    if ctx.results.figure4 is None:
        return ""
    df = ctx.results.figure4.summary
    lines = ["## Figure 4: original, klobe (k=2) and PTM per view", "", _figs(ctx, "figure4"), ""]
    if len(df):
        piv = df.pivot_table(index=["material", "view_theta"], columns="model",
                             values="mean_abs_luminance_error").reset_index()
        lines += [_md(piv, ".4f"), ""]
        g = df.groupby(["model", "view_theta"])["mean_abs_luminance_error"].mean()
        parts = []
        for model in df["model"].unique():
            thetas = sorted(df["view_theta"].unique())
            parts.append(f"{model}: " + " -> ".join(f"{_f(g[(model, t)])} (theta_v={t})" for t in thetas))
        lines += ["Mean |dY| of the shown images averaged over materials, overhead to grazing: "
                  + "; ".join(parts) + ".", ""]
    return "\n".join(lines)


def _figure5_section(ctx: RunContext) -> str:
    """Figure 5: one texel's measured light samples over the fitted hemisphere."""
    if "figure5" not in ctx.figures:
        return ""
    return "\n".join(["## Figure 5: one texel's reflectance field", "", _figs(ctx, "figure5"), "",
                      "Measured light samples (dots) over the fitted hemisphere (maps) and the phi = 0/180 slice.", ""])


def _renders_section(ctx: RunContext) -> str:
    """The scenes rendered through the shared view-interpolation shader, with their table."""
    r = ctx.results.renders
    if r is None:
        return ""
    lines = ["## Renders through the shared view-interpolation shader", "", _figs(ctx, "renders"), "", r.text, ""]
    if r.table is not None:
        lines += [_md(r.table, ".4g"), ""]
    return "\n".join(lines)


def _pareto_section(ctx: RunContext) -> str:
    """Speed and memory against accuracy, with the Pareto-optimal models per material."""
    if "pareto" not in ctx.figures:
        return ""
    lines = ["## Speed and memory vs accuracy", "", _figs(ctx, "pareto"), ""]
    pf = ctx.results.pareto.table if ctx.results.pareto is not None else None
    if pf is not None and len(pf):
        for err, what in (("mean_abs_luminance_error", "error"), ("flip_mean", "mean FLIP in image space")):
            sel = pf[(pf["pareto"]) & (pf["axis"] == "fit_seconds") & (pf.get("error", err) == err)]
            if len(sel):
                front = sel.groupby("material", sort=False)["model"].apply(list)
                lines += [f"Pareto-optimal (fit time vs {what}): " + "; ".join(f"{m}: {', '.join(v)}"
                                                                               for m, v in front.items()) + ".", ""]
    return "\n".join(lines)


def _view_holdout_section(ctx: RunContext) -> str:
    """Held-out views: fitted on every other azimuth, scored at the interpolated ones."""
    vh = ctx.results.view_holdout.table if ctx.results.view_holdout is not None else None
    if vh is None or not len(vh):
        return ""
    return "\n".join(["## Held-out views: what a rendered frame contains", "",
                      "Each model fitted on every other azimuth of each view ring (the poles kept) of a centred crop, "
                      "and scored at the views it never saw, reconstructed from the fitted views by the shader's "
                      "4-nearest view weights (all lights). The `raw` row interpolates the measured data of the fitted "
                      "views the same way: the floor of view interpolation.", "",
                      _md(vh, ".4g"), ""])


def _stability_section(ctx: RunContext) -> str:
    """Where each method fails: full-size convergence and float16 renders, then noise, grazing views and sparse
    lights on a crop."""
    st = ctx.results.stability
    if st is None:
        return ""
    conv, cdf = st.convergence, st.crop
    lines = ["## Stability: where each method fails", "",
             "### Full-size fits: convergence, non-finite values, float16 renders", "",
             "The Table 1 fits at full size: LM non-convergence rate, non-finite parameters, fallback texels, "
             "float16 render failures per scene (as in the render table) and the full-size score's maximum "
             "|dY|, fraction of samples above 0.1 and non-finite predictions.", "",
             _md(conv, ".4g"), ""]
    if len(conv):
        worst_nc = conv.sort_values("lm_nonconvergence_rate", ascending=False).iloc[0]
        lines += [f"Non-finite parameters over all full-size fits: {int(conv['nonfinite_params'].sum())}. "
                  f"Highest LM non-convergence: {worst_nc['model']} on {worst_nc['material']} "
                  f"({_f(worst_nc['lm_nonconvergence_rate'], '.3f')}).", ""]
    lines += [f"### On a centred {st.texels}x{st.texels} crop: noise, grazing angles, sparse lights", "",
              f"Refitted on a centred {st.texels}x{st.texels} crop of each material; noise is additive "
              f"Gaussian (sigma = {', '.join(map(str, st.noise))}, seeded), scored against the clean crop "
              f"(mean and p99 of |dY|); the sparse fit uses {st.sparse} random lights and is scored on all of "
              "them. These errors are of the crop, not comparable with Table 1's full-size values.", "",
              _md(cdf, ".4g"), ""]
    if len(cdf):
        hi = max(st.noise)
        growth = (cdf[f"error_noise_{hi:g}"] / cdf["error_noise_0"]).to_numpy()
        lines += [f"Error growth from sigma 0 to {hi:g}: {_f(np.nanmin(growth), '.2f')}x to "
                  f"{_f(np.nanmax(growth), '.2f')}x. Grazing views (theta_v = 75) vs overhead: "
                  + "; ".join(f"{r.material}/{r.model}: {_f(r.error_view_theta75)} vs {_f(r.error_view_theta0)}"
                              for r in cdf.itertuples()) + ".", ""]
    return "\n".join(lines)


def _adaptive_text(adaptive: pd.DataFrame) -> str:
    """Per material: adaptive k's bytes per texel against the cheapest fixed k meeting the budget."""
    return ("Adaptive k against the cheapest fixed k whose mean error meets the budget (the largest k "
            "where none does); the adaptive choice also keeps every texel within the budget where some "
            "k can, a fixed k only the mean: " + "; ".join(
                f"{r.material}: fixed k = {r.fixed_k} "
                f"({'meets' if r.fixed_k_meets_budget else 'does NOT meet'} the budget: mean "
                f"{_f(r.mean_error_fixed)}, {r.texels_over_budget_fixed} texels over, "
                f"{_f(r.bytes_per_texel_fixed, '.0f')} B/texel) vs adaptive "
                f"{_f(r.bytes_per_texel_adaptive, '.0f')} B/texel ({r.texels_over_budget} texels over): "
                f"{_f(r.saving_vs_fixed, '.2f')}x" for r in adaptive.itertuples()) + ".")


def _budget_section(ctx: RunContext) -> str:
    """The cheapest model meeting the error budgets: per material, per texel (adaptive k) and per scene."""
    b = ctx.results.budget
    if b is None:
        return ""
    flip = ("" if b.flip_budget is None else f", mean FLIP of the image-space evaluation's frames <= "
            f"{b.flip_budget:g}")
    lines = ["## The cheapest model a scene needs", "",
             f"Budgets: mean luminance error <= {b.luminance_budget:g}, mean Delta E 2000 <= "
             f"{b.delta_e_budget:g}{flip}.", "", _md(b.choice, ".4g"), ""]
    if len(b.adaptive):
        lines += ["Per-texel adaptive klobe (smallest k meeting the luminance budget per texel):", "",
                  _md(b.adaptive, ".4g"), ""]
        lines += [_adaptive_text(b.adaptive), ""]
    if len(b.scene):
        lines += ["Scene-driven choice (rendered image vs the raw rendering of the same scene):", "",
                  _md(b.scene, ".4g"), ""]
    return "\n".join(lines)


def _rejected_text(df: pd.DataFrame) -> str:
    """The captures' images rejected as failed lights, or that none was."""
    rejected = df.drop_duplicates("capture")
    rejected = rejected[rejected["rejected_images"] != "-"]
    if not len(rejected):
        return "No image was rejected as a failed light."
    return ("Images whose light failed are neither fitted nor scored (`btfbench.data.quality`: "
            f"mean luminance below {OUTLIER_RATIO:g}x a robust biquadratic fit over the light "
            f"directions and a robust z-score below -{OUTLIER_Z:g}; only darkening is flagged, "
            "since highlights are reflectance): "
            + "; ".join(f"{r.capture}: {r.rejected_images}" for r in rejected.itertuples()) + ".")


def _lobe_criterion_lines(df: pd.DataFrame) -> list[str]:
    """Per klobe variant: on how many captures more lobes keep k = 1's and PTM's held-out accuracy."""
    crit = lobe_criterion(df)
    if not len(crit):
        return []
    kept = crit.groupby("model", sort=False).agg(captures=("capture", "size"),
                                                  keeps_k1=("keeps_k1", "sum"),
                                                  reaches_ptm=("reaches_ptm", "sum")).reset_index()
    return [f"More lobes must not cost held-out accuracy: per klobe variant, the captures on which "
            f"its held-out PSNR is at least k = 1's minus {LOBE_TOLERANCE_DB:g} dB (`keeps_k1`) "
            "and at least PTM's (`reaches_ptm`):", "", _md(kept, ".4g"), "",
            _md(crit, ".4g"), ""]


def _best_model_lines(df: pd.DataFrame) -> list[str]:
    """The robust best-model rule, the best model per capture and the models flagged as collapsed."""
    lines = [f"Best model, by a stated robust rule: the highest held-out PSNR (the lowest RMSE) among the "
             f"models whose held-out PSNR lies no more than {COLLAPSE_DB:g} dB below the simplest model's "
             f"(the fewest stored floats per texel on that capture) and whose held-out p99 |dY| is at most "
             f"{TAIL_GUARD:g}x the capture's smallest. The mean |dY| alone is not used: it rewards a fit "
             "that is exact on most held-out samples and far off on a few.", ""]
    best = df[df["robust_best"]]
    mean_best = df.loc[df.groupby("capture", sort=False)["heldout_mean_abs_luminance_error"].idxmin()]
    by_mean = dict(zip(mean_best["capture"], mean_best["model"]))
    lines += ["Best held-out model per capture: " + "; ".join(
        f"{r.capture}: {r.model} ({_f(r.heldout_psnr_db, '.1f')} dB, p99 "
        f"{_f(r.heldout_p99_abs_luminance_error)}; simplest: {r.simplest_model}"
        + (f"; by mean |dY| alone: {by_mean[r.capture]}" if by_mean[r.capture] != r.model else "") + ")"
        for r in best.itertuples()) + ".", ""]
    flagged = df[df["collapsed"]]
    lines += [(f"Flagged: held-out PSNR more than {COLLAPSE_DB:g} dB below the simplest model's: "
               + "; ".join(f"{r.capture}: {r.model} {_f(r.heldout_psnr_db, '.1f')} dB "
                           f"({_f(r.psnr_drop_vs_simplest_db, '.1f')} dB below {r.simplest_model})"
                           for r in flagged.itertuples()) + ".") if len(flagged) else
              f"No model's held-out PSNR lies more than {COLLAPSE_DB:g} dB below the simplest model's.", ""]
    return lines


def _real_data_section(ctx: RunContext) -> str:
    """Real RTI captures with held-out lights: the scores, rejected images, the lobe criterion, the best model."""
    rd = ctx.results.real_data
    if rd is None:
        return ""
    lines = ["## Real RTI captures with held-out lights", ""]
    if rd.table is None:
        return "\n".join(lines + [rd.note or "skipped", ""])
    df = rd.table
    lines += [f"Each capture downsampled to at most {rd.max_size} px; {int(rd.holdout * 100)} % of "
              "its lights held out and scored (mean, p99 and maximum of |dY| and the fraction above 0.1 "
              "over the held-out lights only).", "", _md(df, ".4g"), ""]
    if "rejected_images" in df:
        lines += [_rejected_text(df), ""]
    lines += _lobe_criterion_lines(df)
    lines += _best_model_lines(df)
    return "\n".join(lines)


def _synthesis_section(ctx: RunContext) -> str:
    """Memory reduction by BTF texture synthesis: memory and quality tables."""
    sy = ctx.results.synthesis
    if sy is None:
        return ""
    return "\n".join(["## Memory reduction by BTF texture synthesis", "", _figs(ctx, "synthesis"), "",
                      _md(sy.memory, ".4g"), "", _md(sy.quality, ".4g"), "", sy.text, ""])


def _notes_section(ctx: RunContext) -> str:
    """The run's notes (skipped steps, substitutions), one quoted line each."""
    return "\n".join(line for note in ctx.notes for line in (f"> {note}", ""))


def _stages_section(ctx: RunContext) -> str:
    """The time and peak memory of every stage of the run, with a total row (:mod:`btfbench.experiments.stages`)."""
    clock = ctx.clock
    if not clock.times:
        return ""
    df = stage_table(clock.times, ctx.results.total_seconds)
    where = ("each step's peak in the worker process that ran it" if clock.workers
             else "the peak resident set of this process during the stage")
    how = "" if clock.per_stage else (" (this OS gives no per-stage peak: each figure is the process's peak up to "
                                      "the stage's end)")
    text = (f"Wall time of every stage in seconds (fits and scores summed over their steps) and peak memory in GiB: "
            f"{where}{how}, memory-mapped data counted only while a slice of it is being read.  The total row is "
            f"the run's wall time before this report was written and the largest peak of all stages.")
    return "\n".join(["## Time and memory per stage", "", text, "",
                      _md(df, ".3g"), ""])


#: The report's sections in order: each renderer takes the run context and returns its markdown ("" when the
#: section did not run). A section is one renderer added here.
SECTIONS = (_header, _table1_section, pathtraced_section, _figure3_section, _figure4_section, _figure5_section,
            neural_training_section, _renders_section, image_eval_section,
            _pareto_section, _view_holdout_section, _stability_section, _budget_section,
            rate_distortion_section, _real_data_section,
            _synthesis_section, _notes_section, _stages_section)


def render_report(ctx: RunContext) -> str:
    """The text of ``REPORT.md``: the :data:`SECTIONS` that have content, one after the other."""
    parts = [text if text.endswith("\n") else text + "\n" for text in (render(ctx) for render in SECTIONS) if text]
    return "\n".join(parts).rstrip() + "\n"


def write_report(ctx: RunContext) -> None:
    """``REPORT.md`` from the typed step results in ``ctx.results`` (sections that did not run are left out)."""
    atomic_write_text(ctx.out / "REPORT.md", render_report(ctx))
