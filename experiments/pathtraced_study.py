"""The report's section on path-traced materials: the Table 1 ratios of the Mitsuba yarn materials beside the
height-field fabrics and beside the paper's real cloth.

The section is written when a run has a path-traced material (``synthetic = "yarn_twill"`` etc.,
:mod:`btfbench.data.synthetic.pathtraced`; ``experiments/pathtraced.toml``) and Table 1 has k-lobe (k = 2), PTM and
Lafortune (2 lobes) on it.  The paper's ranges are computed from its Table 1 (:data:`btfbench.experiments.tables.
PAPER_TABLE1`); a material's provenance (Mitsuba variant, spp) comes from its store's metadata.
"""

from __future__ import annotations

import pandas as pd

from btfbench.experiments.context import RunContext
from btfbench.experiments.tables import PAPER_TABLE1

__all__ = ["pathtraced_section", "ratio_table"]

_K2, _PTM, _LAF = "klobe(lobes=2)", "ptm", "lafortune(lobes=2)"


def ratio_table(ctx: RunContext) -> pd.DataFrame | None:
    """Per material of the run: its kind (``path traced``, ``path traced, measured-like capture`` or ``height
    field / other``), the Mitsuba variant and spp of a path-traced one, the capture's misregistration of a
    measured-like one, k-lobe/PTM and Lafortune/PTM of Table 1; None without a path-traced material or without
    Table 1."""
    t1 = ctx.results.table1
    traced = {name: (btf.meta or {}).get("pathtrace") for name, btf in ctx.materials.items()}
    if t1 is None or not any(traced.values()):
        return None
    rows = []
    for name, sub in t1.entries.groupby("material", sort=False):
        err = dict(zip(sub["model"], sub["mean_abs_luminance_error"]))
        if not all(m in err for m in (_K2, _PTM, _LAF)):
            continue
        pt = traced.get(name)
        rows.append({"material": name, "kind": _kind(ctx.materials[name].meta or {}),
                     "variant": pt["variant"] if pt else "", "spp": str(pt["spp"]) if pt else "",
                     "misregistration": _misregistration(ctx.materials[name].meta or {}),
                     "klobe/PTM": err[_K2] / err[_PTM], "Lafortune/PTM": err[_LAF] / err[_PTM]})
    return pd.DataFrame(rows) if rows else None


def _kind(meta: dict) -> str:
    """The material's kind for the section: path traced (clean or a measured-like capture) or not."""
    if not meta.get("pathtrace"):
        return "height field / other"
    return "path traced, measured-like capture" if meta.get("measured") else "path traced"


def _misregistration(meta: dict) -> str:
    """A measured-like capture's registration error in words (``up to 0.75 texel per image``), else ""."""
    settings = meta.get("measured") or {}
    if "registration_px" not in settings:
        return ""
    return f"up to {float(settings.get('registration_px', 0)):g} texel per {settings.get('registration_per')}"


def _display(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with the ratios as 3-decimal text (the markdown table then shows no ``nan`` for a blank spp)."""
    out = df.copy()
    for col in ("klobe/PTM", "Lafortune/PTM"):
        out[col] = [f"{x:.3f}" for x in df[col]]
    return out


def pathtraced_section(ctx: RunContext) -> str:
    """The section's markdown ("" when the run has no path-traced material with the three Table 1 models)."""
    df = ratio_table(ctx)
    if df is None or not (df["kind"] == "path traced").any():
        return ""
    k_paper = [p[_K2] / p[_PTM] for p in PAPER_TABLE1.values()]
    l_paper = [p[_LAF] / p[_PTM] for p in PAPER_TABLE1.values()]
    lo_k, hi_k, lo_l, hi_l = min(k_paper), max(k_paper), min(l_paper), max(l_paper)
    lines = ["## Path-traced materials", "",
             "Materials path traced from 3D yarn geometry with Mitsuba 3 (translucent yarns, interreflection, an "
             "anisotropic fibre highlight; `docs/guide/mitsuba.md`) beside the height-field fabrics: Table 1's "
             "error ratios to PTM.", "",
             _display(df).to_markdown(index=False, disable_numparse=True), "",
             f"The paper's real cloth: k-lobe/PTM {lo_k:.2f}-{hi_k:.2f}, Lafortune/PTM {lo_l:.2f}-{hi_l:.2f}.", ""]
    for kind, sub in df.groupby("kind", sort=False):
        k, lf = sub["klobe/PTM"], sub["Lafortune/PTM"]
        k_in = int(((k >= lo_k) & (k <= hi_k)).sum())
        l_in = int(((lf >= lo_l) & (lf <= hi_l)).sum())
        both = int(((k >= lo_k) & (k <= hi_k) & (lf >= lo_l) & (lf <= hi_l)).sum())
        lines.append(f"**{kind}.** k-lobe/PTM {k.min():.2f}-{k.max():.2f} ({k_in} of {len(sub)} in the paper's "
                     f"range), Lafortune/PTM {lf.min():.2f}-{lf.max():.2f} ({l_in} of {len(sub)} in its range); "
                     f"both ratios in the paper's ranges: {both} of {len(sub)}.")
    captured = df[df["kind"] == "path traced, measured-like capture"]
    if len(captured):
        shifts = "; ".join(f"{r.material}: {r.misregistration or 'none'}" for r in captured.itertuples())
        lines += ["", f"A measured-like capture shifts its images by a registration error ({shifts}). A shift per "
                  "image, as when every (view, light) image of a measurement is rectified onto the sample plane "
                  "separately, makes a texel's samples come from slightly different surface points: an error in "
                  "the data that no model fits (a shift per view the per-view models absorb). It adds to every "
                  "model's error alike and so pulls both ratios towards 1; the table of clean and measured-like "
                  "captures in the Table 1 section and Figure 4 (error images per view) show it per model. "
                  "Interreflection does not: `benchmarks/bench_interreflection.py` renders a material with "
                  "direct light only (`docs/guide/mitsuba.md`)."]
    return "\n".join(lines) + "\n"
