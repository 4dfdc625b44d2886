"""The held-out-view study (experiments/generalisation.py): one row per model plus the raw floor, cached."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.experiments.config import load_config
from btfbench.experiments.context import RunContext
from btfbench.experiments.generalisation import view_holdout_study
from btfbench.experiments.store import Store


def test_view_holdout_study_rows_floor_and_cache(tmp_path):
    from btfbench.data.synthetic import generate

    cfg = load_config("quick")
    ctx = RunContext(config=cfg, store=Store(tmp_path), out=tmp_path, quick=True)
    ctx.materials["corduroy"] = generate("corduroy", texels=8, seed=0)
    models = [{"id": "ptm"}, {"id": "klobe", "lobes": 1, "select": "fixed"}]
    df = view_holdout_study(ctx, models=models, texels=4)
    assert list(df["model"]) == ["raw", "ptm", "klobe(lobes=1)"]
    assert (df["views_fitted"] == 41).all() and (df["views_heldout"] == 40).all()
    raw = df.iloc[0]
    assert raw["rmse_over_raw"] == pytest.approx(1.0) and raw["heldout_view_rmse"] > 0
    assert np.all(np.isfinite(df["heldout_view_psnr_db"]))
    # a model interpolated between views is no better than interpolating the data itself by much
    assert (df["rmse_over_raw"] > 0.5).all()
    assert (tmp_path / "view_holdout.md").is_file() and (tmp_path / "view_holdout.csv").is_file()
    again = view_holdout_study(ctx, models=models, texels=4)
    assert again.drop(columns="fit_seconds").equals(df.drop(columns="fit_seconds"))
    steps = [r for r in ctx.store.records if r["kind"] == "view_holdout"]
    assert [r["cached"] for r in steps] == [False] * 3 + [True] * 3
