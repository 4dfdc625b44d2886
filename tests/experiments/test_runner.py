"""The quick config end to end (small sizes): every output file, parseable tables, valid PNGs, cache hits."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from btfbench.experiments import studies
from btfbench.experiments.runner import run

# The run itself is the session fixture ``runs`` in conftest.py (smallest sizes, a model subset).

# The real-data study reads the RTI captures under ../shared/data (the runner's default root) and writes no table
# in a checkout without them.
REAL_DATA = Path(studies.__file__).resolve().parents[2] / "shared" / "data"
EXPECTED = ["table1.csv", "table1.md", "table1.tex", "records.jsonl", "REPORT.md", "asymmetry.csv",
            "stability_convergence.csv", "stability_crop.csv", "budget_choice.csv", "synthesis_memory.csv",
            "synthesis_quality.csv"] + (["real_data.csv"] if any(REAL_DATA.glob("**/dirs.lp")) else [])
FIGURES = ["figure3_rf_vs_lf.png"] + [f"{kind}_{m}.png" for kind in ("figure3", "figure4", "figure5", "renders",
                                                                      "pareto", "figure6")
                                       for m in ("corduroy", "knitted_wool", "proposte")]


def test_every_output_exists(runs):
    out = runs[0]
    for name in EXPECTED + FIGURES:
        assert (out / name).is_file(), name
    assert not list(out.rglob(".*partial*")), "half-written files left behind"


def test_tables_parse_with_pandas(runs):
    out = runs[0]
    t1 = pd.read_csv(out / "table1.csv")
    assert set(t1["material"]) == {"corduroy", "knitted_wool", "proposte"}
    assert {"lafortune(lobes=2)", "ptm", "klobe(lobes=2)", "raw"} <= set(t1["model"])
    assert np.isfinite(t1["mean_abs_luminance_error"]).all()
    raw = t1[t1["model"] == "raw"]
    assert (raw["mean_abs_luminance_error"] < 1e-6).all()
    for name in EXPECTED:
        if name.endswith(".csv"):
            assert len(pd.read_csv(out / name)) > 0, name
    assert "Table 1" in (out / "table1.md").read_text()
    assert "\\begin{tabular}" in (out / "table1.tex").read_text()


def test_figures_are_valid_pngs(runs):
    out = runs[0]
    for name in FIGURES:
        with Image.open(out / name) as im:
            im.verify()
            assert im.format == "PNG"


def test_report_embeds_tables_and_figures(runs):
    text = (runs[0] / "REPORT.md").read_text()
    for name in FIGURES:
        assert f"]({name})" in text, name
    assert "## Stability" in text and "## The cheapest model" in text


def test_second_run_hits_the_cache(runs):
    _, first, rec1, second, rec2 = runs
    fits1 = [r for r in rec1 if r["kind"] == "fit"]
    fits2 = [r for r in rec2 if r["kind"] == "fit"]
    assert fits1 and len(fits1) == len(fits2)
    assert not any(r["cached"] for r in fits1 if r.get("tag") == "")
    assert all(r["cached"] for r in fits2), [r for r in fits2 if not r["cached"]]
    assert all(r["cached"] for r in rec2 if r["kind"] in ("score", "generate"))
    # Same numbers from the cache.
    t1 = first.results.table1.entries.set_index(["material", "model"])["mean_abs_luminance_error"]
    t2 = second.results.table1.entries.set_index(["material", "model"])["mean_abs_luminance_error"]
    pd.testing.assert_series_equal(t1, t2)


def test_stability_fits_are_made_two_at_a_time_and_recorded_as_fitted(runs):
    """The stability study's fits go through services.prefit (two threads) and are recorded as fitted in this
    run, not as cache hits."""
    _, first, rec1, _, _ = runs
    stab = [r for r in rec1 if r["kind"] == "fit" and r.get("tag", "").startswith("stability-")]
    assert stab and not any(r["cached"] for r in stab)
    assert all(r["side_by_side"] for r in stab)  # their fit times are not their own
    assert not any(r["side_by_side"] for r in rec1 if r["kind"] == "fit" and r.get("tag") == "")
    assert first.prefitted, "the stability fits were not made by prefit"


@pytest.mark.slow
def test_stability_fits_made_two_at_a_time_are_the_sequential_fits(runs, tmp_path, monkeypatch):
    """The study's table is the one of a run that fits them one after the other (services.PREFIT_THREADS = 1)."""
    from btfbench.experiments import services
    from tests.experiments.conftest import MODELS, OVERRIDES

    first = runs[1]
    monkeypatch.setattr(services, "PREFIT_THREADS", 1)
    seq = run("quick", out=tmp_path / "seq", materials_override={"texels": 8}, overrides=OVERRIDES,
              models_filter=MODELS, sections=("renders", "stability"))
    pd.testing.assert_frame_equal(seq.results.stability.crop, first.results.stability.crop)


def test_records_have_provenance(runs):
    for r in runs[2]:
        assert "kind" in r and "cached" in r
        if r["kind"] in ("fit", "score"):
            assert r["data_hash"].startswith("sha256:")


@pytest.mark.slow
def test_full_quick_config(tmp_path):
    """``btfbench run quick`` exactly as the README runs it (every model, 16^2 texels)."""
    ctx = run("quick", out=tmp_path)
    t1 = pd.read_csv(tmp_path / "table1.csv")
    assert len(t1) == 3 * len(ctx.config.models)
    assert (tmp_path / "REPORT.md").is_file()


def test_report_ends_with_the_time_and_memory_of_every_stage(runs):
    out = runs[0]
    text = (out / "REPORT.md").read_text()
    section = text[text.index("## Time and memory per stage"):]
    assert "## " not in section[3:], "the stage table is the report's last section"
    rows = {line.split("|")[1].strip(): line for line in section.splitlines() if line.startswith("| ")}
    for stage in ("data", "fit", "score", "table1", "total"):
        assert stage in rows, stage
    stages = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    stages = [r for r in stages if r["kind"] == "stage"]
    assert {r["stage"] for r in stages} >= {"data", "fit", "score", "table1"}
    assert all(r["seconds"] >= 0 and r["peak_rss_bytes"] > 0 for r in stages)
