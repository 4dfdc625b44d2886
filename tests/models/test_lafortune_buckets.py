"""Lafortune pads its merged sample rows to a bucket (``btfbench.models.lafortune.row_bucket``): the solves of
fits on a subset of the lights or views run the programs compiled for the full 81 x 81 fit, and the padding (rows
of weight 0, skipped by the LM's traced chunk count) does not change the fit.  It pads the problems of each LM
call to a bucket too (``problem_bucket``): fits of other texel counts run the same programs, and the padding
problems (done before their first step) do not change the fit."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.synthetic import generate
from btfbench.fitting.compile_clock import compile_clock
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import buckets, get_model, lafortune_terms
from btfbench.fitting.solvers import lanes
from btfbench.models.lafortune import (COARSE_MIN_ROW_CHUNKS, MIN_PROBLEMS, MIN_ROW_CHUNKS, RESIDUAL_CHUNK,
                                       problem_bucket, row_bucket)

OPTIONS = FitOptions(lm=LMOptions(max_iter=30), threads=1)


def _mask(n: int) -> tuple[bool, ...]:
    """``n`` of the 81 lights, spread over the list."""
    return tuple(bool(b) for b in np.isin(np.arange(81), np.linspace(0, 80, n).astype(int)))


def _exact(rows: int, min_chunks: int = MIN_ROW_CHUNKS, chunk: int = RESIDUAL_CHUNK) -> int:
    return rows


def test_row_bucket():
    full = MIN_ROW_CHUNKS * RESIDUAL_CHUNK
    assert row_bucket(1529) == row_bucket(1) == row_bucket(1000) == full == 1944
    assert row_bucket(full + 1) == 2 * full and row_bucket(11_500) == 64 * RESIDUAL_CHUNK
    # The coarse stage shares the full stage's bucket, so both run one compiled LM round per parameter count.
    assert row_bucket(780, COARSE_MIN_ROW_CHUNKS) == row_bucket(550, COARSE_MIN_ROW_CHUNKS) == full


@pytest.fixture(scope="module")
def btf():
    return generate("corduroy", texels=8).subset(y=slice(0, 4), x=slice(0, 4))


def test_padded_rows_fit_equals_unpadded_fit(btf, monkeypatch):
    """The padded fit is the unpadded one up to float round-off, which can move an ill-conditioned Lafortune
    fit to a neighbouring point of the same loss: the mean loss within 1e-3 relative, each texel's within 1e-2
    (measured: 15 of 16 texels within 1e-3, one at 1.3e-3)."""
    model = get_model("lafortune", lobes=1)
    padded = fit_btf(model, btf, OPTIONS)
    with monkeypatch.context() as m:
        m.setattr(lafortune_terms, "row_bucket", _exact)  # where pad_rows looks it up
        plain = fit_btf(model, btf, OPTIONS)
    np.testing.assert_allclose(padded.stats["loss"], plain.stats["loss"], rtol=1e-2, atol=1e-9)
    np.testing.assert_allclose(np.mean(padded.stats["loss"]), np.mean(plain.stats["loss"]), rtol=1e-3)
    np.testing.assert_array_equal(padded.stats["fallback"], plain.stats["fallback"])


def test_problem_bucket():
    assert MIN_PROBLEMS == 256
    assert problem_bucket(1) == problem_bucket(48) == problem_bucket(256) == 256
    assert problem_bucket(257) == 512 and problem_bucket(768) == 1024 and problem_bucket(8190) == 8192


def test_padded_problems_fit_equals_unpadded_fit_and_other_sizes_share_its_programs(btf, monkeypatch):
    """Padded to 256 problems per call, the fit is the unpadded one up to float round-off (the tolerances of the
    padded rows above); a fit of another texel count in the same bucket then compiles no LM program (the LM
    evaluates its starts in its lanes, and the lanes refilled on the device are compiled per padded count)."""
    model = get_model("lafortune", lobes=1)
    padded = fit_btf(model, btf, OPTIONS)
    with monkeypatch.context() as m:
        m.setattr(buckets, "MIN_PROBLEMS", 1)  # where problem_bucket looks it up
        plain = fit_btf(model, btf, OPTIONS)
    np.testing.assert_allclose(padded.stats["loss"], plain.stats["loss"], rtol=1e-2, atol=1e-9)
    np.testing.assert_allclose(np.mean(padded.stats["loss"]), np.mean(plain.stats["loss"]), rtol=1e-3)
    np.testing.assert_array_equal(padded.stats["fallback"], plain.stats["fallback"])
    def lm_programs():  # the device-refilled lanes (compiled per padded problem count) and the host's rounds
        return lanes._device_lanes._cache_size() + lanes._lm_lanes._cache_size()

    compiled = lm_programs()
    fit_btf(model, btf.subset(y=slice(0, 2), x=slice(0, 3)), OPTIONS)  # 6 texels instead of 16
    assert lm_programs() == compiled


@pytest.mark.slow  # 10 s: `pytest -m slow` and CI; the padded-rows fit above checks the buckets by default
def test_light_and_view_subsets_reuse_the_full_fits_programs(btf, monkeypatch):
    """After the full fit, a fit on 27 of the lights compiles nothing here (host arrays reach the device without a
    program per shape: btfbench.fitting.transfer); without the buckets it compiles its solves again (the coarse and
    the full LM rounds and the losses of the starts: 3 compiles)."""
    model = get_model("lafortune", lobes=1)
    fit_btf(model, btf, OPTIONS)
    with compile_clock() as bucketed:
        fit_btf(model, btf, FitOptions(lm=OPTIONS.lm, threads=1, light_mask=_mask(27)))
    with monkeypatch.context() as m:
        m.setattr(lafortune_terms, "row_bucket", _exact)  # where pad_rows looks it up
        with compile_clock() as exact:
            fit_btf(model, btf, FitOptions(lm=OPTIONS.lm, threads=1, light_mask=_mask(29)))
    assert bucketed.compiles + 3 <= exact.compiles, (bucketed.compiles, exact.compiles)
