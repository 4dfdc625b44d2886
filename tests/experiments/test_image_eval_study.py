"""The runner's image-space evaluation study (``[image_eval]``) and its REPORT.md section, at tiny sizes."""

import math

import numpy as np
import pandas as pd
import pytest

from btfbench.data.errors import BTFFormatError
from btfbench.experiments.config import load_config
from btfbench.experiments.image_eval_study import SUMMARY_COLUMNS, _findings, flip_errors, image_eval_section


@pytest.mark.parametrize("name, frames, size", [("quick", 4, 64), ("table1", 12, 256), ("paper", 12, 256)])
def test_shipped_configs_run_the_study(name, frames, size):
    cfg = load_config(name).image_eval
    assert (cfg["frames"], cfg["size"]) == (frames, size)
    if name == "table1":   # the clean renderings only
        assert cfg["materials"] == ["corduroy", "knitted_wool", "proposte"]


_MINIMAL = """name = "c"
[materials.flat]
synthetic = "flat"
texels = 8
[[models]]
id = "ptm"
"""


@pytest.mark.parametrize("section, fragment", [
    ("[image_eval]\nframes = 0", "[image_eval] frames: 0 lies outside [1, 1000]"),
    ("[image_eval]\nsize = 'big'", "[image_eval] size: expected an integer"),
    ("[image_eval]\ndevice = 'tpu'", "[image_eval] device: 'tpu' is not one of"),
    ("[image_eval]\nexposure = 2", "[image_eval]: unknown keys ['exposure']"),
    ("[image_eval]\nmodels = ['klobe(lobes=9)']", "[image_eval] models: ['klobe(lobes=9)'] not among the config's"),
    ("[image_eval]\nmaterials = ['velvet']", "[image_eval] materials: ['velvet'] not among the config's"),
    ("[budget]\nflip = -1.0", "[budget] flip: must be > 0"),
    ("[renders]\nfilter = 'cubic'", "[renders] filter: 'cubic' is not one of"),
])
def test_bad_image_eval_settings_are_one_clear_error(tmp_path, section, fragment):
    path = tmp_path / "c.toml"
    path.write_text(_MINIMAL + section + "\n")
    with pytest.raises(BTFFormatError, match="c.toml") as err:
        load_config(path)
    assert fragment in str(err.value)
    path.write_text(_MINIMAL + "[image_eval]\nmodels = ['ptm']\nmaterials = ['flat']\n")
    assert load_config(path).image_eval == {"models": ["ptm"], "materials": ["flat"]}


def test_study_and_section_in_a_tiny_run(runs):
    out, first, _, second, records = runs
    r = second.results.image_eval
    models = {e.spec.label for e in second.entries}
    assert r.frames == 2 and r.size == 16 and set(r.table["material"]) == set(second.materials)
    assert len(r.table) == len(second.materials) * len(models) and set(r.table["model"]) == models
    assert len(r.per_frame) == 2 * len(r.table)
    flip = r.table["flip_mean"].to_numpy()
    assert np.all((flip >= 0) & (flip <= 1)) and np.all(r.table["flip_worst"] >= r.table["flip_mean"] - 1e-9)
    assert np.all(r.table.loc[r.table["model"] == "raw", "flip_mean"] > 0)   # off the grid: interpolation costs
    assert r.table["view_interpolated"].dtype == bool
    # the second run reads the first's cached steps and draws the same figures
    steps = [x for x in records if x["kind"] == "image_eval"]
    assert len(steps) == len(second.materials) and all(x["cached"] for x in steps)
    pd.testing.assert_frame_equal(r.table, first.results.image_eval.table)
    text = (out / "REPORT.md").read_text()
    assert "## Image-space evaluation at unmeasured directions" in text
    assert r.table.drop(columns=["model_id", "view_interpolated"]).to_markdown(index=False, floatfmt=".4g") in text
    for m in second.materials:
        assert (out / f"image_eval_{m}.png").is_file() and f"![image_eval_{m}.png](image_eval_{m}.png)" in text
        assert f"**{m}.** Lowest mean FLIP:" in text
    assert pd.read_csv(out / "image_eval.csv").shape[0] == len(r.table)
    assert pd.read_csv(out / "image_eval_frames.csv").shape[0] == len(r.per_frame)
    # the section sits between the renders and the speed/memory charts
    assert text.index("## Renders through") < text.index("## Image-space") < text.index("## Speed and memory")
    errors = flip_errors(second)
    assert list(errors.columns) == ["material", "model", "flip_mean", "bytes_per_texel"]
    # the budget and the speed/memory charts use the FLIP mean as a further error
    b = second.results.budget
    flip_rows = b.choice[b.choice["criterion"] == f"flip_mean <= {b.flip_budget:g}"]
    assert b.flip_budget == 0.1 and len(flip_rows) == len(second.materials)
    for row in flip_rows.itertuples():
        ok = r.table[(r.table["material"] == row.material) & (r.table["flip_mean"] <= b.flip_budget)]
        if len(ok):   # the cheapest model within the FLIP budget, by the table's bytes per texel
            assert row.cheapest_model == ok.sort_values("bytes_per_texel")["model"].iloc[0]
            assert math.isclose(row.error, float(ok.sort_values("bytes_per_texel")["flip_mean"].iloc[0]))
        else:
            assert pd.isna(row.cheapest_model)
    assert "mean FLIP of the image-space evaluation's frames <= 0.1" in text
    assert set(second.results.pareto.table["error"]) == {"mean_abs_luminance_error", "flip_mean"}
    assert "Pareto-optimal (fit time vs mean FLIP in image space)" in text


