"""Scale-out of a tiled fit on a Dask LocalCluster against one process, in the same run (prints a table).

    python benchmarks/bench_dask.py                          # klobe k = 2 on a 64^2 x 81 x 81 corduroy, 1/2/4 workers
    python benchmarks/bench_dask.py --data some.btfn --workers 1,2 --chunk-texels 1024

Data: ``btfbench generate corduroy --texels 64`` (written to a temporary folder unless ``--data``).  Every run fits
the same tiles (``--chunk-texels`` texels each, :func:`btfbench.data.chunks.tile_bounds`); the one-process run is
:func:`btfbench.fitting.driver.fit_btf` with the same options and is the baseline of the speed-up; every cluster fit
is checked to be bit for bit the same as it.

Timing: the persistent jax compilation cache is on (``btfbench.cli.jaxcache``) and warmed by one tile in this
process first, so a worker loads its executables rather than compiling them; ``fit s`` is the wall time of
``fit_tiled`` on a started cluster (worker start-up is reported on its own, ``start s``), once cold (each worker's
first fit: jax import, executables loaded or compiled) and once warm (the same fit again, new parts).  Peak RSS per
worker is ``VmHWM`` of each worker process after its fit.  XLA in one process uses every core; a Dask worker is one
process with one Dask thread (its XLA still spreads over the cores).  The machine may be shared: the numbers move
with its load (printed).
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def _peak_rss_mb() -> float:
    """This process's peak resident memory (``VmHWM``: reset by exec, unlike ``ru_maxrss``, which a spawned
    worker would inherit from the process that started it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _same_bits(a, b) -> bool:
    return all(np.array_equal(a.params[k], b.params[k]) for k in a.params) and all(
        np.array_equal(a.stats[k], b.stats[k]) for k in a.stats) and (
        a.colour is None or np.array_equal(a.colour, b.colour))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="a data source (default: generate corduroy --texels N)")
    ap.add_argument("--texels", type=int, default=64)
    ap.add_argument("--lobes", type=int, default=2)
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--chunk-texels", type=int, default=512)
    args = ap.parse_args()

    from btfbench.cli.jaxcache import enable_compilation_cache
    from btfbench.data.chunks import tile_bounds
    from btfbench.data.io import open_btf
    from btfbench.fitting.distributed import connect, fit_tiled
    from btfbench.fitting.driver import fit_btf, fit_tile, resolved_fit_options
    from btfbench.fitting.options import FitOptions
    from btfbench.models import get_model

    enable_compilation_cache()
    tmp = Path(tempfile.mkdtemp(prefix="bench-dask-"))
    if args.data is None:
        import subprocess
        import sys

        data = tmp / f"corduroy{args.texels}.btfn"  # in a child process: its memory is not this one's peak
        subprocess.run([sys.executable, "-m", "btfbench.cli", "generate", "corduroy", "--texels", str(args.texels),
                        "-o", str(data), "--quiet"], check=True)
    else:
        data = Path(args.data)
    btf = open_btf(data)
    model = get_model("klobe", lobes=args.lobes)
    options = FitOptions(chunk_texels=args.chunk_texels)
    tiles = tile_bounds(btf.height, btf.width, args.chunk_texels)
    fields = btf.n_views * btf.height * btf.width
    print(f"data {data}: {btf.n_views} views x {btf.n_lights} lights x {btf.height}x{btf.width} texels = {fields} "
          f"fields; {model.label}, {len(tiles)} tiles of {args.chunk_texels} texels; cores {os.cpu_count()}, "
          f"load {os.getloadavg()[0]:.1f}")

    fit_tile(model, btf, resolved_fit_options(model, options), *tiles[0])  # compile once, into the disk cache
    t0 = time.perf_counter()
    ref = fit_btf(model, btf, options)
    one_s = time.perf_counter() - t0
    rows = [("1 process", "-", one_s, fields / one_s, 1.0, _peak_rss_mb(), True)]
    print(f"1 process: {one_s:.1f} s, {fields / one_s:.0f} fields/s, peak RSS {_peak_rss_mb():.0f} MB")
    for n in [int(w) for w in args.workers.split(",")]:
        t0 = time.perf_counter()
        with connect(workers=n) as client:
            client.run(enable_compilation_cache)
            start_s = time.perf_counter() - t0
            for run in ("cold", "warm"):  # cold: each worker's first fit (jax import, executables loaded)
                t0 = time.perf_counter()
                fit = fit_tiled(model, data, options, client=client, parts=tmp / f"parts-{n}-{run}", btf=btf)
                fit_s = time.perf_counter() - t0
                rss = client.run(_peak_rss_mb)
                same = _same_bits(ref, fit)
                rows.append((f"LocalCluster, {n} worker(s), {run}", f"{start_s:.1f}", fit_s, fields / fit_s,
                             one_s / fit_s, max(rss.values()), same))
                print(f"{n} worker(s) {run}: start {start_s:.1f} s, fit {fit_s:.1f} s, {fields / fit_s:.0f} fields/s, "
                      f"x{one_s / fit_s:.2f}, peak RSS per worker {', '.join(f'{v:.0f}' for v in rss.values())} MB, "
                      f"same bits {same}, load {os.getloadavg()[0]:.1f}")
    print()
    print("| run | start s | fit s | fields/s | speed-up | peak RSS / worker MB | same bits |")
    print("|---|---|---|---|---|---|---|")
    for name, start, fit_s, rate, ratio, rss, same in rows:
        print(f"| {name} | {start} | {fit_s:.1f} | {rate:.0f} | {ratio:.2f}x | {rss:.0f} | {'yes' if same else 'NO'} |")


if __name__ == "__main__":
    main()
