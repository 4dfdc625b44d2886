"""Scale-out of a tiled fit on a Dask LocalCluster against one process, in the same run (prints a table).

    python benchmarks/bench_dask.py                          # klobe k = 2 on a 64^2 x 81 x 81 corduroy, 1/2/4 workers,
                                                             # tiles of 256 and of 512 texels
    python benchmarks/bench_dask.py --workers 2 --chunk-texels 256   # 1 process against 2 workers only
    python benchmarks/bench_dask.py --data some.btfn --workers 1,2 --chunk-texels 1024

Data: ``btfbench generate corduroy --texels 64`` (written to a temporary folder unless ``--data``).  Every run fits
the same tiles (``--chunk-texels`` texels each, :func:`btfbench.data.chunks.tile_bounds`); the one-process run is
:func:`btfbench.fitting.driver.fit_btf` with the same options and one fit thread (``FitOptions.threads = 1``), the
baseline of the speed-up; the next row is the same process with its fit threads (one per core, the default of
``btfbench fit``), what a cluster of this machine's workers competes with.  Every cluster fit is checked to be bit
for bit the same as the baseline.

Timing: the persistent jax compilation cache is on (``btfbench.cli.jaxcache``, in the workers through their setup
plugin) and warmed by one tile in this process first, so a worker loads its executables rather than compiling them;
``fit s`` is the wall time of ``fit_tiled`` on a started cluster (worker start-up is reported on its own,
``start s``), once cold (each worker's first fit: jax tracing, executables loaded) and once warm (the same fit
again, new parts).  Where the time goes: ``busiest worker s`` is the largest sum of task wall times on one worker
(open + fit + save of its tiles), ``idle tail s`` the fit time minus the least busy worker's sum (what the last
tiles leave idle), ``CPU s`` user + system seconds of the workers and this process during the fit (the one-process
row: of this process).  ``plain processes`` (``--plain N``, default 2): N ordinary processes, no Dask, each fitting
one band of rows, started together once warm -- what the machine gives N fits side by side, the ceiling of N
workers (if it is far below N x, the cores or their memory are shared and no scheduler can do better).  Peak RSS per worker is ``VmHWM`` of each worker process after its fit.  XLA in one process
uses every core; a Dask worker is one process with one Dask thread (its XLA still spreads over the cores).  The
machine may be shared: the numbers move with its load (1/5/15-minute load averages printed with each row).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def _peak_rss_mb() -> float:
    """This process's peak resident memory (``VmHWM``: reset by exec, unlike ``ru_maxrss``, which a spawned
    worker would inherit from the process that started it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    """User + system CPU seconds of this process (its threads included)."""
    t = os.times()
    return t.user + t.system


def _load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


_PLAIN = """
import sys, time
from btfbench.cli.jaxcache import enable_compilation_cache
enable_compilation_cache()
from btfbench.data.io import open_btf
from btfbench.fitting.driver import fit_btf, fit_tile, resolved_fit_options
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model
data, lobes, chunk, y0, y1 = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
btf = open_btf(data).subset(y=slice(y0, y1))
model = get_model("klobe", lobes=lobes, select="fixed")
options = FitOptions(chunk_texels=chunk, progress=False, threads=1)
fit_tile(model, btf, resolved_fit_options(model, options), 0, chunk // btf.width)  # jax tracing, executables loaded
print("ready", flush=True)
sys.stdin.readline()
t0 = time.perf_counter()
fit_btf(model, btf, options)
print(time.perf_counter() - t0, flush=True)
"""


