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
from btfbench.experiments.step_results import Table1Result
from btfbench.experiments.tables import PAPER_TABLE1
from btfbench.fitting.options import GENERIC_LM

__all__ = ["write_report"]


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
        paper = PAPER_TABLE1.get(mname)
        if paper:
            text += (f" The paper measured {_f(paper['klobe(lobes=2)'])} / {_f(paper['ptm'])} / "
                     f"{_f(paper['lafortune(lobes=2)'])} on the real Bonn {mname} BTF (ratios "
                     f"{_f(paper['ptm'] / paper['klobe(lobes=2)'], '.2f')}x and "
                     f"{_f(paper['lafortune(lobes=2)'] / paper['klobe(lobes=2)'], '.2f')}x); our material is a "
                     f"synthetic stand-in, so only orderings and ratios are comparable, not absolute values.")
        ks = sorted((int(m.split("=")[1].rstrip(")")), e) for m, e in err.items() if m.startswith("klobe(lobes="))
        if len(ks) > 1:
            mono = all(b[1] <= a[1] + 1e-9 for a, b in zip(ks, ks[1:]))
            text += (" klobe error by lobe count: " + ", ".join(f"k={k}: {_f(e)}" for k, e in ks)
                     + (" (never worse with more lobes)." if mono else " (NOT monotone: more lobes fit worse "
                        "somewhere, see the stability table)."))
        out.append(text)
    return out


def _command(ctx: RunContext) -> str:
    cfg = ctx.config
    name = cfg.source.stem if cfg.source else cfg.name
    cmd = f"btfbench run {name}" + (" --quick" if ctx.quick else "")
    default = Path("results") / (cfg.name + ("-quick" if ctx.quick and not cfg.name.endswith("quick") else ""))
    try:
        out = ctx.out.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        out = ctx.out
    return cmd if Path(out) == default else f"{cmd} --out {out.as_posix()}"


