"""The steps hand typed results to the runner and the report writes REPORT.md from their attributes."""

import dataclasses

import pandas as pd
import pytest

from btfbench.experiments.report import write_report
from btfbench.experiments.runner import SECTIONS
from btfbench.experiments.step_results import (AsymmetryResult, BudgetResult, Figure4Result, ImageEvalResult,
                                               NeuralTrainingResult, ParetoResult, RateDistortionResult, RealDataResult, RenderResult,
                                               RunResults,
                                               StabilityResult, SynthesisResult, Table1Result, ViewHoldoutResult)

TYPES = {"table1": Table1Result, "figure3": AsymmetryResult, "figure4": Figure4Result, "renders": RenderResult,
         "pareto": ParetoResult, "stability": StabilityResult, "view_holdout": ViewHoldoutResult,
         "budget": BudgetResult,
         "real_data": RealDataResult, "synthesis": SynthesisResult, "image_eval": ImageEvalResult,
         "rate_distortion": RateDistortionResult, "neural_training": NeuralTrainingResult}


# runs[3] is the second (cached) run, the one whose files are on disk.


def test_every_step_returns_its_typed_result(runs):
    ctx = runs[3]
    assert not hasattr(ctx, "sections"), "string-keyed sections are gone"
    assert set(TYPES) == set(SECTIONS) - {"figure5"}  # figure5 writes figures only
    for name, cls in TYPES.items():
        assert isinstance(getattr(ctx.results, name), cls), name
    assert ctx.results.total_seconds > 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx.results.table1.markdown = ""
    with pytest.raises(AttributeError):
        ctx.results.scene_choice = None  # slots: no section outside the declared ones


def test_typed_results_match_the_tables_on_disk(runs):
    out, ctx = runs[0], runs[3]
    r = ctx.results
    pd.testing.assert_frame_equal(pd.read_csv(out / "table1.csv"), r.table1.entries, check_dtype=False,
                                  check_exact=False, rtol=1e-5)
    assert len(pd.read_csv(out / "stability_convergence.csv")) == len(r.stability.convergence)
    assert len(pd.read_csv(out / "stability_crop.csv")) == len(r.stability.crop)
    assert len(pd.read_csv(out / "budget_choice.csv")) == len(r.budget.choice)
    # Results read by later steps: entries (pareto, budget), frame times and float16 failures (pareto, stability).
    assert set(r.pareto.table["model"]) <= set(r.table1.entries["model"])
    conv = r.stability.convergence
    scenes = list(dict.fromkeys(r.renders.all["scene"]))
    f16 = dict(zip(zip(conv["material"], conv["model"]), conv[[f"f16_bad_pixels[{s}]" for s in scenes]].sum(axis=1)))
    assert f16 == {k: v for k, v in r.renders.f16_bad_pixels.items() if k in f16}
    assert len(r.budget.scene) == len(ctx.materials)  # the scene choice the budget step computes itself


def test_typed_results_reach_the_report(runs):
    out, ctx = runs[0], runs[3]
    r = ctx.results
    text = (out / "REPORT.md").read_text()
    assert r.table1.paper_layout.to_markdown(index=False, floatfmt=".5f") in text
    assert r.table1.all.to_markdown(index=False, floatfmt=".5g") in text
    assert r.figure3.table.drop(columns=["texel"]).to_markdown(index=False, floatfmt=".4f") in text
    assert r.renders.text in text and r.renders.table.to_markdown(index=False, floatfmt=".4g") in text
    assert r.stability.convergence.to_markdown(index=False, floatfmt=".4g") in text
    assert r.stability.crop.to_markdown(index=False, floatfmt=".4g") in text
    assert f"{r.stability.texels}x{r.stability.texels} crop" in text
    assert r.budget.choice.to_markdown(index=False, floatfmt=".4g") in text
    assert r.budget.scene.to_markdown(index=False, floatfmt=".4g") in text
    if r.real_data.table is None:
        assert r.real_data.note in text
    else:
        assert r.real_data.table.to_markdown(index=False, floatfmt=".4g") in text
    assert r.synthesis.text in text and r.synthesis.memory.to_markdown(index=False, floatfmt=".4g") in text


def test_report_is_written_from_the_results_alone(runs, tmp_path):
    """Swap results in a copy of the context: the report follows them (and drops the sections that are None)."""
    ctx = runs[3]
    renders = dataclasses.replace(ctx.results.renders, text="SENTINEL render paragraph.")
    results = dataclasses.replace(ctx.results, renders=renders, stability=None, synthesis=None)
    write_report(dataclasses.replace(ctx, out=tmp_path, results=results))
    text = (tmp_path / "REPORT.md").read_text()
    assert "SENTINEL render paragraph." in text
    assert "## Stability" not in text and "## Memory reduction by BTF texture synthesis" not in text
    assert "## Table 1" in text and "## The cheapest model a scene needs" in text
    empty = dataclasses.replace(ctx, out=tmp_path, results=RunResults())
    write_report(empty)
    assert "All models (memory per texel" not in (tmp_path / "REPORT.md").read_text()
