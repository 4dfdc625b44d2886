"""Large fits leave memory once scored and come back from the fit cache with the same values."""

import numpy as np
import pandas as pd

from btfbench.experiments import context, services
from btfbench.experiments.context import FitCache, fit_nbytes
from btfbench.experiments.runner import run


def _arrays(fit):
    return {**{f"p.{k}": v for k, v in fit.params.items()}, **{f"s.{k}": v for k, v in fit.stats.items()},
            "colour": fit.colour}


def test_spilled_fits_are_read_back_with_the_same_values(tmp_path, monkeypatch):
    kept = run("quick", out=tmp_path / "kept", materials_override={"texels": 8}, models_filter=["ptm", "klobe(lobes=1)"],
               sections=("table1",))
    monkeypatch.setattr(services, "SPILL_BYTES", 0)  # every cached fit spilled
    spilled = run("quick", out=tmp_path / "spilled", materials_override={"texels": 8},
                  models_filter=["ptm", "klobe(lobes=1)"], sections=("table1",))
    assert [e._fit for e in spilled.entries] == [None] * len(spilled.entries)
    assert all(e._fit is not None for e in kept.entries)
    for a, b in zip(kept.entries, spilled.entries):
        assert a.spec.label == b.spec.label and a.score == b.score
        fa, fb = _arrays(a.fit), _arrays(b.fit)
        assert fa.keys() == fb.keys()
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    a, b = (pd.read_csv(tmp_path / name / "table1.csv") for name in ("kept", "spilled"))
    untimed = [c for c in a.columns if "seconds" not in c]
    pd.testing.assert_frame_equal(a[untimed], b[untimed])


def test_the_fit_cache_keeps_the_most_recent_fits_within_its_budget():
    class Fake:
        def __init__(self, n):
            self.params, self.stats, self.colour = {"a": np.zeros(n, np.uint8)}, {}, None

    loads = []

    def loader(name, n):
        def load():
            loads.append(name)
            return Fake(n)
        return load

    cache = FitCache(budget=100)
    for name in ("a", "b", "a", "c", "a", "b"):
        cache.get(name, loader(name, 40))
    # a, b fit (80); c evicts the least recent (b); a is kept; b is read again and evicts c
    assert loads == ["a", "b", "c", "b"]
    assert fit_nbytes(Fake(7)) == 7
    big = FitCache(budget=10)
    assert big.get("x", loader("x", 50)).params["a"].size == 50  # one fit over the budget is still returned
    assert context.SPILL_BYTES > 0
