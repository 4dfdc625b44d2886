"""Stage sharing between fits (btfbench.fitting.memo): klobe's k-lobe fits continue from the stages of fewer lobes
with the same result bit for bit, and their records charge the time of the stages they reused."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data import synthetic
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.memo import StageMemo, content_key
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import get_model

# 4 views x 6 x 6 texels: 144 fields, a one-loop fit; chunk_texels=12: three tiles on two fit threads.
OPTIONS = FitOptions(lm=LMOptions(max_iter=30), chunk_texels=12, threads=2)


@pytest.fixture(scope="module")
def btf():
    return synthetic.generate("corduroy", texels=8, seed=3).subset(views=[0, 9, 30, 60], y=slice(0, 6),
                                                                  x=slice(0, 6))


def _same(a, b):
    for name in a.params:
        np.testing.assert_array_equal(a.params[name], b.params[name], err_msg=name)
    for name in a.stats:
        np.testing.assert_array_equal(a.stats[name], b.stats[name], err_msg=name)


@pytest.fixture(scope="module")
def scratch(btf):
    """klobe k = 1, 2, 3 and k = 3 with select="cv", each fitted without a memo."""
    return {label: fit_btf(get_model("klobe", **kw), btf, OPTIONS)
            for label, kw in [("k1", {"lobes": 1}), ("k2", {"lobes": 2}), ("k3", {"lobes": 3}),
                              ("cv3", {"lobes": 3, "select": "cv"})]}


def test_fits_continued_from_fewer_lobes_equal_fits_from_scratch(btf, scratch):
    memo = StageMemo()
    chained = {}
    for label, kw in [("k1", {"lobes": 1}), ("k2", {"lobes": 2}), ("k3", {"lobes": 3}),
                      ("cv3", {"lobes": 3, "select": "cv"})]:
        chained[label] = fit_btf(get_model("klobe", **kw), btf, OPTIONS, memo=memo)
        _same(chained[label], scratch[label])
    assert memo.nbytes > 0
    # k = 1 had nothing to continue from; k = 2 continued from k = 1, k = 3 from k = 2 (the first fit to store a
    # stage keeps it), cv3's main stages from k = 3 (its CV folds are its own)
    assert "continued_from" not in chained["k1"].record
    assert [s["label"] for s in chained["k2"].record["continued_from"]] == [chained["k1"].record["label"]]
    assert [s["label"] for s in chained["k3"].record["continued_from"]] == [chained["k2"].record["label"]]
    assert [s["label"] for s in chained["cv3"].record["continued_from"]] == [chained["k3"].record["label"]]


def test_continued_fit_time_adds_the_reused_fits_time(btf):
    memo = StageMemo()
    one = fit_btf(get_model("klobe", lobes=1), btf, OPTIONS, memo=memo)
    two = fit_btf(get_model("klobe", lobes=2), btf, OPTIONS, memo=memo)
    rec = two.record
    assert rec["continued_from"] == [{"label": one.record["label"], "fit_wall_s": one.record["fit_wall_s"],
                                      "compile_s": one.record["compile_s"]}]
    assert rec["fit_wall_s"] == pytest.approx(rec["own_wall_s"] + one.record["fit_wall_s"], rel=1e-12)
    assert rec["compile_s"] == pytest.approx(rec["own_compile_s"] + one.record["compile_s"], rel=1e-12)
    # a fit that reuses every stage it needs still charges the fit that made them
    again = fit_btf(get_model("klobe", lobes=2), btf, OPTIONS, memo=memo)
    assert [s["label"] for s in again.record["continued_from"]] == [rec["label"]]
    assert again.record["fit_wall_s"] > rec["fit_wall_s"]


def test_states_of_other_data_or_settings_are_not_reused(btf):
    memo = StageMemo()
    fit_btf(get_model("klobe", lobes=1), btf, OPTIONS, memo=memo)
    other = FitOptions(lm=LMOptions(max_iter=29), chunk_texels=12, threads=2)
    assert "continued_from" not in fit_btf(get_model("klobe", lobes=2), btf, other, memo=memo).record
    brighter = btf.__class__(btf.data * np.float32(1.5), btf.view_sampling, btf.light_sampling, name="brighter")
    assert "continued_from" not in fit_btf(get_model("klobe", lobes=2), brighter, OPTIONS, memo=memo).record
    capped = get_model("klobe", lobes=2, peak_max=2.0)
    assert "continued_from" not in fit_btf(capped, btf, OPTIONS, memo=memo).record


def test_unfinished_fits_are_not_served_and_the_cap_drops_the_oldest():
    memo = StageMemo(max_bytes=3 * 400)
    first = memo.session("first")
    for i in range(4):
        first.put(f"key{i}", 1, (np.zeros(100, np.float32),))  # 400 bytes each: key0 is dropped
    reader = memo.session("reader")
    assert reader.stages("key1", 3) == []  # "first" has not finished
    first.finish(2.0, 0.5)
    assert reader.stages("key0", 3) == [] and len(reader.stages("key3", 3)) == 1
    assert reader.continued_from() == [{"label": "first", "fit_wall_s": 2.0, "compile_s": 0.5}]
    assert memo.nbytes == 1200
    assert first.stages("key3", 1) == []  # a fit's own states are not served back to it


def test_content_key_tells_arrays_apart():
    a = np.arange(6, dtype=np.float32)
    assert content_key(a) == content_key(a.copy())
    assert content_key(a) != content_key(a.astype(np.float64))
    assert content_key(a) != content_key(a.reshape(2, 3))
    assert content_key(a, 1) != content_key(a, 2)
