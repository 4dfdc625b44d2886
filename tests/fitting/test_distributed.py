"""Tiled fits on a Dask LocalCluster (127.0.0.1, worker processes): the same bits as one process, a killed worker's
tiles retried, an interrupted fit resumed from its parts, clear errors for an unreachable scheduler and a data path
the workers cannot see.

One 2-worker cluster serves the module (started once, closed at the end); the killed-worker test runs first, while
the workers still compile their first tile (so a tile is surely running when the first one finishes).
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip("distributed")

from btfbench.data import synthetic  # noqa: E402
from btfbench.data.io import load_native, save_native  # noqa: E402
from btfbench.fitting import distributed as dist  # noqa: E402
from btfbench.fitting.driver import fit_btf, fit_threads  # noqa: E402
from btfbench.fitting.options import FitOptions  # noqa: E402
from btfbench.models import get_model  # noqa: E402

VIEWS = [0, 5, 20, 45]
#: 8 rows of 8 texels, one row per chunk: 8 tiles.
OPTIONS = FitOptions(chunk_texels=8)
MODELS = {"klobe": {"lobes": 2}, "ptm": {}}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    btf = synthetic.generate("klobe", texels=8, seed=1).subset(views=VIEWS)
    path = tmp_path_factory.mktemp("dask") / "small.btfn"
    save_native(btf, path)
    return path


@pytest.fixture(scope="module")
def client():
    from btfbench.cli.jaxcache import enable_compilation_cache

    with dist.connect(workers=2, worker_setup=enable_compilation_cache) as c:
        yield c


@pytest.fixture(scope="module")
def reference(store):
    """One-process fits of every model in MODELS (``fit_btf``)."""
    btf = load_native(store)
    return {mid: fit_btf(get_model(mid, **kw), btf, OPTIONS) for mid, kw in MODELS.items()}


def assert_same_bits(a, b):
    assert a.params.keys() == b.params.keys() and a.stats.keys() == b.stats.keys()
    for name in a.params:
        assert np.array_equal(a.params[name], b.params[name]), name
    for name in a.stats:
        assert np.array_equal(a.stats[name], b.stats[name]), name
    assert (a.colour is None) == (b.colour is None)
    if a.colour is not None:
        assert np.array_equal(a.colour, b.colour)
    for field in ("model", "model_options", "fit_options", "data_hash", "convergence", "fitted_lights",
                  "nonfinite_samples"):
        assert a.record[field] == b.record[field], field


def test_killed_worker_has_its_tiles_retried_elsewhere(store, client, reference, tmp_path):
    """SIGKILL one worker (by its pid) after the first tile finished: the fit completes, nothing lost or twice."""
    killed = []

    def kill_a_busy_worker(done, total, info):
        if killed or info is None:
            return
        busy = [addr for addr, keys in client.processing().items() if keys]
        assert busy, "no tile left running after the first one: make the test data larger"
        pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    model = get_model("klobe", **MODELS["klobe"])
    fit = dist.fit_tiled(model, store, OPTIONS, client=client, parts=tmp_path / "parts", on_tile=kill_a_busy_worker)
    assert killed
    assert_same_bits(reference["klobe"], fit)
    assert fit.record["tiles"]["count"] == 8 and fit.record["tiles"]["fitted"] == 8
    assert sorted(p.name for p in (tmp_path / "parts").glob("tile-*.npz")) == [
        f"tile-{y:06d}-{y + 1:06d}.npz" for y in range(8)]
    client.wait_for_workers(2)  # the nanny restarts the killed worker: the later tests count on two


@pytest.mark.parametrize("model_id", sorted(MODELS))
def test_two_workers_give_the_bits_of_one_process(store, client, reference, tmp_path, model_id):
    model = get_model(model_id, **MODELS[model_id])
    fit = dist.fit_tiled(model, store, OPTIONS, client=client, parts=tmp_path / "parts")
    assert_same_bits(reference[model_id], fit)
    assert fit.record["tiles"] == {"count": 8, "resumed": 0, "fitted": 8, "workers": 2}
    assert len(list((tmp_path / "parts").glob("tile-*.npz"))) == 8


def test_a_fit_inside_a_worker_task_uses_one_thread(store, client, reference):
    """A cluster's parallelism is its workers: a fit run as a task (``btfbench run --workers``) does not start fit
    threads of its own, while the same fit in this process does (8 tiles here)."""
    def threads_in_task(path):
        from btfbench.data.io import load_native as load

        return fit_btf(get_model("ptm"), load(path), OPTIONS).record["fit_threads"]

    assert reference["ptm"].record["fit_threads"] == fit_threads(OPTIONS, 8)
    assert client.submit(threads_in_task, str(store), pure=False).result(timeout=120) == 1


def test_in_process_tiles_give_the_bits_of_fit_btf(store, reference, tmp_path):
    fit = dist.fit_tiled(get_model("ptm"), store, OPTIONS, parts=tmp_path / "parts")
    assert_same_bits(reference["ptm"], fit)
    assert fit.record["tiles"]["workers"] is None


def test_interrupted_fit_resumes_from_finished_tiles(store, client, reference, tmp_path):
    """Interrupted after 3 tiles, one of them then given another key: the resumed fit (on the cluster) fits the
    6 others only and gives the bits of one process."""
    model = get_model("ptm")
    parts = tmp_path / "parts"

    def interrupt(done, total, info):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # Ctrl-C after 3 tiles of a fit in this process
        dist.fit_tiled(model, store, OPTIONS, parts=parts, on_tile=interrupt)
    finished = sorted(parts.glob("tile-*.npz"))
    assert len(finished) == 3
    # A part from other options (another key) is not reused: it is fitted again.
    with np.load(finished[0]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["key"] = np.array(dist.tile_key({"fit_options": "other"}, 0, 1))
    with open(finished[0], "wb") as fh:
        np.savez(fh, **arrays)
    calls = []
    fit = dist.fit_tiled(model, store, OPTIONS, client=client, parts=parts,
                         on_tile=lambda done, total, info: calls.append(info))
    assert_same_bits(reference["ptm"], fit)
    refitted = len(finished) - 1
    assert fit.record["tiles"] == {"count": 8, "resumed": refitted, "fitted": 8 - refitted, "workers": 2}
    assert sum(info is None for info in calls) == refitted and len(calls) == 8


def test_tiles_of_another_code_version_are_fitted_again(store, reference, tmp_path, monkeypatch):
    parts = tmp_path / "parts"
    dist.fit_tiled(get_model("ptm"), store, OPTIONS, parts=parts)
    monkeypatch.setattr(dist, "code_version", lambda: {"package": "0", "git": "other", "source": "other"})
    fit = dist.fit_tiled(get_model("ptm"), store, OPTIONS, parts=parts)
    assert fit.record["tiles"]["resumed"] == 0 and fit.record["tiles"]["fitted"] == 8


def test_unreachable_scheduler_is_one_clear_error_within_seconds():
    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match=r"cannot reach the Dask scheduler at tcp://127\.0\.0\.1:9 within 2 s"):
        with dist.connect(scheduler="tcp://127.0.0.1:9", timeout=2):
            pass
    assert time.perf_counter() - t0 < 10


def test_missing_data_path_fails_before_submitting(client, tmp_path):
    missing = tmp_path / "nowhere.btfn"
    with pytest.raises(FileNotFoundError, match="nowhere.btfn: does not exist"):
        dist.fit_tiled(get_model("ptm"), missing, OPTIONS, client=client, parts=tmp_path / "parts")
    assert not (tmp_path / "parts").exists()


def test_path_the_workers_cannot_see_is_one_clear_error(store, client, tmp_path, monkeypatch):
    """The client sees the data (opened here), the workers do not (a path that exists only for this process)."""
    hidden = tmp_path / "only-on-the-client.btfn"
    real_exists = os.path.exists
    monkeypatch.setattr(dist.os.path, "exists", lambda p: str(p) == str(hidden) or real_exists(p))
    with pytest.raises(FileNotFoundError, match=r"only-on-the-client\.btfn: not found on worker .*every Dask worker "
                                                r"must see the data path"):
        dist.fit_tiled(get_model("ptm"), hidden, OPTIONS, client=client, parts=tmp_path / "parts",
                       btf=load_native(store))


def _compilation_cache_dir():
    import jax

    return jax.config.jax_compilation_cache_dir


def test_restarted_workers_get_the_compilation_cache_back():
    """``worker_setup`` is a worker plugin: the worker its nanny starts again after a SIGKILL runs it too (a cluster
    of its own, one worker)."""
    from btfbench.cli.jaxcache import enable_compilation_cache

    expected = enable_compilation_cache()
    assert expected is not None
    with dist.connect(workers=1, worker_setup=enable_compilation_cache) as client:
        assert list(client.run(_compilation_cache_dir).values()) == [expected]
        (pid,) = client.run(os.getpid).values()
        os.kill(pid, signal.SIGKILL)
        while True:  # until the nanny's new worker process has registered (no timed assertion: pytest's timeout)
            client.wait_for_workers(1)
            pids = [v for v in client.run(os.getpid, on_error="return").values() if isinstance(v, int)]
            if pids and pids != [pid]:
                break
            time.sleep(0.2)
        assert list(client.run(_compilation_cache_dir).values()) == [expected]
