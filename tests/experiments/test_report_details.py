"""Details of the tables and the report (column names, rounding, findings) and the tail errors, read from
the small quick run of conftest.py (``runs``) and, where the run cannot show a case, from hand-built frames."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from btfbench.experiments.studies import COLLAPSE_DB, LOBE_TOLERANCE_DB, TAIL_GUARD, lobe_criterion, robust_choice
from btfbench.experiments.tables import TAIL_COLUMNS

SCORE_METRICS = ("mean_abs_luminance_error", "rmse", "psnr", *TAIL_COLUMNS, "delta_e2000", "nan_count")


def test_seam_columns_are_filled(runs):
    out, ctx = runs[0], runs[3]
    for q in (ctx.results.synthesis.quality, pd.read_csv(out / "synthesis_quality.csv")):
        for col in ("seam_fraction", "seam_step_ratio", "seam_continuation_error"):
            values = pd.to_numeric(q[col])
            assert np.isfinite(values).all() and (values > 0).all(), col
        assert ((q["seam_fraction"] > 0) & (q["seam_fraction"] <= 1)).all()
    assert "seam_ratio" not in ctx.results.synthesis.quality.columns  # the key seam_statistics never returned


def test_tail_metrics_in_table1_and_report(runs):
    out, ctx = runs[0], runs[3]
    t1 = pd.read_csv(out / "table1.csv")
    for col in TAIL_COLUMNS:
        assert col in t1.columns and col in ctx.results.table1.all.columns
        assert np.isfinite(t1[col]).all()
    fitted = t1[t1["model"] != "raw"]
    assert (fitted["mean_abs_luminance_error"] <= fitted["max_abs_luminance_error"]).all()
    assert (fitted["p99_abs_luminance_error"] <= fitted["max_abs_luminance_error"]).all()
    assert ((t1["frac_abs_luminance_error_over_0.1"] >= 0) & (t1["frac_abs_luminance_error_over_0.1"] <= 1)).all()
    assert "p99_abs_luminance_error" in (out / "REPORT.md").read_text()


def test_score_records_carry_the_metric_values(runs):
    """Every score record holds its metrics, and Table 1, real_data and the stability crop table are the records'."""
    out, ctx, records = runs[0], runs[3], runs[4]
    scores = [r for r in records if r["kind"] == "score"]
    assert scores
    for r in scores:
        for key in SCORE_METRICS + ("n_lights_scored", "view_theta_error", "light_theta_error"):
            assert key in r, (key, r)
    main = {(r["material"], r["label"]): r for r in scores if r["tag"] == ""}
    for row in pd.read_csv(out / "table1.csv").itertuples():
        rec = main[(row.material, row.model)]
        assert rec["mean_abs_luminance_error"] == pytest.approx(row.mean_abs_luminance_error, rel=1e-5)
        assert rec["p99_abs_luminance_error"] == pytest.approx(row.p99_abs_luminance_error, rel=1e-5)
        assert rec["max_abs_luminance_error"] == pytest.approx(row.max_abs_luminance_error, rel=1e-5)
    held = {(r["material"], r["label"]): r for r in scores if r["tag"] == "real-heldout"}
    rd = ctx.results.real_data.table
    if rd is not None:
        for row in rd.itertuples():
            rec = held[(row.capture, row.model)]
            assert rec["lights"] == "custom" and rec["n_lights_scored"] == row.held_out
            assert rec["p99_abs_luminance_error"] == row.heldout_p99_abs_luminance_error
            assert rec["psnr"] == row.heldout_psnr_db
    crop = {(r["material"], r["label"]): r for r in scores if r["tag"] == "stability-noise-0.0"}
    for row in ctx.results.stability.crop.itertuples():
        assert crop[(row.material, row.model)]["mean_abs_luminance_error"] == row.error_noise_0


def test_render_table_counts_every_scene(runs):
    r = runs[3].results.renders
    scenes = list(dict.fromkeys(r.all["scene"]))
    assert len(scenes) == 2
    table = r.table.set_index("model")
    for scene in scenes:
        per_model = r.all[r.all["scene"] == scene].groupby("model")["f16_bad_pixels"].sum()
        pd.testing.assert_series_equal(table[f"f16_bad_pixels[{scene}]"].sort_index(), per_model.sort_index(),
                                       check_names=False, check_dtype=False)
    assert (table["f16_bad_pixels_total"] == table[[f"f16_bad_pixels[{s}]" for s in scenes]].sum(axis=1)).all()
    total = int(re.search(r"; (\d+) in total", r.text).group(1))
    assert total == int(table["f16_bad_pixels_total"].sum()) == int(r.all["f16_bad_pixels"].sum())
    for scene in scenes:
        assert f"{scene} {int(table[f'f16_bad_pixels[{scene}]'].sum())}" in r.text


