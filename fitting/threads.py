"""Threads of one fit: the cores a fit may use, and the threads the driver lends a model fitted in one tile.

The driver (:func:`btfbench.fitting.driver.fit_btf`) fits tiles side by side, one thread per core.  A BTF of one
tile (16^2 or 32^2 texels at the default 1024 texels per chunk) would leave every core but one idle, so the
driver lends its spare threads to the model for that tile (:func:`lending`); a model whose chunk splits into
independent batches (klobe: batches of at most 8192 fields) solves them side by side (:func:`map_ordered`).
Each batch is solved by the same programs on the same inputs whichever thread takes it, so the result does not
depend on the threads.

A caller that runs fits side by side itself (:func:`btfbench.experiments.services.side_by_side`) caps each at
one core (:func:`capped`), so two fits of one tile each do not run four threads on two cores.
"""

from __future__ import annotations

import contextlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor

from btfbench.fitting.compile_clock import counting_into, open_clocks
from btfbench.fitting.memo import active, using

__all__ = ["available_cores", "capped", "lent", "lending", "map_ordered"]

_local = threading.local()


def available_cores() -> int:
    """Cores this thread's fits may use: the CPUs this process may run on, or the cap of :func:`capped`."""
    cap = getattr(_local, "cap", None)
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, cores if cap is None else min(cores, cap))


@contextlib.contextmanager
def _setting(name: str, value: int, default):
    """This thread's ``name`` set to ``max(1, value)`` inside the block, then back to what it was."""
    previous = getattr(_local, name, default)
    setattr(_local, name, max(1, int(value)))
    try:
        yield
    finally:
        setattr(_local, name, previous)


def capped(cores: int):
    """Fits on this thread use at most ``cores`` cores inside the block."""
    return _setting("cap", cores, None)


def lent() -> int:
    """Threads the driver lent the model running on this thread (1: none)."""
    return getattr(_local, "lent", 1)


def lending(threads: int):
    """Lend ``threads`` threads to the model calls on this thread inside the block."""
    return _setting("lent", threads, 1)


def map_ordered(fn, items, threads: int) -> list:
    """``[fn(item) for item in items]`` on up to ``threads`` threads, in the order of ``items``.

    The worker threads count their jax compiles into the clocks open on this thread
    (:mod:`btfbench.fitting.compile_clock`) and see this thread's fit memo session (:mod:`btfbench.fitting.memo`);
    the first error is raised here once the running items have finished, and the items not started are dropped.
    """
    items = list(items)
    threads = max(1, min(int(threads), len(items)))
    if threads == 1:
        return [fn(item) for item in items]
    clocks, session = open_clocks(), active()

    def one(item):
        with counting_into(clocks), using(session):
            return fn(item)

    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="btfbench-batch")
    try:
        futures = [pool.submit(one, item) for item in items]
        return [f.result() for f in futures]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
