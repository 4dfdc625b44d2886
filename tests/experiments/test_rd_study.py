"""The runner's rate-distortion study (``[rate_distortion]``): operating points, stored precisions, BD-rate
and budget tables, the chart and the REPORT.md section, at tiny sizes."""

import numpy as np
import pandas as pd
import pytest

from btfbench.data.errors import BTFFormatError
from btfbench.experiments.config import load_config
from btfbench.experiments.ratedistortion import knob_values, pareto_range, sweep_options
from btfbench.experiments.rd_study import _bd_rates, _budget_choice, _mark_hulls
from btfbench.models.registry import spec_of
from tests.experiments.test_image_eval_study import _MINIMAL  # one minimal config


def test_knob_values_from_the_spec_sweeps():
    assert knob_values(spec_of("klobe").option("lobes")) == [1, 2, 3, 4]
    assert knob_values(spec_of("klobe").option("select")) == ["fixed", "cv"]
    assert knob_values(spec_of("pca").option("components")) == [1, 2, 4, 8, 16, 32]
    assert knob_values(spec_of("neural").option("hidden")) == [4, 8, 16, 32, 64, 128]
    assert knob_values(spec_of("lafortune").option("lobes")) == [1, 2, 3]


def test_sweep_options_axes_and_grid():
    # axes: each knob alone around the defaults (lobes 2, cv); the default point once, as {}
    assert sweep_options(spec_of("klobe")) == [{"lobes": 1}, {}, {"lobes": 3}, {"lobes": 4}, {"select": "fixed"}]
    assert sweep_options(spec_of("ptm")) == [{"order": 1}, {}, {"order": 3}, {"order": 4}]
    grid = sweep_options(spec_of("klobe"), knobs={"lobes": [1, 3], "select": ["fixed", "cv"]}, combine="grid")
    assert grid == [{"lobes": 1, "select": "fixed"}, {"lobes": 1}, {"lobes": 3, "select": "fixed"}, {"lobes": 3}]
    # a knob in base is the centre of the others' axes: the paper's fixed k
    fixed = sweep_options(spec_of("klobe"), base={"select": "fixed"})
    assert fixed == [{"select": "fixed", "lobes": 1}, {"select": "fixed"}, {"select": "fixed", "lobes": 3},
                     {"select": "fixed", "lobes": 4}, {"select": "cv"}]
    # non-knob options are kept on every point
    pts = sweep_options(spec_of("neural"), base={"steps": 300}, knobs={"latent": [4, 8], "hidden": [32],
                                                                       "layers": [2]})
    assert pts == [{"steps": 300, "latent": 4}, {"steps": 300}]
    with pytest.raises(ValueError, match="combine must be one of"):
        sweep_options(spec_of("ptm"), combine="all")




@pytest.mark.parametrize("section, fragment", [
    ("knobs = { klobe = { lobes = [9] } }",
     "[rate_distortion] knobs: klobe lobes: 9 is not allowed (an integer in 1..4)"),
    ("knobs = { klobe = { peak_max = [1.0] } }", "klobe has no size knob 'peak_max' (its knobs: lobes"),
    ("knobs = { klobe = { lobes = [] } }", "klobe lobes: expected a non-empty list"),
    ("knobs = { velvet = { k = [1] } }", "[rate_distortion] unknown model 'velvet'"),
    ("families = ['velvet']", "[rate_distortion] unknown model 'velvet'"),
    ("knobs = 3", "[rate_distortion] knobs: expected a table"),
    ("precisions = ['f64']", "[rate_distortion] precisions: ['f64'] not among"),
    ("combine = 'all'", "[rate_distortion] combine: 'all' is not one of"),
    ("holdout = 0.95", "[rate_distortion] holdout: 0.95 lies outside"),
    ("materials = ['velvet']", "[rate_distortion] materials: ['velvet'] not among the config's materials"),
    ("speed = 2", "[rate_distortion]: unknown keys ['speed']"),
    ("centre = { klobe = { select = 'aic' } }", "[rate_distortion] centre: klobe select: 'aic' is not allowed"),
    ("centre = { klobe = { folds = 3 } }", "[rate_distortion] centre: klobe has no size knob 'folds'"),
    ("centre = { velvet = { k = 1 } }", "[rate_distortion] centre: unknown model 'velvet'"),
])
def test_bad_rate_distortion_settings_are_one_clear_error(tmp_path, section, fragment):
    path = tmp_path / "c.toml"
    path.write_text(_MINIMAL + "[rate_distortion]\n" + section + "\n")
    with pytest.raises(BTFFormatError, match="c.toml") as err:
        load_config(path)
    assert fragment in str(err.value)