def test_stability_separates_full_size_and_crop(runs):
    out, ctx = runs[0], runs[3]
    st = ctx.results.stability
    full = {f"{b.height}x{b.width}" for b in ctx.materials.values()}
    assert set(st.convergence["texels"]) == full
    assert set(st.crop["texels"]) == {f"{st.texels}x{st.texels}"} and full != set(st.crop["texels"])
    assert "lm_nonconvergence_rate" in st.convergence and "lm_nonconvergence_rate" not in st.crop
    assert "error_noise_0" in st.crop and "error_noise_0" not in st.convergence
    assert "p99_noise_0" in st.crop
    text = (out / "REPORT.md").read_text()
    a = text.index("### Full-size fits: convergence")
    b = text.index(f"### On a centred {st.texels}x{st.texels} crop")
    assert a < text.index(st.convergence.to_markdown(index=False, floatfmt=".4g")) < b
    assert b < text.index(st.crop.to_markdown(index=False, floatfmt=".4g"))


def test_adaptive_k_is_compared_with_the_cheapest_fixed_k_meeting_the_budget(runs):
    ctx = runs[3]
    b = ctx.results.budget
    t1 = ctx.results.table1.entries
    assert len(b.adaptive)
    for row in b.adaptive.itertuples():
        klobe = t1[(t1["material"] == row.material) & (t1["model_id"] == "klobe")].copy()
        klobe["k"] = klobe["model"].str.extract(r"lobes=(\d+)").astype(int)[0]
        klobe = klobe.sort_values("k")
        meets = klobe[klobe["mean_abs_luminance_error"] <= b.luminance_budget + 1e-9]
        expect = int(meets["k"].iloc[0]) if len(meets) else int(klobe["k"].iloc[-1])
        assert row.fixed_k == expect and row.fixed_k_meets_budget == bool(len(meets))
        mean = float(klobe.set_index("k").loc[expect, "mean_abs_luminance_error"])
        assert row.mean_error_fixed == pytest.approx(mean, rel=1e-4)
        bpt = float(klobe.set_index("k").loc[expect, "bytes_per_texel"])
        assert row.bytes_per_texel_fixed == pytest.approx(bpt, rel=1e-6)
        assert row.saving_vs_fixed == pytest.approx(bpt / row.bytes_per_texel_adaptive, rel=1e-6)
    text = (runs[0] / "REPORT.md").read_text()
    assert "cheapest fixed k whose mean error meets the budget" in text
    assert "vs fixed k" not in text  # the old sentence against the largest k


def test_real_data_flags_collapsed_models_and_states_the_rule(runs):
    out, ctx = runs[0], runs[3]
    rd = ctx.results.real_data
    if rd.table is None:
        pytest.skip(rd.note)
    df = rd.table
    for _, sub in df.groupby("capture"):
        simplest = sub.loc[sub["floats_per_texel"].idxmin()]
        assert (sub["simplest_model"] == simplest["model"]).all()
        drop = simplest["heldout_psnr_db"] - sub["heldout_psnr_db"]
        np.testing.assert_allclose(sub["psnr_drop_vs_simplest_db"], drop)
        assert (sub["collapsed"] == (drop > COLLAPSE_DB)).all()
        assert sub["robust_best"].sum() == 1
    text = (out / "REPORT.md").read_text()
    assert f"no more than {COLLAPSE_DB:g} dB below the simplest model's" in text
    assert f"at most {TAIL_GUARD:g}x the capture's smallest" in text
    # Failed lights (RealRTI item7 image31.jpg, item12 image10.jpg) are left out and named.
    rejected = dict(zip(df["capture"], df["rejected_images"]))
    if "rti-realrti/item7" in rejected:
        assert rejected["rti-realrti/item7"] == "image31.jpg" and rejected["rti-realrti/item12"] == "image10.jpg"
        assert rejected["rti-realrti/item9"] == "-"
        assert "rti-realrti/item7: image31.jpg" in text
        item7 = df[df["capture"] == "rti-realrti/item7"].iloc[0]
        assert item7["held_out"] == round(0.2 * (item7["lights"] - 1))


