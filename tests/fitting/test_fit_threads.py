"""Fit threads (``FitOptions.threads``): tiles fitted side by side give the very fit of one thread, errors and
compile time come back from the worker threads, and the thread count follows the cores and the tiles."""

from __future__ import annotations

import threading
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.data import synthetic
from btfbench.fitting.compile_clock import compile_clock, counting_into, open_clocks
from btfbench.fitting.driver import fit_btf, fit_threads, resolved_fit_options
from btfbench.fitting.options import INDEPENDENT_CHUNK_TEXELS, STREAM_CHUNK_TEXELS, FitOptions, LMOptions
from btfbench.models import get_model
from btfbench.models.ptm import PTM


@pytest.fixture(scope="module")
def material():
    """An 8 x 8 corduroy on 6 views (all 81 lights): 8 tiles of one row at ``chunk_texels=8``."""
    return synthetic.generate("corduroy", texels=8, seed=0).subset(views=[0, 7, 20, 33, 50, 70])


@pytest.mark.parametrize("model_id, options", [("klobe", {"lobes": 2}), ("ptm", {}), ("lafortune", {"lobes": 1})])
def test_threads_give_the_fit_of_one_thread_bit_for_bit(material, model_id, options):
    model = get_model(model_id, **options)
    lm = LMOptions(max_iter=30)
    one = fit_btf(model, material, FitOptions(lm=lm, chunk_texels=8, threads=1))
    three = fit_btf(model, material, FitOptions(lm=lm, chunk_texels=8, threads=3))
    assert one.record["fit_threads"] == 1 and three.record["fit_threads"] == 3
    for name in one.params:
        assert np.array_equal(one.params[name], three.params[name]), name
    for name in one.stats:
        assert np.array_equal(one.stats[name], three.stats[name]), name
    assert np.array_equal(one.colour, three.colour)
    assert one.record["fit_options"] == three.record["fit_options"]  # threads is not an option of the result


class _FailsOnce(PTM):
    """PTM whose first chunk raises (a stand-in for a model that crashes on one tile)."""

    lock = threading.Lock()
    failed: ClassVar[list] = []

    def fit_chunk(self, lum, views, lights, options):
        if threading.current_thread() is threading.main_thread():
            raise AssertionError("with threads > 1 the tiles are fitted in worker threads")
        with self.lock:
            first = not self.failed
            self.failed.append(True)
        if first:
            raise RuntimeError("model failed on a tile")
        return super().fit_chunk(lum, views, lights, options)


def test_an_error_in_a_worker_thread_is_raised_by_the_fit(material):
    with pytest.raises(RuntimeError, match="model failed on a tile"):
        fit_btf(_FailsOnce(), material, FitOptions(chunk_texels=8, threads=2))


def test_worker_threads_count_their_compiles_into_the_callers_clock():
    fn = jax.jit(lambda x: jnp.tanh(x) * 3.0 + x ** 2)
    with compile_clock() as clock:
        clocks = open_clocks()

        def worker():
            with counting_into(clocks):
                fn(jnp.ones(7)).block_until_ready()

        t = threading.Thread(target=worker)
        t.start()
        t.join()
    assert clock.compiles >= 1 and clock.seconds > 0.0
    with compile_clock() as later:  # the worker's clock stack was left clean
        pass
    assert later.compiles == 0


def test_overlapping_compiles_count_once():
    from btfbench.fitting.compile_clock import CompileClock

    c = CompileClock()
    c._intervals = [(0.0, 2.0), (1.0, 3.0), (5.0, 6.0), (5.2, 5.5)]
    assert c.seconds == pytest.approx(4.0)


def test_thread_count_follows_the_option_the_cores_and_the_tiles(monkeypatch):
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert fit_threads(FitOptions(threads=0), 10) == 3
    assert fit_threads(FitOptions(threads=0), 2) == 2
    assert fit_threads(FitOptions(threads=5), 10) == 5
    assert fit_threads(FitOptions(threads=5), 1) == 1


def test_unset_chunk_follows_the_kind_of_model():
    assert resolved_fit_options(get_model("klobe")).chunk_texels == INDEPENDENT_CHUNK_TEXELS
    assert resolved_fit_options(get_model("pca")).chunk_texels == STREAM_CHUNK_TEXELS
    assert resolved_fit_options(get_model("ptm"), FitOptions(chunk_texels=77)).chunk_texels == 77
    assert "threads" not in FitOptions(threads=4).to_json()


def test_a_one_tile_klobe_fit_solves_its_batches_on_the_lent_threads(material, monkeypatch):
    """One tile (the default chunk holds all 64 texels): the driver lends its fit threads to klobe, which solves
    its batches (3 of 128 fields here) side by side, with the fit memo session of the calling thread; the fit is
    the one of one thread bit for bit."""
    import btfbench.models.klobe_fit as klobe_fit
    from btfbench.fitting.memo import StageMemo

    monkeypatch.setattr(klobe_fit, "MAX_BATCH", 128)  # 384 fields: batches of 128
    seen = set()
    original = klobe_fit._fit_batch

    def spy(*args, **kwargs):
        seen.add(threading.current_thread().name)
        return original(*args, **kwargs)

    monkeypatch.setattr(klobe_fit, "_fit_batch", spy)
    lm = LMOptions(max_iter=30)
    one = fit_btf(get_model("klobe", lobes=2, select="fixed"), material, FitOptions(lm=lm, threads=1))
    assert one.record["fit_threads"] == 1 and one.record["lent_threads"] == 1
    assert seen == {threading.current_thread().name}
    seen.clear()
    memo = StageMemo()
    fit_btf(get_model("klobe", lobes=1, select="fixed"), material, FitOptions(lm=lm, threads=2), memo=memo)
    two = fit_btf(get_model("klobe", lobes=2, select="fixed"), material, FitOptions(lm=lm, threads=2), memo=memo)
    assert two.record["fit_threads"] == 1 and two.record["lent_threads"] == 2
    assert len(seen) == 2 and all(name.startswith("btfbench-batch") for name in seen)
    assert [s["label"] for s in two.record["continued_from"]] == ["klobe(lobes=1)"]  # the session reached them
    for name in one.params:
        assert np.array_equal(one.params[name], two.params[name]), name
    for name in one.stats:
        assert np.array_equal(one.stats[name], two.stats[name]), name


def test_fits_side_by_side_share_the_cores(monkeypatch):
    """services.side_by_side caps each job's fits at its share of the cores: two jobs on two cores fit one tile
    thread each and lend none."""
    import btfbench.fitting.threads as fthreads
    from btfbench.experiments.services import side_by_side

    monkeypatch.setattr(fthreads.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    ctx = type("Ctx", (), {"store": type("Store", (), {"buffered_records": staticmethod(_no_records)})()})()
    options = FitOptions(threads=0)
    alone = side_by_side(ctx, lambda job: fit_threads(options, 8), [1])
    together = side_by_side(ctx, lambda job: fit_threads(options, 8), [1, 2], threads=2)
    assert [r for r, _ in alone] == [2] and [r for r, _ in together] == [1, 1]


def _no_records():
    import contextlib

    return contextlib.nullcontext([])