def test_shipped_configs_run_the_study(tmp_path):
    quick = load_config("quick").rate_distortion
    assert quick["frames"] == 2 and quick["size"] == 32 and quick["texels"] == 8
    table1 = load_config("table1").rate_distortion
    assert table1["frames"] == 4 and table1["size"] == 64
    assert table1["materials"] == ["corduroy"] and table1["texels"] == 32
    assert load_config("paper").rate_distortion == {"enabled": False}  # table1's study (64^2), not at 256^2
    # the paper's configs sweep klobe's lobes at fixed k
    assert all(load_config(n).rate_distortion["centre"] == {"klobe": {"select": "fixed"}}
               for n in ("quick", "table1"))
    path = tmp_path / "c.toml"
    path.write_text(_MINIMAL + "[budget]\npsnr_db = 32.5\n")
    assert load_config(path).budget == {"psnr_db": 32.5}
    path.write_text(_MINIMAL + "[budget]\npsnr_db = 'high'\n")
    with pytest.raises(BTFFormatError, match=r"c.toml.*\[budget\] psnr_db: expected a number"):
        load_config(path)


def _table():
    """Two materials' points: PTM at 1000 B (f32) and 500 B (f16), both at 30 dB, so its curve is one point;
    klobe and pca through 30 dB at 2x and 0.5x PTM's bytes."""
    rows = []
    for mname in ("a", "b"):
        rows += [{"material": mname, "family": "ptm", "model": "ptm", "precision": p, "bytes_per_texel": b,
                  "bytes_per_texel_1024": b, "heldout_psnr_db": q, "image_psnr_db": q, "flip_mean": 0.2}
                 for p, b, q in (("f32", 1000.0, 30.0), ("f16", 500.0, 30.0))]
        for fam, factor in (("klobe", 2.0), ("pca", 0.5)):
            rows += [{"material": mname, "family": fam, "model": f"{fam}({k})", "precision": "f32",
                      "bytes_per_texel": factor * b, "bytes_per_texel_1024": factor * b, "heldout_psnr_db": q,
                      "image_psnr_db": q, "flip_mean": f}
                     for k, (b, q, f) in enumerate(((250.0, 25.0, 0.3), (500.0, 30.0, 0.12), (1000.0, 33.0, 0.05)))]
    return _mark_hulls(pd.DataFrame(rows))


def test_bd_rate_against_ptm_and_budget_from_the_hull():
    df = _table()
    bd = _bd_rates(df)
    assert list(bd["family"]) == ["klobe", "pca", "klobe", "pca"]
    # PTM reduces to its f16 point (30 dB at 500 B): klobe needs 1000 B there (+100 %), pca 250 B (-50 %)
    for col in ("bd_rate_heldout_psnr_pct", "bd_rate_image_psnr_pct", "bd_rate_heldout_psnr_1024_pct"):
        np.testing.assert_allclose(bd[col].to_numpy(), [100.0, -50.0, 100.0, -50.0], rtol=1e-9)
    # the cheapest point at or above PTM's best PSNR: klobe 1000 B, pca 250 B, against PTM's 500 B
    np.testing.assert_allclose(bd["bytes_to_reach_ptm_pct"], [100.0, -50.0, 100.0, -50.0], rtol=1e-9)
    choice = _budget_choice(df, flip_budget=0.1, psnr_budget=29.0)
    a = choice[choice["material"] == "a"].set_index("criterion")
    # pca beats every other family at each PSNR, so the hull is pca's: 30 dB at 250 B, FLIP 0.05 at 500 B
    assert a.loc["heldout_psnr_db >= 29", "hull_choice"] == "pca(1)@f32"
    assert a.loc["heldout_psnr_db >= 29", "bytes_per_texel"] == 250.0
    assert a.loc["flip_mean <= 0.1", "hull_choice"] == "pca(2)@f32"
    none = _budget_choice(df, flip_budget=0.01, psnr_budget=40.0)
    assert none["hull_choice"].isna().all() and none["bytes_per_texel"].isna().all()


def test_pareto_range_leaves_out_dominated_points():
    # 25 dB at 90 B is beaten by 26 dB at 80 B, and -377 dB at 120 B by everything cheaper
    lo, hi = pareto_range([80.0, 90.0, 120.0, 400.0, 1000.0], [26.0, 25.0, -377.0, 30.0, 31.5])
    assert (lo, hi) == (26.0, 31.5)
    assert pareto_range([10.0, 20.0], [np.nan, np.inf]) == pytest.approx((np.nan, np.nan), nan_ok=True)


