"""The Dask options that ``btfbench fit`` and ``btfbench run`` share: ``--workers N | --scheduler ADDRESS`` and
``--dashboard``, the client they open (:func:`btfbench.fitting.distributed.connect`, every worker with the
persistent jax compilation cache, :mod:`btfbench.cli.jaxcache`) and a progress bar over tasks."""

from __future__ import annotations

import contextlib

from btfbench.cli.checks import int_range, scheduler_address
from btfbench.cli.jaxcache import enable_compilation_cache

# btfbench.fitting.distributed (numpy) and tqdm are imported inside the functions that need them:
# `btfbench run --help` imports neither.

__all__ = ["add_cluster_arguments", "cluster_client", "task_bar"]


def add_cluster_arguments(p, what: str, sees: str) -> None:
    """``--workers`` / ``--scheduler`` (exclusive) and ``--dashboard``; ``what`` the command does on the cluster,
    ``sees`` what its workers must see under the same paths (for the help)."""
    cluster = p.add_mutually_exclusive_group()
    cluster.add_argument("--workers", type=int_range(1, 1024), default=None, metavar="N",
                         help=f"{what} on a Dask LocalCluster of N single-threaded worker processes (127.0.0.1)")
    cluster.add_argument("--scheduler", default=None, metavar="ADDRESS", type=scheduler_address,
                         help=f"{what} on an existing Dask cluster, e.g. tcp://host:8786 (its workers must see "
                              f"{sees} under the same paths)")
    p.add_argument("--dashboard", action="store_true", help="with --workers: serve the Dask dashboard (address printed)")


@contextlib.contextmanager
def cluster_client(args, quiet: bool = False):
    """``with cluster_client(args) as client:`` the client of ``--workers`` / ``--scheduler`` (arguments checked
    first); prints the cluster and, when the dashboard is on, its address.  Every worker process enables the jax
    compilation cache when it starts, restarted workers included."""
    from btfbench.fitting.distributed import connect

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.dashboard and args.scheduler is not None:
        raise ValueError("--dashboard is for --workers (an existing cluster serves its own dashboard)")
    with connect(scheduler=args.scheduler, workers=args.workers, dashboard=args.dashboard,
                 worker_setup=enable_compilation_cache) as client:
        if not quiet:
            where = args.scheduler or f"LocalCluster of {args.workers} worker(s)"
            print(f"Dask: {where}, {len(client.scheduler_info()['workers'])} worker(s)", flush=True)
            link = getattr(client, "dashboard_link", None) if (args.dashboard or args.scheduler) else None
            if link:
                print(f"Dask dashboard: {link}", flush=True)
        yield client


@contextlib.contextmanager
def task_bar(desc: str, unit: str, quiet: bool = False):
    """``with task_bar(...) as on_done:`` a tqdm bar that ``on_done(done, total, ...)`` moves (nothing when
    ``quiet``); closed when ``done == total`` or on leaving."""
    bar = None

    def on_done(done, total, *info):
        nonlocal bar
        if quiet:
            return
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=total, unit=unit, desc=desc, leave=False, disable=None)
        bar.update(done - bar.n)
        if done == total:  # what is printed next goes below the bar, not through it
            bar.close()

    try:
        yield on_done
    finally:
        if bar is not None:
            bar.close()
