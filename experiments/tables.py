"""Table 1 and the other result tables, built from the run's measured entries with pandas."""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.data.files import atomic_write_text
from btfbench.experiments.context import RunContext
from btfbench.experiments.step_results import Table1Result

__all__ = ["PAPER_TABLE1", "REFERENCE_MODEL", "TAIL_COLUMNS", "table1", "write_table", "entries_frame",
           "paper_material", "capture_kind", "clean_vs_measured"]

#: Meseth, Mueller, Klein 2003, Table 1: average luminance difference between data and model (measured
#: Bonn BTFs; shown beside our synthetic materials of the same names, which are not the same data).
PAPER_TABLE1 = {
    "corduroy": {"lafortune(lobes=2)": 0.11658, "ptm": 0.06176, "klobe(lobes=2)": 0.04176},
    "knitted_wool": {"lafortune(lobes=2)": 0.08201, "ptm": 0.05183, "klobe(lobes=2)": 0.03334},
    "proposte": {"lafortune(lobes=2)": 0.12033, "ptm": 0.07459, "klobe(lobes=2)": 0.06549},
}


#: The paper's proposed model: Table 1's error ratios are taken against it.
REFERENCE_MODEL = "klobe(lobes=2)"

#: The tail errors of a score (:func:`btfbench.fitting.evaluation.score`), as the tables name them.
TAIL_COLUMNS = ("p99_abs_luminance_error", "max_abs_luminance_error", "frac_abs_luminance_error_over_0.1")


def _spec(ctx: RunContext, material: str):
    return next((m for m in ctx.config.materials if m.name == material), None)


def paper_material(ctx: RunContext, material: str) -> str | None:
    """The :data:`PAPER_TABLE1` row a material stands beside: its own name, else the synthetic material it is
    rendered from (``corduroy_measured`` -> ``corduroy``); None when the paper has no such row."""
    if material in PAPER_TABLE1:
        return material
    spec = _spec(ctx, material)
    return spec.synthetic if spec is not None and spec.synthetic in PAPER_TABLE1 else None


def capture_kind(ctx: RunContext, material: str) -> str:
    """``"clean"`` (a synthetic rendering), ``"measured-like"`` (:mod:`btfbench.data.synthetic.measured`) or
    ``"file"`` (data read from a path)."""
    spec = _spec(ctx, material)
    if spec is None or spec.synthetic is None:
        return "file"
    return "measured-like" if spec.measured_settings() is not None else "clean"


def entries_frame(ctx: RunContext) -> pd.DataFrame:
    """One row per fitted (material, model): errors (mean and tail of |dY|), memory per texel, fit time and
    the paper's value (of the paper row :func:`paper_material` names)."""
    rows = []
    for e in ctx.entries:
        s = e.score
        paper = paper_material(ctx, e.material)
        rows.append({
            "material": e.material,
            "capture": capture_kind(ctx, e.material),
            "model": e.spec.label,
            "model_id": e.spec.id,
            "mean_abs_luminance_error": s["mean_abs_luminance_error"],
            "rmse": s.get("rmse"),
            "psnr_db": s.get("psnr"),
            **{c: s[c] for c in TAIL_COLUMNS},
            "delta_e2000": s.get("delta_e2000"),
            "nan_count": s.get("nan_count"),
            "bytes_per_texel": e.bytes_per_texel,
            "fit_seconds": e.fit_seconds,
            "paper_material": paper,
            "paper_value": PAPER_TABLE1.get(paper, {}).get(e.spec.label, np.nan),
        })
    return pd.DataFrame(rows)