def write_report(ctx: RunContext) -> None:
    """``REPORT.md`` from the typed step results in ``ctx.results`` (sections that did not run are left out)."""
    cfg = ctx.config
    res = ctx.results
    lines = [f"# btfbench report: {cfg.name}", ""]
    if cfg.description:
        lines += [cfg.description, ""]
    mats = ", ".join(f"{n} ({b.height}x{b.width} texels, {b.n_views} views x {b.n_lights} lights)"
                     for n, b in ctx.materials.items())
    from btfbench.models import MODELS  # lazy: the models import jax

    def lm_text(prefs):
        return ", ".join(f"{k} {v}" for k, v in {**GENERIC_LM, **prefs}.items())

    fit_cfg = ", ".join(f"{k} = {v}" for k, v in sorted(dict(cfg.fit).items()))
    own = "; ".join(f"{mid}: {lm_text(cls.lm_defaults)}" for mid, cls in sorted(MODELS.items()) if cls.lm_defaults)
    lines += [f"Materials: {mats}. Models: {', '.join(m.label for m in cfg.models)}.", "",
              f"Fit settings (`[fit]`): {fit_cfg or 'the defaults'}. LM settings left unset are each model's own "
              f"({own}; the others: {lm_text({})}); every fit record in the cache states the values used.", "",
              "Regenerate with `" + _command(ctx) + "`; only wall-clock timings change between reruns.", ""]

    lines += ["## Table 1: average luminance difference between data and model", ""]
    t1 = res.table1
    if t1 is not None:
        lines += [_md(t1.paper_layout, ".5f"), "", "All models (memory per texel in bytes, float32; fit time "
                  "in seconds on this machine):", "", _md(t1.all, ".5g"), ""]
        lines += _table1_findings(t1)
        lines += [""]

    if res.figure3 is not None:
        df = res.figure3.table
        lines += ["## Figure 3: BTF asymmetry (reflectance fields vs light fields)", "", _figs(ctx, "figure3"), "",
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

    if res.figure4 is not None:
        df = res.figure4.summary
        lines += ["## Figure 4: original, klobe (k=2) and PTM per view", "", _figs(ctx, "figure4"), ""]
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

    if "figure5" in ctx.figures:
        lines += ["## Figure 5: one texel's reflectance field", "", _figs(ctx, "figure5"), "",
                  "Measured light samples (dots) over the fitted hemisphere (maps) and the phi = 0/180 slice.", ""]

    if res.renders is not None:
        r = res.renders
        lines += ["## Renders through the shared view-interpolation shader", "", _figs(ctx, "renders"), "",
                  r.text, ""]
        if r.table is not None:
            lines += [_md(r.table, ".4g"), ""]

    if "pareto" in ctx.figures:
        lines += ["## Speed and memory vs accuracy", "", _figs(ctx, "pareto"), ""]
        pf = res.pareto.table if res.pareto is not None else None
        if pf is not None and len(pf):
            front = pf[(pf["pareto"]) & (pf["axis"] == "fit_seconds")].groupby("material")["model"].apply(list)
            lines += ["Pareto-optimal (fit time vs error): " + "; ".join(f"{m}: {', '.join(v)}"
                                                                          for m, v in front.items()) + ".", ""]

    if res.stability is not None:
        st = res.stability
        df = st.table
        lines += ["## Stability: where each method fails", "",
                  f"Computed on a centred {st.texels}x{st.texels} crop of each material; noise is additive "
                  f"Gaussian (sigma = {', '.join(map(str, st.noise))}, seeded), scored against the clean data; "
                  f"the sparse fit uses {st.sparse} random lights and is scored on all of them.", "",
                  _md(df, ".4g"), ""]
        if len(df):
            worst_nc = df.sort_values("lm_nonconvergence_rate", ascending=False).iloc[0]
            nonfinite = int(df["nonfinite_params"].sum())
            hi = max(st.noise)
            growth = (df[f"error_noise_{hi:g}"] / df["error_noise_0"]).to_numpy()
            lines += [f"Non-finite parameters over all fits: {nonfinite}. Highest LM non-convergence: "
                      f"{worst_nc['model']} on {worst_nc['material']} ({_f(worst_nc['lm_nonconvergence_rate'], '.3f')}). "
                      f"Error growth from sigma 0 to {hi:g}: {_f(np.nanmin(growth), '.2f')}x to "
                      f"{_f(np.nanmax(growth), '.2f')}x. Grazing views (theta_v = 75) vs overhead: "
                      + "; ".join(f"{r.material}/{r.model}: {_f(r.error_view_theta75)} vs {_f(r.error_view_theta0)}"
                                  for r in df.itertuples()) + ".", ""]

    if res.budget is not None:
        b = res.budget
        lines += ["## The cheapest model a scene needs", "",
                  f"Budgets: mean luminance error <= {b.luminance_budget:g}, mean Delta E 2000 <= "
                  f"{b.delta_e_budget:g}.", "", _md(b.choice, ".4g"), ""]
        if len(b.adaptive):
            lines += ["Per-texel adaptive klobe (smallest k meeting the luminance budget per texel):", "",
                      _md(b.adaptive, ".4g"), ""]
            lines += ["Adaptive k saves " + "; ".join(f"{r.material}: {_f(r.saving_vs_fixed, '.2f')}x vs fixed k"
                                                     for r in b.adaptive.itertuples()) + ".", ""]
        if len(b.scene):
            lines += ["Scene-driven choice (rendered image vs the raw rendering of the same scene):", "",
                      _md(b.scene, ".4g"), ""]

    if res.real_data is not None:
        rd = res.real_data
        lines += ["## Real RTI captures with held-out lights", ""]
        if rd.table is None:
            lines += [rd.note or "skipped", ""]
        else:
            df = rd.table
            lines += [f"Each capture downsampled to at most {rd.max_size} px; {int(rd.holdout * 100)} % of "
                      "its lights held out and scored.", "", _md(df, ".4g"), ""]
            best = df.loc[df.groupby("capture")["heldout_mean_abs_luminance_error"].idxmin()]
            lines += ["Best held-out model per capture: " + "; ".join(
                f"{r.capture}: {r.model} ({_f(r.heldout_mean_abs_luminance_error)})" for r in best.itertuples())
                + ".", ""]

    if res.synthesis is not None:
        sy = res.synthesis
        lines += ["## Memory reduction by BTF texture synthesis", "", _figs(ctx, "synthesis"), "",
                  _md(sy.memory, ".4g"), "", _md(sy.quality, ".4g"), "", sy.text, ""]

    for note in ctx.notes:
        lines += [f"> {note}", ""]
    atomic_write_text(ctx.out / "REPORT.md", "\n".join(lines).rstrip() + "\n")