def test_no_section_without_the_study():
    class Ctx:
        class results:
            image_eval = None
    assert image_eval_section(Ctx) == ""


def _table(flips: dict, interpolated=("klobe(lobes=2)", "ptm")):
    return pd.DataFrame([{"material": "m", "model": k, "model_id": k.split("(")[0],
                          "view_interpolated": k in interpolated or k == "raw", "flip_mean": v,
                          "flip_worst": v * 1.5, **{c: math.nan for c in SUMMARY_COLUMNS[2:]}}
                         for k, v in flips.items()])


def test_findings_state_the_ordering_and_what_sets_the_error():
    text = _findings(_table({"klobe(lobes=2)": 0.05, "ptm": 0.08, "lafortune(lobes=2)": 0.12, "raw": 0.048}))[0]
    assert "Lowest mean FLIP: raw (0.0480" in text and "klobe < PTM < Lafortune holds in image space" in text
    assert "1 lies within 10 % of it or below (klobe(lobes=2))" in text
    assert "Evaluated at the exact view instead (no view interpolation): lafortune(lobes=2) 0.1200." in text
    text = _findings(_table({"klobe(lobes=2)": 0.09, "ptm": 0.08, "lafortune(lobes=2)": 0.12, "raw": 0.01}))[0]
    assert "does NOT hold" in text and "none lies within 10 % of it" in text


def test_measured_capture_is_refitted_on_the_training_split(tmp_path):
    """A measured-like capture has no truth off its grid: its models are fitted again without the protocol's
    held-out samples and scored on plane frames at held-out (view, light) pairs."""
    import json

    from btfbench.experiments.runner import run

    path = tmp_path / "m.toml"
    path.write_text('name = "m"\n[materials.flat_measured]\nsynthetic = "flat"\ntexels = 8\nmeasured = true\n'
                    '[[models]]\nid = "ptm"\n[[models]]\nid = "raw"\n[fit]\nmax_iter = 5\n'
                    '[image_eval]\nframes = 2\nsize = 12\n')
    ctx = run(path, out=tmp_path / "out", sections=("table1", "image_eval"))
    r = ctx.results.image_eval
    info = r.info["flat_measured"]
    assert info["data"]["truth"] == "measured" and {f["scene"] for f in info["frames"]} == {"plane"}
    assert list(r.table["model"]) == ["ptm", "raw"] and np.all(r.table["flip_mean"] > 0)
    records = [json.loads(x) for x in (tmp_path / "out" / "records.jsonl").read_text().splitlines()]
    material = ctx.materials["flat_measured"].content_hash
    train = {x["label"]: x["data_hash"] for x in records if x.get("tag") == "image_eval-train"}
    assert set(train) == {"ptm", "raw"} and material not in train.values()