def test_lobe_criterion_per_variant():
    df = pd.DataFrame({
        "capture": ["a"] * 5 + ["b"] * 3,
        "model": ["ptm", "klobe(lobes=1)", "klobe(lobes=2)", "klobe(lobes=3)", "klobe(lobes=3,select=cv)",
                  "ptm", "klobe(lobes=1)", "klobe(lobes=2)"],
        "heldout_psnr_db": [30.0, 32.0, 31.5, 30.5, None, 35.0, 34.0, 33.2],
    })
    out = lobe_criterion(df).set_index(["capture", "model"])
    assert list(out.index) == [("a", "klobe(lobes=2)"), ("a", "klobe(lobes=3)"), ("a", "klobe(lobes=3,select=cv)"),
                               ("b", "klobe(lobes=2)")]
    assert out.loc[("a", "klobe(lobes=2)"), "vs_k1_db"] == pytest.approx(-0.5)
    assert out.loc[("a", "klobe(lobes=2)"), "keeps_k1"] and out.loc[("a", "klobe(lobes=2)"), "reaches_ptm"]
    assert not out.loc[("a", "klobe(lobes=3)"), "keeps_k1"]  # 1.5 dB below k = 1 > LOBE_TOLERANCE_DB
    assert LOBE_TOLERANCE_DB == 1.0
    assert out.loc[("a", "klobe(lobes=3,select=cv)"), "keeps_k1"]  # an exact fit (None) counts as +inf
    assert out.loc[("b", "klobe(lobes=2)"), "keeps_k1"] and not out.loc[("b", "klobe(lobes=2)"), "reaches_ptm"]
    assert lobe_criterion(df[df["model"] != "klobe(lobes=1)"]).empty


def test_robust_choice_on_a_collapsed_klobe():
    """rti-realrti/item10 of the committed table1 run: klobe k = 2 / 3 have the lower mean |dY| than PTM but a
    collapsed held-out PSNR; the robust rule picks klobe k = 1 and flags everything > 3 dB below it."""
    df = pd.DataFrame({
        "capture": ["item10"] * 5,
        "model": ["ptm", "klobe(lobes=1)", "klobe(lobes=2)", "klobe(lobes=3)", "pca(components=8)"],
        "floats_per_texel": [9.0, 7.0, 11.0, 15.0, 40.0],
        "heldout_mean_abs_luminance_error": [0.0565, 0.01663, 0.02779, 0.03496, 0.03297],
        "heldout_psnr_db": [18.36, 26.63, 7.296, 5.893, 22.51],
        "heldout_p99_abs_luminance_error": [0.30, 0.08, 0.60, 0.90, 0.10],
    })
    out = robust_choice(df).set_index("model")
    assert (out["simplest_model"] == "klobe(lobes=1)").all()
    assert out.loc["klobe(lobes=2)", "psnr_drop_vs_simplest_db"] == pytest.approx(26.63 - 7.296)
    assert list(out.index[out["collapsed"]]) == ["ptm", "klobe(lobes=2)", "klobe(lobes=3)", "pca(components=8)"]
    assert list(out.index[out["robust_best"]]) == ["klobe(lobes=1)"]
    # The tail guard: a model with the best PSNR but a p99 above 1.5x the smallest is passed over.
    df2 = df.assign(heldout_psnr_db=[18.36, 26.63, 7.296, 5.893, 27.5],
                    heldout_p99_abs_luminance_error=[0.30, 0.06, 0.60, 0.90, 0.10])
    out2 = robust_choice(df2).set_index("model")
    assert list(out2.index[out2["robust_best"]]) == ["klobe(lobes=1)"]
    out3 = robust_choice(df2.assign(heldout_p99_abs_luminance_error=[0.30, 0.08, 0.60, 0.90, 0.10])).set_index(
        "model")
    assert list(out3.index[out3["robust_best"]]) == ["pca(components=8)"]
    # An exact fit (PSNR None) counts as infinitely good.
    exact = robust_choice(df.assign(heldout_psnr_db=[None, 26.63, 7.296, 5.893, 22.51],
                                    heldout_p99_abs_luminance_error=[0.0, 0.08, 0.60, 0.90, 0.10]))
    assert not exact["collapsed"].iloc[0] and exact["robust_best"].iloc[0]
