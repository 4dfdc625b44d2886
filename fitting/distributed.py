"""Tiled fits on a Dask cluster (dask.distributed), bit for bit the same as a fit in one process.

The work is split into the texel-row tiles of :func:`btfbench.data.chunks.tile_bounds` (one driver chunk,
``FitOptions.chunk_texels`` texels, per tile): the very tiles :func:`btfbench.fitting.driver.fit_btf` fits one
after the other, each through :func:`btfbench.fitting.driver.fit_tile`, so every chunk a model sees -- and
therefore every bit of the result -- is the same on 1 or 100 workers.

Each task opens the data source by path (:func:`btfbench.data.io.open_btf`: a memory-mapped native store
reads only its rows; the workers must see the same path), fits its tile and writes it atomically
(:func:`btfbench.data.files.atomic_file`) as ``tile-Y0-Y1.npz`` into a parts folder next to the output; it
returns only the part's path.  The driver (:func:`fit_tiled`) assembles the parts into the usual
:class:`btfbench.data.fit.Fit` with the record of :func:`btfbench.fitting.driver.make_record`.

Faults:

* a worker that dies (killed, out of memory) loses only the tasks it held; the scheduler runs them again on
  another worker (``distributed.scheduler.allowed-failures``), and a part is written whole or not at all, so
  a retried tile cannot be half there or counted twice (the assembly reads exactly one part per tile);
* an interrupted fit resumes: each part stores its *key* (data hash, model and options, the resolved fit
  options, the tile bounds, the code version, :data:`PART_VERSION`); a later call with the same parts folder
  fits only the tiles whose part is missing, unreadable or has another key.

Models that couple texels (``couples_texels``: ``pca``, ``raw``) run as one task (``fit_btf`` on one worker):
their fit is not a sum of tiles.

Errors: a data path that does not exist fails before anything is submitted; one a worker cannot see fails as
one ``FileNotFoundError`` naming the path and the worker (the remaining tasks are cancelled); a scheduler that
cannot be reached fails within ``timeout`` seconds as one ``ConnectionError`` (:func:`connect`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import multiprocessing
import os
import signal
import socket
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from btfbench.data.chunks import tile_bounds
from btfbench.data.files import atomic_file, json_safe, to_json
from btfbench.data.fit import Fit
from btfbench.data.io import open_btf
from btfbench.data.provenance import code_version
from btfbench.fitting.driver import (assemble_fit, empty_fit_arrays, fit_btf, fit_tile, fitted_lights, place_tile,
                                     resolved_fit_options)
from btfbench.fitting.options import FitOptions

# dask and distributed are imported inside the functions that start or use a cluster: a fit without one loads neither.

__all__ = ["fit_tiled", "connect", "setup_plugin", "parts_folder", "tile_key", "save_part", "load_part", "PART_VERSION"]

#: Version of the part format and of the key's content; a change makes old parts recompute.
PART_VERSION = 1


def parts_folder(output) -> Path:
    """The parts folder of a fit written to ``output``: ``OUTPUT.parts`` next to it."""
    output = Path(output)
    return output.parent / f"{output.name}.parts"


def tile_key(base: dict, y0: int, y1: int) -> str:
    """SHA-256 of the tile's identity: ``base`` (data hash, model, options, code version) and its bounds."""
    text = to_json(json_safe(dict(base, tile=[int(y0), int(y1)])), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _part_path(parts: Path, y0: int, y1: int) -> Path:
    return Path(parts) / f"tile-{y0:06d}-{y1:06d}.npz"


def save_part(path, key: str, part: tuple) -> Path:
    """Write a tile ``(params, stats, colour, nonfinite)`` with its ``key`` to ``path`` atomically."""
    params, stats, colour, nonfinite = part
    arrays = {f"param__{k}": v for k, v in params.items()}
    arrays.update({f"stat__{k}": v for k, v in stats.items()})
    if colour is not None:
        arrays["colour"] = colour
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, key=np.array(key), nonfinite=np.array(int(nonfinite)), **arrays)
    return Path(path)