def clean_vs_measured(ctx: RunContext, df: pd.DataFrame, models: list[str]) -> pd.DataFrame:
    """Table 1 on clean and on measured-like data side by side, with the paper's values and ratios beside ours.

    One row per synthetic material that the config holds both clean and measured-like (the first of each in
    config order); columns: each model's mean |dY| on ``clean``, ``measured-like`` and in the paper, then each
    other model's ratio to :data:`REFERENCE_MODEL` on the three.  Empty when no material has both.
    """
    rows = []
    specs = [m for m in ctx.config.materials if m.synthetic is not None]
    for base in dict.fromkeys(m.synthetic for m in specs):
        clean = next((m.name for m in specs if m.synthetic == base and m.measured_settings() is None), None)
        meas = next((m.name for m in specs if m.synthetic == base and m.measured_settings() is not None), None)
        if clean is None or meas is None:
            continue
        err = {name: dict(zip(sub["model"], sub["mean_abs_luminance_error"]))
               for name, sub in df[df["material"].isin([clean, meas])].groupby("material")}
        paper = PAPER_TABLE1.get(paper_material(ctx, clean), {})
        row = {"material": base, "clean": clean, "measured-like": meas}
        for m in models:
            row[f"{m} clean"] = err.get(clean, {}).get(m, np.nan)
            row[f"{m} measured-like"] = err.get(meas, {}).get(m, np.nan)
            row[f"{m} paper"] = paper.get(m, np.nan)
        if REFERENCE_MODEL in models:
            for m in models:
                if m == REFERENCE_MODEL:
                    continue
                for where in ("clean", "measured-like", "paper"):
                    row[f"{m} / {REFERENCE_MODEL} {where}"] = row[f"{m} {where}"] / row[f"{REFERENCE_MODEL} {where}"]
        rows.append(row)
    return pd.DataFrame(rows)


def write_table(df: pd.DataFrame, out, stem: str, floatfmt: str = ".5f", latex: bool = True,
                index: bool = False) -> dict[str, str]:
    """Write ``stem.csv``, ``stem.md`` (and ``stem.tex``) atomically; returns the Markdown text too."""
    csv = df.to_csv(index=index, float_format="%.6g")
    md = df.to_markdown(index=index, floatfmt=floatfmt)
    atomic_write_text(out / f"{stem}.csv", csv)
    atomic_write_text(out / f"{stem}.md", md + "\n")
    if latex:
        tex = df.to_latex(index=index, float_format=lambda x: f"{x:{floatfmt}}", na_rep="--")
        atomic_write_text(out / f"{stem}.tex", tex)
    return {"csv": csv, "md": md}


def table1(ctx: RunContext) -> Table1Result:
    """``table1.csv`` (every model, tidy), ``table1.md`` (paper layout + extras) and ``table1.tex``."""
    df = entries_frame(ctx)
    main_models = [m for m in ctx.config.table1_models if m in set(df["model"])]
    wide = df.pivot(index="material", columns="model", values="mean_abs_luminance_error")
    wide = wide.reindex(index=[m.name for m in ctx.config.materials])
    cols = {}
    for m in main_models:
        cols[f"{m}"] = wide[m]
        paper = [PAPER_TABLE1.get(paper_material(ctx, mat), {}).get(m, np.nan) for mat in wide.index]
        if not np.all(np.isnan(paper)):
            cols[f"{m} (paper)"] = paper
    paper_layout = pd.DataFrame(cols, index=wide.index).reset_index()
    extras = df[["material", "model", "mean_abs_luminance_error", "rmse", "psnr_db", *TAIL_COLUMNS,
                 "delta_e2000", "bytes_per_texel", "fit_seconds"]].copy()
    side = clean_vs_measured(ctx, df, main_models)
    # table1.csv is the tidy per-(material, model) table; the .md holds every view.
    atomic_write_text(ctx.out / "table1.csv", df.to_csv(index=False, float_format="%.6g"))
    md = ("## Table 1: average luminance difference between data and model\n\n"
          + paper_layout.to_markdown(index=False, floatfmt=".5f")
          + "\n\n## All models: errors, memory per texel and fit time\n\n"
          + extras.to_markdown(index=False, floatfmt=".5g") + "\n")
    if len(side):
        md += ("\n## Table 1 on clean and measured-like data, with the paper's values and ratios\n\n"
               + side.to_markdown(index=False, floatfmt=".4g") + "\n")
        write_table(side, ctx.out, "table1_clean_vs_measured", floatfmt=".4g", latex=False)
    atomic_write_text(ctx.out / "table1.md", md)
    atomic_write_text(ctx.out / "table1.tex",
                      paper_layout.to_latex(index=False, float_format=lambda x: f"{x:.5f}", na_rep="--"))
    return Table1Result(entries=df, paper_layout=paper_layout, all=extras, markdown=md,
                        clean_vs_measured=side if len(side) else None)