def _plain_processes(data, lobes: int, chunk: int, n: int) -> float:
    """Wall seconds of ``n`` ordinary processes (no Dask) fitting one ``1/n`` band of rows each, started together
    once each has warmed up: what the hardware gives ``n`` fits side by side, the ceiling of ``n`` Dask workers."""
    import subprocess
    import sys

    from btfbench.data.io import open_btf

    height = open_btf(data).height
    bounds = [round(i * height / n) for i in range(n + 1)]
    procs = [subprocess.Popen([sys.executable, "-c", _PLAIN, str(data), str(lobes), str(chunk), str(y0), str(y1)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for y0, y1 in zip(bounds, bounds[1:])]
    for proc in procs:
        assert proc.stdout.readline().strip() == "ready"
    t0 = time.perf_counter()
    for proc in procs:
        proc.stdin.write("go\n")
        proc.stdin.flush()
    for proc in procs:
        proc.stdout.readline()
        proc.wait()
    return time.perf_counter() - t0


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
    ap.add_argument("--chunk-texels", default="256,512", help="texels per tile; a comma list compares several")
    ap.add_argument("--plain", type=int, default=2, help="also time this many ordinary processes side by side, one "
                                                         "band of rows each (no Dask; 0: skip)")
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
    model = get_model("klobe", lobes=args.lobes, select="fixed")
    fields = btf.n_views * btf.height * btf.width
    print(f"data {data}: {btf.n_views} views x {btf.n_lights} lights x {btf.height}x{btf.width} texels = {fields} "
          f"fields; {model.label}; cores {os.cpu_count()}, load {_load()}")
    rows = []
    for chunk in [int(c) for c in str(args.chunk_texels).split(",")]:
        options = FitOptions(chunk_texels=chunk, threads=1)
        tiles = tile_bounds(btf.height, btf.width, chunk)
        fit_tile(model, btf, resolved_fit_options(model, options), *tiles[0])  # compile once, into the disk cache
        cpu0, t0 = _cpu_s(), time.perf_counter()
        ref = fit_btf(model, btf, options)
        one_s, one_cpu = time.perf_counter() - t0, _cpu_s() - cpu0
        rows.append(("1 process, 1 thread", chunk, len(tiles), "-", one_s, fields / one_s, 1.0, "-", "-", one_cpu,
                     f"{_peak_rss_mb():.0f}", True, _load()))
        print(f"chunk {chunk} ({len(tiles)} tiles), 1 process, 1 thread: {one_s:.1f} s, {fields / one_s:.0f} "
              f"fields/s, CPU {one_cpu:.1f} s, peak RSS {_peak_rss_mb():.0f} MB, load {_load()}")
        # The same process with its fit threads (FitOptions.threads = 0: one per core), the default of btfbench fit.
        threaded = dataclasses.replace(options, threads=0)
        cpu0, t0 = _cpu_s(), time.perf_counter()
        fit = fit_btf(model, btf, threaded)
        th_s, th_cpu = time.perf_counter() - t0, _cpu_s() - cpu0
        n_threads = fit.record["fit_threads"]
        rows.append((f"1 process, {n_threads} fit threads", chunk, len(tiles), "-", th_s, fields / th_s, one_s / th_s,
                     "-", "-", th_cpu, f"{_peak_rss_mb():.0f}", _same_bits(ref, fit), _load()))
        print(f"chunk {chunk}, 1 process, {n_threads} fit threads: {th_s:.1f} s, {fields / th_s:.0f} fields/s, "
              f"x{one_s / th_s:.2f}, same bits {_same_bits(ref, fit)}, load {_load()}")
        if args.plain:
            plain_s = _plain_processes(data, args.lobes, chunk, args.plain)
            rows.append((f"{args.plain} plain processes (no Dask)", chunk, len(tiles), "-", plain_s, fields / plain_s,
                         one_s / plain_s, "-", "-", float("nan"), "-", "-", _load()))
            print(f"chunk {chunk}, {args.plain} plain processes side by side: {plain_s:.1f} s, x{one_s / plain_s:.2f}, "
                  f"load {_load()}")
        for n in [int(w) for w in args.workers.split(",")]:
            t0 = time.perf_counter()
            with connect(workers=n, worker_setup=enable_compilation_cache) as client:
                start_s = time.perf_counter() - t0
                for run in ("cold", "warm"):  # cold: each worker's first fit (jax tracing, executables loaded)
                    busy: dict[int, float] = {}

                    def on_tile(done, total, info):
                        busy[info["pid"]] = busy.get(info["pid"], 0.0) + info["wall_s"]

                    cpu0, me0, t0 = client.run(_cpu_s), _cpu_s(), time.perf_counter()
                    fit = fit_tiled(model, data, options, client=client, parts=tmp / f"parts-{chunk}-{n}-{run}",
                                    btf=btf, on_tile=on_tile)
                    fit_s = time.perf_counter() - t0
                    cpu = sum(client.run(_cpu_s).values()) - sum(cpu0.values()) + _cpu_s() - me0
                    rss = client.run(_peak_rss_mb)
                    same = _same_bits(ref, fit)
                    most = max(busy.values())
                    rows.append((f"{n} worker(s), {run}", chunk, len(tiles), f"{start_s:.1f}", fit_s, fields / fit_s,
                                 one_s / fit_s, f"{most:.1f}", f"{fit_s - min(busy.values()):.1f}", cpu,
                                 "-".join(f"{v:.0f}" for v in sorted(rss.values())), same, _load()))
                    print(f"chunk {chunk}, {n} worker(s) {run}: start {start_s:.1f} s, fit {fit_s:.1f} s, "
                          f"{fields / fit_s:.0f} fields/s, x{one_s / fit_s:.2f}, busiest worker {most:.1f} s, "
                          f"CPU {cpu:.1f} s, same bits {same}, load {_load()}")
    print()
    print("| run | chunk | tiles | start s | fit s | fields/s | speed-up | busiest worker s | idle tail s | CPU s "
          "| peak RSS / worker MB | same bits | load 1/5/15 min |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, chunk, ntiles, start, fit_s, rate, ratio, most, tail, cpu, rss, same, load in rows:
        print(f"| {name} | {chunk} | {ntiles} | {start} | {fit_s:.1f} | {rate:.0f} | {ratio:.2f}x | {most} | {tail} "
              f"| {cpu:.1f} | {rss} | {same if isinstance(same, str) else 'yes' if same else 'NO'} | {load} |")


if __name__ == "__main__":
    harness.run(main, "bench_dask")
