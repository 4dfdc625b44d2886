"""``services.score_fit(precision=...)``: the fit as the shader stores it is scored, and cached apart from f32."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.experiments.config import load_config
from btfbench.experiments.context import RunContext
from btfbench.experiments.services import score_fit
from btfbench.experiments.store import Store


def test_score_fit_scores_the_stored_precision(tmp_path):
    from btfbench.data.directions import ubo2003
    from btfbench.data.synthetic import generate
    from btfbench.fitting.evaluation import score
    from btfbench.gpu.storage import stored_fit
    from btfbench.models.testing import random_fit

    ctx = RunContext(config=load_config("quick"), store=Store(tmp_path), out=tmp_path, quick=True)
    btf = generate("corduroy", texels=8, seed=0)
    fit = random_fit("ptm", ubo2003(), 8, 8, np.random.default_rng(0))
    key = {"fit": "ptm-random"}
    f32 = score_fit(ctx, "corduroy", btf, fit, key, "ptm")
    u8 = score_fit(ctx, "corduroy", btf, fit, key, "ptm", precision="u8")
    expected = score(btf, stored_fit(fit, "u8"))
    assert u8["rmse"] == pytest.approx(expected["rmse"], rel=1e-6)
    assert u8["rmse"] != pytest.approx(f32["rmse"], rel=1e-6)
    assert score_fit(ctx, "corduroy", btf, fit, key, "ptm", precision="u8")["rmse"] == u8["rmse"]   # cached
    raw = random_fit("raw", ubo2003(), 8, 8, np.random.default_rng(0))
    with pytest.raises(ValueError, match="model raw has no u8 storage"):
        score_fit(ctx, "corduroy", btf, raw, {"fit": "raw"}, "raw", precision="u8")
