"""A large BTF fitted by streaming: wall time, fields/s and peak memory of ``btfbench fit`` on a memory-mapped
native BTF (prints numbers; no assertions).

    python benchmarks/bench_stream.py                          # 256^2 x 81 x 81 klobe material, klobe k = 2
    python benchmarks/bench_stream.py --texels 128 --model ptm --workdir /tmp/stream

The BTF is rendered once into ``--workdir`` by :func:`btfbench.data.synthetic.generate_to` (one view at a time; 256^2 x
81 x 81 is 5.2 GB of float32 on disk) and reused by later runs.  The fit runs in a child process, the CLI
exactly as a user calls it, and its memory is sampled from ``/proc/PID/status`` every 0.2 s: ``RssAnon`` is what
the fit holds (one chunk of ``FitOptions.chunk_texels`` texels with all views and lights, the fitted parameters,
jax and its compiled code), ``RssFile`` the pages of the memory-mapped BTF the kernel keeps cached (reclaimable;
they also inflate ``ru_maxrss``, printed too).  Linux only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def _status_kib(pid: int, key: str) -> int:
    """``key`` (e.g. ``RssAnon``) of ``/proc/PID/status`` in KiB (0 once the process is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=256)
    ap.add_argument("--material", default="klobe")
    ap.add_argument("--model", default="klobe")
    ap.add_argument("--lobes", type=int, default=2)
    ap.add_argument("--workdir", default="/tmp/btfbench-stream", help="where the BTF and the fit are written")
    args = ap.parse_args()

    from btfbench.data.synthetic import generate_to

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    data = work / f"{args.material}-{args.texels}.btfn"
    if not data.exists():
        t0 = time.perf_counter()
        generate_to(data, args.material, texels=args.texels, seed=0, progress=True)
        print(f"generated {data} in {time.perf_counter() - t0:.1f} s")
    size = sum(f.stat().st_size for f in data.rglob("*") if f.is_file())
    out = work / f"{args.model}-{args.texels}.fit"
    cmd = [sys.executable, "-m", "btfbench.cli", "fit", str(data), "--model", args.model, "-o", str(out), "--force",
           "--quiet"]
    if args.model == "klobe":
        cmd += ["--lobes", str(args.lobes)]
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd)
    peak = {"RssAnon": 0, "RssFile": 0, "VmRSS": 0}
    while child.poll() is None:
        peak = {k: max(v, _status_kib(child.pid, k)) for k, v in peak.items()}
        time.sleep(0.2)
    if child.returncode:
        raise SystemExit(f"fit failed with exit code {child.returncode}")
    wall = time.perf_counter() - t0
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB on Linux
    record = json.loads((out / "fit.json").read_text())["record"]
    shape = record["data_shape"]  # [V, L, H, W]
    fields = shape[0] * shape[2] * shape[3]
    conv = record["convergence"]
    print(f"data: {shape[0]} views x {shape[1]} lights x {shape[2]}x{shape[3]} texels, {size / 2**30:.2f} GiB on disk")
    print(f"fit {record['label']}: {wall:.1f} s wall (process), {record['fit_wall_s']:.1f} s in the driver, "
          f"{fields / record['fit_wall_s']:.0f} reflectance fields/s")
    print(f"peak memory: {peak['RssAnon'] / 2**20:.2f} GiB anonymous (heap, arrays, compiled code), "
          f"{peak['RssFile'] / 2**20:.2f} GiB file-backed (pages of the memory-mapped BTF, reclaimable page cache),"
          f" ru_maxrss {peak_kib / 2**20:.2f} GiB (counts both; the data are {size / 2**30:.2f} GiB)")
    print(f"convergence: {json.dumps(conv)}; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    harness.run(main, "bench_stream")
