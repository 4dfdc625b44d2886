"""Section 6 of the paper, measured: BTF texture synthesis (Tong et al. 2002) and its memory saving.

For each material: synthesise an index texture from a sample crop (seeded), measure seams, histogram
distance and orientation coherence (the paper: corduroy loses its uniform orientation), draw Figure 6
(sample views vs synthesised views), render the klobe fit through the index on the plane, and account the
texture memory of every model with and without synthesis, at the run's sizes and at the paper's
(256^2 surface from a 64^2 sample, 81 x 81 directions).
"""

from __future__ import annotations

import pandas as pd

from btfbench.experiments.step_results import SynthesisResult
from btfbench.experiments.tables import write_table
from btfbench.models import get_model

# btfbench.data.texsynth (scipy) and the figure (matplotlib) are imported inside the function that needs them:
# importing the study loads neither.

__all__ = ["run"]


def run(ctx) -> SynthesisResult:
    from btfbench.data.texsynth import default_pairs, memory_report, quality_report, save_index, synthesize
    from btfbench.experiments.texsynth_figure import figure6

    cfg = ctx.config.synthesis
    size = int(cfg.get("size", 128))
    seed = int(cfg.get("seed", 0))
    quality_rows, mem_rows = [], []
    for mname, btf in ctx.materials.items():
        sample = min(int(cfg.get("sample", 32)), btf.height, btf.width)
        tindex = synthesize(btf, sample=sample, size=size, seed=seed,
                            textons=int(cfg.get("textons", min(128, sample * sample // 4))))
        save_index(tindex, ctx.out / "cache" / f"index_{mname}.npz", overwrite=True)
        q = quality_report(btf, tindex)
        quality_rows.append({
            "material": mname, "sample": sample, "size": size,
            # seam_statistics (btfbench.data.texsynth.quality): the fraction of neighbour pairs that are seams,
            # their mean luminance step relative to the sample's own (~1: seams look like ordinary neighbours)
            # and the continuation error relative to the same step.
            "seam_fraction": q["seam_fraction"], "seam_step_ratio": q["step_ratio"],
            "seam_continuation_error": q["continuation_error"], "chi2": q["chi2"], "emd_rel": q["emd_rel"],
            "coherence_sample": q["coherence_sample"], "coherence_synth": q["coherence_synth"],
            "angle_change_deg": q["angle_change_deg"],
            "synthesis_seconds": sum(tindex.meta["time_s"].values()),
        })
        ctx.store.records.append({"kind": "synthesize", "material": mname, "sample": sample, "size": size,
                                  "seed": seed, "data_hash": btf.content_hash, "cached": False, "error": None,
                                  "seconds": sum(tindex.meta["time_s"].values())})
        path = ctx.out / f"figure6_{mname}.png"
        figure6(btf, tindex, views=default_pairs(btf), path=path, title=f"Figure 6 ({mname}): {sample}^2 sample -> {size}^2")
        ctx.add_figure("synthesis", path)
        for spec in ctx.config.models:
            model = get_model(spec.id, **spec.options)
            for where, (h, smp, nv, nl) in {"run": (size, sample, btf.n_views, btf.n_lights),
                                            "paper": (256, 64, 81, 81)}.items():
                m = memory_report(model, h, h, nv, nl, sample=smp)
                mem_rows.append({"material": mname, "sizes": where, "model": spec.label,
                                 "surface": f"{h}^2", "sample": f"{smp}^2",
                                 "full_MB": m["full_bytes"] / 1e6, "synthesis_MB": m["synthesis_bytes"] / 1e6,
                                 "index_MB": m["index_bytes"] / 1e6, "reduction": m["reduction"]})
    qdf = pd.DataFrame(quality_rows)
    mdf = pd.DataFrame(mem_rows)
    # Memory depends on the model and the sizes only: one row per (sizes, model).
    mdf = mdf.drop_duplicates(subset=["sizes", "model", "surface", "sample"]).drop(columns=["material"])
    write_table(qdf, ctx.out, "synthesis_quality", floatfmt=".4g", latex=False)
    write_table(mdf, ctx.out, "synthesis_memory", floatfmt=".4g", latex=False)
    paper = mdf[(mdf["sizes"] == "paper") & (mdf["model"] == "klobe(lobes=2)")]
    text = ""
    if len(paper):
        r = paper.iloc[0]
        text = (f"klobe (k = 2) at the paper's sizes: {r['full_MB']:.1f} MB for a 256^2 surface (float32, 81 fields; "
                f"the paper: about 400 MB) vs {r['synthesis_MB']:.1f} MB with a 64^2 sample plus a "
                f"{r['index_MB']:.2f} MB index (the paper: about 25 MB), a {r['reduction']:.1f}x reduction. ")
    if len(qdf):
        text += "Seams (neighbour pairs whose sources are not neighbours in the sample): " + "; ".join(
            f"{r.material}: {100 * r.seam_fraction:.1f} % of pairs, luminance step {r.seam_step_ratio:.2f}x the "
            f"sample's" for r in qdf.itertuples()) + ". "
        text += "Orientation coherence sample -> synthesis: " + "; ".join(
            f"{r.material}: {r.coherence_sample:.3f} -> {r.coherence_synth:.3f} (dominant orientation turns "
            f"{r.angle_change_deg:.1f} deg)" for r in qdf.itertuples()) + "."
    return SynthesisResult(quality=qdf, memory=mdf, text=text)