def load_part(path, key: str):
    """The tile ``(params, stats, colour, nonfinite)`` stored at ``path``, or None when it is missing, damaged
    or has another key (then it is to be fitted again)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            params = {k[len("param__"):]: z[k] for k in z.files if k.startswith("param__")}
            stats = {k[len("stat__"):]: z[k] for k in z.files if k.startswith("stat__")}
            colour = z["colour"] if "colour" in z.files else None
            return params, stats, colour, int(z["nonfinite"])
    except Exception:  # noqa: BLE001 - a missing or damaged part (any error reading it) means: fit it again
        return None


def _open_on_worker(source: str, open_kwargs: dict, expect_shape):
    if not os.path.exists(source):
        raise FileNotFoundError(f"{source}: not found on worker {socket.gethostname()} (pid {os.getpid()}); "
                                f"every Dask worker must see the data path")
    btf = open_btf(source, **open_kwargs)
    shape = [btf.n_views, btf.n_lights, btf.height, btf.width]
    if expect_shape is not None and shape != list(expect_shape):
        raise ValueError(f"{source}: the worker on {socket.gethostname()} sees shape {shape}, the client "
                         f"{list(expect_shape)} (not the same data)")
    return btf


def _tile_task(source: str, open_kwargs: dict, expect_shape, model, options: FitOptions, y0: int, y1: int,
               part_path: str, key: str) -> dict:
    """One task: open the source, fit rows ``y0:y1``, write the part; returns a small summary (where, and the
    seconds spent opening, fitting and saving)."""
    t0 = time.perf_counter()
    btf = _open_on_worker(source, open_kwargs, expect_shape)
    t1 = time.perf_counter()
    part = fit_tile(model, btf, options, y0, y1)
    t2 = time.perf_counter()
    save_part(part_path, key, part)
    t3 = time.perf_counter()
    return {"y0": y0, "y1": y1, "path": part_path, "wall_s": t3 - t0, "open_s": t1 - t0, "fit_s": t2 - t1,
            "save_s": t3 - t2, "host": socket.gethostname(), "pid": os.getpid()}


def _whole_task(source: str, open_kwargs: dict, expect_shape, model, options: FitOptions) -> Fit:
    btf = _open_on_worker(source, open_kwargs, expect_shape)
    return fit_btf(model, btf, options)


def setup_plugin(function):
    """A Dask ``WorkerPlugin`` that calls ``function()`` (picklable, e.g.
    :func:`btfbench.cli.jaxcache.enable_compilation_cache`) in every worker process when it starts: the workers
    there now, workers that join later and workers the nanny restarts (after a crash, a kill or ``client.restart``)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class WorkerSetup(WorkerPlugin):
        name = f"btfbench-setup-{getattr(function, '__module__', '')}.{getattr(function, '__qualname__', function)}"

        def __init__(self, fn):
            self.fn = fn

        def setup(self, worker):
            self.fn()

    return WorkerSetup(function)


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored (``SIG_IGN``, which the processes started meanwhile keep across their exec) while the block
    runs, when this is the main thread; a Ctrl-C in these seconds of the cluster's start is lost."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None, dashboard: bool = False,
            timeout: float = 5.0, worker_setup=None):
    """``with connect(...) as client:`` a Dask client on an existing scheduler (``scheduler``, an address such as
    ``tcp://host:8786``) or on a new LocalCluster of ``workers`` single-threaded worker processes on 127.0.0.1
    (dashboard off unless ``dashboard``); ``worker_setup()`` runs in every worker process, restarted ones included
    (:func:`setup_plugin`).  Closes what it opened.  Raises ``ConnectionError`` when the scheduler cannot be
    reached within ``timeout`` seconds, ``ValueError`` for a bad worker count."""
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler} within {timeout:g} s "
                                  f"({type(exc).__name__}: {exc})") from None
    else:
        if workers is None or int(workers) < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        # Dask's nanny exports MALLOC_TRIM_THRESHOLD_=65536 to its workers; a fixed trim threshold switches off
        # glibc's adaptive mmap threshold and halved the fit rate here (1 core: 19.1k -> 10.3k fields/s on
        # klobe k = 2), so the workers of a cluster we start keep glibc's default (None unsets the variable).
        # The worker processes ignore SIGINT (inherited across their exec; Python then installs no handler): a
        # terminal's Ctrl-C reaches the whole process group, and only this process should act on it -- it closes
        # the cluster -- instead of every worker printing its traceback.
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}), \
                _sigint_ignored():
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                                   # ":0": a free port for the scheduler's HTTP server, never the fixed 8787 another
                                   # cluster (or a parallel test run) may hold; None would still bind 8787
                                   dashboard_address=":0", scheduler_kwargs={"dashboard": bool(dashboard)},
                                   silence_logs=logging.ERROR)
        client = Client(cluster, set_as_default=False)
    try:
        if worker_setup is not None:
            client.register_plugin(setup_plugin(worker_setup))
        yield client
    except BaseException as exc:
        if isinstance(exc, (Exception, SystemExit, GeneratorExit)):
            _close(client, cluster)
            raise
        # Ctrl-C or SIGTERM: the worker processes of our cluster go at once, not after their tasks, and closing
        # may not fail louder than the interrupt itself
        if cluster is not None:
            for child in multiprocessing.active_children():
                child.kill()
        with contextlib.suppress(Exception):
            _close(client, cluster, timeout=2)
        raise
    else:
        _close(client, cluster)


