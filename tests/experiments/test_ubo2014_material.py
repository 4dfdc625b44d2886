"""An experiment config naming a UBO2014 ``.btf`` file as a material (``[materials.x] path = "..."``): a tiny
run of every section on 151 x 151 Dome 1 data (8 x 8 texels, written by our DFMF writer) writes its tables."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from btfbench.data import synthetic
from btfbench.data.io.ubo2014_write import write_btf
from btfbench.experiments.runner import run

CONFIG = '''name = "ubo2014-tiny"
table1_models = ["ptm", "raw"]

[materials.dome]
path = "{path}"

[[models]]
id = "ptm"

[[models]]
id = "raw"

[fit]
max_iter = 5

[renders]
scenes = ["sphere"]
size = 32
view = [60, 30]
light = [40, 120]

[stability]
texels = 8
noise = [0.0]
sparse_lights = 27
models = ["ptm"]

[budget]
mean_abs_luminance_error = 0.01
delta_e2000 = 1.0

[real_data]
enabled = true
holdout = 0.2
max_size = 8
models = [{{ id = "ptm" }}]

[synthesis]
sample = 8
size = 12
'''


@pytest.fixture(scope="module")
def dome_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("ubo2014run")
    btf = synthetic.generate("lafortune", texels=8, sampling="ubo2014", seed=0)
    src = write_btf(btf, d / "dome.btf", fmt="DFMF", colour_model=1, scalar_size=2, components=[8, 4, 4])
    cfg = d / "cfg.toml"
    cfg.write_text(CONFIG.format(path=src))
    out = d / "out"
    return out, run(cfg, out=out)


def test_a_btf_material_runs_and_writes_its_tables(dome_run):
    out, ctx = dome_run
    btf = ctx.materials["dome"]
    assert (btf.n_views, btf.n_lights, btf.height, btf.width) == (151, 151, 8, 8)
    assert btf.meta.get("source") == "ubo2014"
    t1 = pd.read_csv(out / "table1.csv")
    assert set(t1["material"]) == {"dome"} and {"ptm", "raw"} <= set(t1["model"])
    assert np.isfinite(t1["mean_abs_luminance_error"]).all()
    assert (t1[t1["model"] == "raw"]["mean_abs_luminance_error"] < 1e-6).all()
    for name in ("table1.md", "REPORT.md", "records.jsonl", "asymmetry.csv", "budget_choice.csv"):
        assert (out / name).is_file(), name
    records = [json.loads(x) for x in (out / "records.jsonl").read_text().splitlines()]
    fits = [r for r in records if r["kind"] == "fit" and r.get("material") == "dome"]
    assert fits and all(r["data_hash"].startswith("sha256:") for r in fits)
    assert not list(out.rglob(".*partial*"))
