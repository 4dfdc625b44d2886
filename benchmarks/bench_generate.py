"""Time the synthetic BTF generator per material (prints seconds; no assertions).

    python benchmarks/bench_generate.py                 # 64^2 texels, ubo2003 81 x 81, all materials
    python benchmarks/bench_generate.py --texels 32 --materials corduroy,flat
    python benchmarks/bench_generate.py --stream /tmp/cord256 --texels 256 --materials corduroy

The split "prepare" (light-only work: shadow maps, diffuse/bounce maps) vs "views" (visible points and
shading, once per view, one after the other) shows where the time goes; then ``generate()`` itself, which renders
``RENDER_THREADS`` views side by side, is timed against that serial total.  ``--stream`` writes through
NativeWriter instead of holding the BTF in memory.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.synthetic import MATERIALS, PATH_TRACED_MATERIALS, RENDER_THREADS, generate, generate_to, prepare
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=64)
    ap.add_argument("--sampling", default="ubo2003")
    ap.add_argument("--materials", default=",".join(m for m in MATERIALS if m not in PATH_TRACED_MATERIALS),
                    help="the path-traced materials have their own benchmark, bench_pathtraced.py")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stream", default=None, help="write to this native folder (one material only)")
    args = ap.parse_args()
    for material in args.materials.split(","):
        if args.stream:
            t0 = time.perf_counter()
            generate_to(args.stream, material, args.texels, args.sampling, args.seed, overwrite=True)
            print(f"{material:13s} {args.texels}^2 {args.sampling}: streamed in {time.perf_counter() - t0:7.1f} s")
            continue
        t0 = time.perf_counter()
        scene = prepare(material, args.texels, args.sampling, args.seed)
        t1 = time.perf_counter()
        y_sum, y_max, n = 0.0, 0.0, 0
        for i in range(scene.shape[0]):
            y = luminance(scene.render_view(i))
            y_sum, y_max, n = y_sum + float(y.sum()), max(y_max, float(y.max())), n + y.size
        t2 = time.perf_counter()
        print(f"{material:13s} {args.texels}^2 {args.sampling} {scene.shape[0]}x{scene.shape[1]}: "
              f"prepare {t1 - t0:6.1f} s  views {t2 - t1:6.1f} s  total {t2 - t0:6.1f} s  "
              f"mean Y {y_sum / n:.3f}  max Y {y_max:.3f}", flush=True)
        if args.texels <= 128:  # generate() holds the BTF in memory
            t3 = time.perf_counter()
            generate(material, args.texels, args.sampling, args.seed)
            t4 = time.perf_counter() - t3
            print(f"{'':13s} generate() with {RENDER_THREADS} render threads: {t4:6.1f} s "
                  f"({(t2 - t0) / t4:.2f}x the serial total)", flush=True)


if __name__ == "__main__":
    harness.run(main, "bench_generate")