def test_bd_rate_table_ranges_are_those_of_the_pareto_points():
    df = _table()
    # a quantised klobe point that blew up (-377 dB at 600 B) and one beaten by a cheaper one (24 dB at 800 B)
    extra = [{"material": m, "family": "klobe", "model": f"klobe({k})", "precision": "u8", "bytes_per_texel": b,
              "bytes_per_texel_1024": b, "heldout_psnr_db": q, "image_psnr_db": q, "flip_mean": 0.3}
             for m in ("a", "b") for k, b, q in ((3, 600.0, -377.0), (4, 800.0, 24.0))]
    bd = _bd_rates(_mark_hulls(pd.concat([df.drop(columns=[c for c in df if c.startswith("hull_")]),
                                          pd.DataFrame(extra)], ignore_index=True)))
    klobe = bd[bd["family"] == "klobe"]
    # klobe's Pareto points are 25, 30 and 33 dB at 500, 1000 and 2000 B; PTM's one point is 30 dB
    assert list(klobe["family_heldout_psnr_range_db"]) == ["25.00..33.00", "25.00..33.00"]
    assert list(bd["ptm_heldout_psnr_range_db"]) == ["30.00..30.00"] * 4
    assert list(bd.loc[bd["family"] == "pca", "family_heldout_psnr_range_db"]) == ["25.00..33.00"] * 2
    # the dominated points change neither the BD-rate nor the range it is taken over
    np.testing.assert_allclose(klobe["bd_rate_heldout_psnr_pct"], [100.0, 100.0], rtol=1e-9)


def test_study_chart_and_section_in_a_tiny_run(runs):
    out, first, _, second, records = runs
    r = second.results.rate_distortion
    t = r.table
    assert set(t["material"]) == {"corduroy"} and set(t["precision"]) == {"f32", "f16", "u8"}
    assert set(t["family"]) == {"lafortune", "ptm", "klobe", "pca"}
    # 1 lafortune + 4 ptm (orders 1..4) + 2 klobe + 2 pca points, each at three precisions
    assert len(t) == 27 and r.frames == 2 and r.size == 16
    assert sorted(t[t["family"] == "ptm"]["model"].unique()) == [f"ptm(order={o})" for o in (1, 2, 3, 4)]
    for col in ("flip_mean", "image_psnr_db", "heldout_psnr_db"):
        assert np.isfinite(t[col]).all() and t[f"hull_{col}"].any()
    assert np.all((t["flip_mean"] >= 0) & (t["flip_mean"] <= 1))
    # float16 halves the stored bytes, 8 bits quarter the per-texel part (plus tables); the amortised figures
    # shrink towards the per-texel part with the texels
    f32, f16, u8 = (t[t["precision"] == p].set_index("model") for p in ("f32", "f16", "u8"))
    np.testing.assert_allclose(f16["bytes_per_texel"], f32["bytes_per_texel"] / 2)
    np.testing.assert_allclose(u8["per_texel_bytes"], f32["per_texel_bytes"] / 4)
    assert np.all(u8["shared_bytes"] > 0) and np.all(u8["bytes_per_texel_1024"] < f16["bytes_per_texel_1024"])
    # rounding costs quality, a little at half precision
    assert np.all(np.abs(f16["heldout_psnr_db"] - f32["heldout_psnr_db"]) < 0.5)
    for larger, smaller in (("bytes_per_texel", "bytes_per_texel_256"), ("bytes_per_texel_256", "bytes_per_texel_1024"),
                            ("bytes_per_texel_1024", "per_texel_bytes")):
        assert np.all(t[larger] >= t[smaller])
    # more lobes: more bytes and a better held-out PSNR
    k = f32.loc[["klobe(lobes=1,select=fixed)", "klobe(lobes=2,select=fixed)"]]
    assert k["bytes_per_texel"].is_monotonic_increasing and k["heldout_psnr_db"].is_monotonic_increasing
    # the second run read every score from the cache
    steps = [x for x in records if x["kind"] == "rate_distortion_image"]
    assert len(steps) == 1 and steps[0]["cached"]
    pd.testing.assert_frame_equal(t, first.results.rate_distortion.table)
    assert pd.read_csv(out / "rd.csv").shape[0] == len(t)
    assert (out / "rd_budget.csv").is_file() and (out / "rd_bd_rate.csv").is_file()
    text = (out / "REPORT.md").read_text()
    assert "## Rate-distortion: bytes per texel against quality" in text
    assert "**corduroy.** On the held-out-PSNR hull, cheapest first:" in text
    assert (out / "rd_corduroy.png").is_file() and "![rd_corduroy.png](rd_corduroy.png)" in text
    assert r.budget.to_markdown(index=False, floatfmt=".4g") in text
    # the section follows the cheapest-model section of the budget study
    assert text.index("## The cheapest model a scene needs") < text.index("## Rate-distortion")
