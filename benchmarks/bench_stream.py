"""A large BTF fitted by streaming: wall time, fields/s and peak memory of ``btfbench fit`` on a memory-mapped
native BTF (prints numbers; no assertions).

    python benchmarks/bench_stream.py                          # 256^2 x 81 x 81 klobe material, klobe k = 2
    python benchmarks/bench_stream.py --texels 128 --model ptm --workdir /tmp/stream

The BTF is rendered once into ``--workdir`` by :func:`btf.synthetic.generate_to` (one view at a time; 256^2 x
81 x 81 is 5.2 GB of float32 on disk) and reused by later runs.  The fit runs in a child process, the CLI
exactly as a user calls it, so its peak resident memory (``ru_maxrss`` of the child) is the fit's own: the
driver holds one chunk of ``FitOptions.chunk_texels`` texels (all views and lights), the fitted parameters
and the jit-compiled code, never the BTF.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=256)
    ap.add_argument("--material", default="klobe")
    ap.add_argument("--model", default="klobe")
    ap.add_argument("--lobes", type=int, default=2)
    ap.add_argument("--workdir", default="/tmp/btfbench-stream", help="where the BTF and the fit are written")
    args = ap.parse_args()

    from btf.synthetic import generate_to

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    data = work / f"{args.material}-{args.texels}.btfn"
    if not data.exists():
        t0 = time.perf_counter()
        generate_to(data, args.material, texels=args.texels, seed=0, progress=True)
        print(f"generated {data} in {time.perf_counter() - t0:.1f} s")
    size = sum(f.stat().st_size for f in data.rglob("*") if f.is_file())
    out = work / f"{args.model}-{args.texels}.fit"
    cmd = [sys.executable, "-m", "btf.cli", "fit", str(data), "--model", args.model, "-o", str(out), "--force",
           "--quiet"]
    if args.model == "klobe":
        cmd += ["--lobes", str(args.lobes)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB on Linux
    record = json.loads((out / "fit.json").read_text())["record"]
    shape = record["data_shape"]  # [V, L, H, W]
    fields = shape[0] * shape[2] * shape[3]
    conv = record["convergence"]
    print(f"data: {shape[0]} views x {shape[1]} lights x {shape[2]}x{shape[3]} texels, {size / 2**30:.2f} GiB on disk")
    print(f"fit {record['label']}: {wall:.1f} s wall (process), {record['fit_wall_s']:.1f} s in the driver, "
          f"{fields / record['fit_wall_s']:.0f} reflectance fields/s; peak RSS {peak_kib / 2**20:.2f} GiB "
          f"({100 * peak_kib * 1024 / size:.1f} % of the data)")
    print(f"convergence: {json.dumps(conv)}; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
