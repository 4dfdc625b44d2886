"""Table 1 and the other result tables, built from the run's measured entries with pandas."""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.data.files import atomic_write_text
from btfbench.experiments.context import RunContext
from btfbench.experiments.step_results import Table1Result

__all__ = ["PAPER_TABLE1", "table1", "write_table", "entries_frame"]

#: Meseth, Mueller, Klein 2003, Table 1: average luminance difference between data and model (measured
#: Bonn BTFs; shown beside our synthetic materials of the same names, which are not the same data).
PAPER_TABLE1 = {
    "corduroy": {"lafortune(lobes=2)": 0.11658, "ptm": 0.06176, "klobe(lobes=2)": 0.04176},
    "knitted_wool": {"lafortune(lobes=2)": 0.08201, "ptm": 0.05183, "klobe(lobes=2)": 0.03334},
    "proposte": {"lafortune(lobes=2)": 0.12033, "ptm": 0.07459, "klobe(lobes=2)": 0.06549},
}


def entries_frame(ctx: RunContext) -> pd.DataFrame:
    """One row per fitted (material, model): errors, memory per texel, fit time and the paper's value."""
    rows = []
    for e in ctx.entries:
        s = e.score
        rows.append({
            "material": e.material,
            "model": e.spec.label,
            "model_id": e.spec.id,
            "mean_abs_luminance_error": s["mean_abs_luminance_error"],
            "rmse": s.get("rmse"),
            "psnr_db": s.get("psnr"),
            "delta_e2000": s.get("delta_e2000"),
            "nan_count": s.get("nan_count"),
            "bytes_per_texel": e.bytes_per_texel,
            "fit_seconds": e.fit_seconds,
            "paper_value": PAPER_TABLE1.get(e.material, {}).get(e.spec.label, np.nan),
        })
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
        paper = [PAPER_TABLE1.get(mat, {}).get(m, np.nan) for mat in wide.index]
        if not np.all(np.isnan(paper)):
            cols[f"{m} (paper)"] = paper
    paper_layout = pd.DataFrame(cols, index=wide.index).reset_index()
    extras = df[["material", "model", "mean_abs_luminance_error", "rmse", "psnr_db", "delta_e2000",
                 "bytes_per_texel", "fit_seconds"]].copy()
    # table1.csv is the tidy per-(material, model) table; the .md holds both views.
    atomic_write_text(ctx.out / "table1.csv", df.to_csv(index=False, float_format="%.6g"))
    md = ("## Table 1: average luminance difference between data and model\n\n"
          + paper_layout.to_markdown(index=False, floatfmt=".5f")
          + "\n\n## All models: errors, memory per texel and fit time\n\n"
          + extras.to_markdown(index=False, floatfmt=".5g") + "\n")
    atomic_write_text(ctx.out / "table1.md", md)
    atomic_write_text(ctx.out / "table1.tex",
                      paper_layout.to_latex(index=False, float_format=lambda x: f"{x:.5f}", na_rep="--"))
    return Table1Result(entries=df, paper_layout=paper_layout, all=extras, markdown=md)
