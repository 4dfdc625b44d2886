"""A config with a clean and a measured-like capture of one material: Table 1 side by side with the paper's.

The run fits PTM only (a pseudo-inverse: the run stays fast); the ratio columns are checked on hand-built
entries (:func:`btfbench.experiments.tables.clean_vs_measured`).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from btfbench.data import synthetic
from btfbench.data.io import load_native
from btfbench.data.synthetic.measured import measured_settings
from btfbench.data.io.images import decode_lut
from btfbench.experiments.runner import run
from btfbench.experiments.tables import PAPER_TABLE1

PREPARE = synthetic.prepare

CONFIG = '''name = "measured-tiny"
table1_models = ["ptm"]

[materials.corduroy]
synthetic = "corduroy"
texels = 8

[materials.corduroy_measured]
synthetic = "corduroy"
texels = 8
measured = { jpeg_quality = 75 }

[[models]]
id = "ptm"
'''


@pytest.fixture(scope="module")
def measured_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("measuredrun")
    cfg = d / "cfg.toml"
    cfg.write_text(CONFIG)
    out = d / "out"
    rendered = []
    with pytest.MonkeyPatch.context() as mp:  # count the renderings: the measured capture reuses the clean one
        mp.setattr(synthetic, "prepare", lambda *a, **kw: rendered.append(a[0]) or PREPARE(*a, **kw))
        ctx = run(cfg, out=out, sections=("table1",))
    ctx.renderings = rendered
    return out, ctx


def test_measured_capture_is_the_capture_of_the_cached_clean_rendering(measured_run):
    """Rendered once (the clean material); the measured-like one captured from the clean one in the cache, value
    for value what a generation from scratch gives."""
    _, ctx = measured_run
    assert ctx.renderings == ["corduroy"]
    direct = synthetic.generate("corduroy", texels=8, measured=measured_settings({"jpeg_quality": 75}))
    meas = ctx.materials["corduroy_measured"]
    assert np.array_equal(np.asarray(meas.data), direct.data) and meas.content_hash == direct.content_hash
    assert {k: v for k, v in meas.meta.items() if k != "path"} == json.loads(json.dumps(direct.meta))
    assert sorted(meas.truth) == sorted(direct.truth)
    assert all(np.array_equal(meas.truth[k], direct.truth[k]) for k in direct.truth)


def test_measured_capture_is_generated_and_cached_apart(measured_run):
    out, ctx = measured_run
    clean, meas = ctx.materials["corduroy"], ctx.materials["corduroy_measured"]
    assert clean.content_hash != meas.content_hash
    assert np.isin(np.asarray(meas.data), decode_lut(8)).all() and not np.isin(np.asarray(clean.data),
                                                                                decode_lut(8)).all()
    assert meas.meta["measured"]["jpeg_quality"] == 75 and "measured" not in clean.meta
    stores = sorted(p.name for p in (out / "cache" / "data").iterdir())
    assert len(stores) == 2 and sum(name.startswith("corduroy-measured-8-") for name in stores) == 1
    assert load_native(out / "cache" / "data" / next(n for n in stores if "measured" in n)).truth[
        "registration_shift_px"].shape == (81, 2)
    records = [json.loads(x) for x in (out / "records.jsonl").read_text().splitlines()]
    gen = {r["material"]: r for r in records if r["kind"] == "generate"}
    assert gen["corduroy"]["measured"] is None and gen["corduroy_measured"]["measured"]["photons"] == 10000.0


def test_table1_clean_and_measured_side_by_side_with_the_paper(measured_run):
    out, ctx = measured_run
    t1 = ctx.results.table1
    side = t1.clean_vs_measured
    assert side is not None and len(side) == 1
    on_disk = pd.read_csv(out / "table1_clean_vs_measured.csv")
    row, disk = side.iloc[0], on_disk.iloc[0]
    err = t1.entries.set_index(["material", "model"])["mean_abs_luminance_error"]
    assert (row["clean"], row["measured-like"]) == ("corduroy", "corduroy_measured")
    assert row["ptm clean"] == err[("corduroy", "ptm")]
    assert row["ptm measured-like"] == err[("corduroy_measured", "ptm")]
    assert row["ptm paper"] == PAPER_TABLE1["corduroy"]["ptm"]
    assert disk["ptm measured-like"] == pytest.approx(row["ptm measured-like"], rel=1e-5)
    # The measured-like capture is harder to fit than the clean rendering it came from.
    assert row["ptm measured-like"] > row["ptm clean"]
    entries = t1.entries.set_index("material")
    assert entries.loc["corduroy_measured", "capture"] == "measured-like"
    assert entries.loc["corduroy", "capture"] == "clean"
    assert entries.loc["corduroy_measured", "paper_material"] == "corduroy"
    assert entries.loc["corduroy_measured", "paper_value"] == PAPER_TABLE1["corduroy"]["ptm"]
    layout = t1.paper_layout.set_index("material")
    assert (layout["ptm (paper)"] == PAPER_TABLE1["corduroy"]["ptm"]).all()  # the measured-like row too
    text = (out / "REPORT.md").read_text()
    assert "### Clean and measured-like captures side by side" in text
    assert side.to_markdown(index=False, floatfmt=".4g") in text


def test_ratio_columns_against_klobe_k2():
    from types import SimpleNamespace

    from btfbench.experiments.config import MaterialSpec
    from btfbench.experiments.tables import clean_vs_measured

    materials = [MaterialSpec("wool", synthetic="knitted_wool"), MaterialSpec("flat", synthetic="flat"),
                 MaterialSpec("wool_m", synthetic="knitted_wool", measured=True)]
    ctx = SimpleNamespace(config=SimpleNamespace(materials=materials))
    df = pd.DataFrame({"material": ["wool", "wool", "wool_m", "wool_m", "flat"],
                       "model": ["ptm", "klobe(lobes=2)", "ptm", "klobe(lobes=2)", "ptm"],
                       "mean_abs_luminance_error": [0.02, 0.008, 0.03, 0.02, 0.01]})
    side = clean_vs_measured(ctx, df, ["ptm", "klobe(lobes=2)"])
    assert list(side["material"]) == ["knitted_wool"]  # flat has no measured-like twin
    r = side.iloc[0]
    assert r["ptm / klobe(lobes=2) clean"] == pytest.approx(2.5)
    assert r["ptm / klobe(lobes=2) measured-like"] == pytest.approx(1.5)
    assert r["ptm / klobe(lobes=2) paper"] == pytest.approx(0.05183 / 0.03334)
    assert "klobe(lobes=2) / klobe(lobes=2) clean" not in side.columns
