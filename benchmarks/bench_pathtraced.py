"""Path-traced yarn materials: camera paths per second and seconds per view, and the time of a whole material.

Renders ``--views`` views (spread over the view sampling's rings) of a path-traced material at ``--texels`` with
``--spp`` camera paths per texel, every light of the sampling per camera pass, and prints per view its time, its
camera paths/s and its rays/s (camera, bounce and shadow rays); then the mean time per view times the number of
views, the extrapolated time of the whole material (say so when fewer views than the sampling's are rendered).
The first view is rendered once untimed (the drjit kernels compile there).

    python benchmarks/bench_pathtraced.py --material yarn_twill --texels 32 --spp 64 --views 9
    python benchmarks/bench_pathtraced.py --views 0        # every view: the full-size run
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from btfbench.data.directions import get_sampling  # noqa: E402
from btfbench.data.synthetic import PATH_TRACED_MATERIALS, prepare  # noqa: E402
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="yarn_twill", choices=PATH_TRACED_MATERIALS)
    ap.add_argument("--texels", type=int, default=32)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--sampling", default="ubo2003", choices=["ubo2003", "ubo2014"])
    ap.add_argument("--views", type=int, default=9, help="views to render (0: all of the sampling)")
    ap.add_argument("--noise", action="store_true",
                    help="render the views again with seed 1: the Monte Carlo noise, mean |dY| of one rendering "
                         "from its expectation, estimated as mean |Y(seed 0) - Y(seed 1)| / sqrt 2")
    args = ap.parse_args()
    sampling = get_sampling(args.sampling)
    n_views = len(sampling)
    chosen = np.arange(n_views) if args.views <= 0 else np.unique(np.linspace(0, n_views - 1, args.views).round()
                                                                    .astype(int))
    t0 = time.perf_counter()
    scene = prepare(args.material, args.texels, sampling, seed=0, spp=args.spp)
    tracer_meta = scene.meta["pathtrace"]
    print(f"{args.material} {args.texels}^2 x {n_views} x {n_views} ({args.sampling}), {args.spp} spp, "
          f"variant {tracer_meta['variant']}, {tracer_meta['scene']['triangles']} triangles per tile; "
          f"set-up {time.perf_counter() - t0:.1f} s", flush=True)
    t0 = time.perf_counter()
    scene.render_view(int(chosen[0]))
    print(f"first view (kernel compilation included): {time.perf_counter() - t0:.2f} s", flush=True)
    paths = args.texels ** 2 * args.spp
    rows, times, first = [], [], {}
    for i in chosen:
        t0 = time.perf_counter()
        rf = scene.render_view(int(i))
        first[int(i)] = rf
        dt = time.perf_counter() - t0
        times.append(dt)
        rows.append([int(i), float(sampling.theta[i]), float(sampling.phi[i]), round(dt, 3), round(paths / dt),
                     round(float(rf.mean()), 4)])
        print(f"view {i:3d} (theta {sampling.theta[i]:4.1f}, phi {sampling.phi[i]:5.1f}): {dt:6.2f} s, "
              f"{paths / dt:9.0f} camera paths/s, mean {rf.mean():.4f}", flush=True)
    per_view = float(np.mean(times))
    total = per_view * n_views
    harness.table("views", ["view", "theta", "phi", "seconds", "camera paths/s", "mean value"], rows)
    print(f"mean {per_view:.2f} s per view, {paths / per_view:.0f} camera paths/s "
          f"({paths * len(sampling) / per_view:.3g} (path, light) pairs/s); all {n_views} views: "
          f"{'measured' if len(chosen) == n_views else f'extrapolated from {len(chosen)} views'} "
          f"{total:.0f} s ({total / 60:.1f} min)")
    if args.noise:
        from btfbench.data.colour import luminance

        again = prepare(args.material, args.texels, sampling, seed=1, spp=args.spp)
        diffs = [np.abs(luminance(first[i]) - luminance(again.render_view(i))).mean() for i in first]
        y = np.mean([luminance(rf).mean() for rf in first.values()])
        print(f"Monte Carlo noise at {args.spp} spp: mean |dY| {np.mean(diffs) / np.sqrt(2):.4f} of one rendering "
              f"from its expectation (mean Y {y:.3f}; {len(first)} views x {len(sampling)} lights, seeds 0 and 1)")


if __name__ == "__main__":
    harness.run(main, "bench_pathtraced")