def _close(client, cluster, timeout=None) -> None:
    kwargs = {} if timeout is None else {"timeout": timeout}
    try:
        client.close(**kwargs)
    finally:
        if cluster is not None:
            cluster.close(**kwargs)


def fit_tiled(model, source, options: FitOptions | None = None, *, client=None, parts=None, btf=None,
              open_kwargs: dict | None = None, resume: bool = True, on_tile=None) -> Fit:
    """Fit ``model`` to the data source at ``source`` tile by tile; the result equals ``fit_btf`` bit for bit.

    ``client``: a ``distributed.Client`` (None: the tiles run here, one after the other, through the same
    parts); ``parts``: the parts folder (required for independent-texel models; :func:`parts_folder` of the
    output); ``btf``: the source already opened
    here (else opened from ``source``); ``open_kwargs``: keyword arguments of ``open_btf`` on the workers;
    ``resume``: reuse parts whose key matches; ``on_tile(done, total, info)``: called as each tile finishes
    (``info`` is None for a tile resumed from its part).

    The record is :func:`btfbench.fitting.driver.make_record`'s plus ``"tiles"``: count, resumed, fitted,
    workers (None in one process).  The parts stay behind; remove them once the fit is saved.
    """
    open_kwargs = dict(open_kwargs or {})
    source = str(Path(source).resolve())
    if not os.path.exists(source):
        raise FileNotFoundError(f"{source}: does not exist")
    btf = btf if btf is not None else open_btf(source, **open_kwargs)
    options = resolved_fit_options(model, options)
    fitted_lights(btf, options)  # validate the light mask before any work
    shape = [btf.n_views, btf.n_lights, btf.height, btf.width]
    t0 = time.perf_counter()
    if model.couples_texels:  # one task: the model streams all rows itself
        if client is None:
            return fit_btf(model, btf, options)
        future = client.submit(_whole_task, source, open_kwargs, shape, model, options,
                               key=f"btfbench-fit-{model.id}-{uuid.uuid4().hex[:8]}")
        fit = future.result()
        fit.record["tiles"] = {"count": 1, "resumed": 0, "fitted": 1, "workers": len(client.scheduler_info()["workers"])}
        return fit
    if parts is None:
        raise ValueError("fit_tiled needs a parts folder (btfbench.fitting.distributed.parts_folder(output))")
    parts = Path(parts)
    parts.mkdir(parents=True, exist_ok=True)
    base = {"format": PART_VERSION, "data_hash": btf.content_hash, "data_shape": shape, "model": model.id,
            "model_options": model.options(), "fit_options": options.to_json(), "code_version": code_version()}
    tiles = tile_bounds(btf.height, btf.width, options.chunk_texels)
    keys = {t: tile_key(base, *t) for t in tiles}
    todo = [t for t in tiles if not (resume and load_part(_part_path(parts, *t), keys[t]) is not None)]
    done = len(tiles) - len(todo)
    if on_tile is not None:
        for i in range(done):
            on_tile(i + 1, len(tiles), None)

    def args(t):
        return source, open_kwargs, shape, model, options, t[0], t[1], str(_part_path(parts, *t)), keys[t]

    if client is None:
        for t in todo:
            info = _tile_task(*args(t))
            done += 1
            if on_tile is not None:
                on_tile(done, len(tiles), info)
    elif todo:
        from distributed import as_completed

        run = uuid.uuid4().hex[:8]
        futures = [client.submit(_tile_task, *args(t), key=f"btfbench-tile-{t[0]}-{t[1]}-{run}", pure=False)
                   for t in todo]
        try:
            for future in as_completed(futures, loop=client.loop):
                info = future.result()  # re-raises a task's exception here, with its own type and message
                done += 1
                if on_tile is not None:
                    on_tile(done, len(tiles), info)
        finally:
            client.cancel(futures)
    target = empty_fit_arrays(model, btf, options)
    nonfinite = 0
    for t in tiles:
        part = load_part(_part_path(parts, *t), keys[t])
        if part is None:
            raise RuntimeError(f"{_part_path(parts, *t)}: tile rows {t[0]}:{t[1]} missing after the fit")
        *arrays, tile_nonfinite = part
        place_tile(model, target, arrays, *t)
        nonfinite += tile_nonfinite
    params, stats, colour = target
    fit = assemble_fit(model, btf, options, params, stats, colour, nonfinite, time.perf_counter() - t0)
    n_workers = None if client is None else len(client.scheduler_info()["workers"])
    fit.record["tiles"] = {"count": len(tiles), "resumed": len(tiles) - len(todo), "fitted": len(todo),
                           "workers": n_workers}
    return fit
