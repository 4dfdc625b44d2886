"""The heightfield materials through Mitsuba against btfbench's renderer: mean |dY| per material and view ring.

Direct light with shadows only, the generator's BRDF and sharp camera on both sides
(:mod:`btfbench.data.synthetic.crosscheck`); every ``--view-step``-th view of the sampling against all its lights.
Prints per material the mean and 99th percentile of |dY| (luminance), the mean luminance, and the mean |dY| per
view ring with the generator's shadow model computed exactly (``shadows="texel"``: the check), then the mean |dY|
with exact shadow rays from the visible point (``shadows="point"``: the size of the generator's shadow-map
interpolation).  ``--spp 1,4,16,64`` adds the camera footprint: Mitsuba's rays jittered over each texel at each
spp, on every ``--footprint-view-step``-th view, against the point-sampling generator (mean |dY|), against
Mitsuba's own sharp camera, and the Monte Carlo noise (mean |dY| between two path seeds over sqrt 2): what does
not fall as 1/sqrt(spp) is bias.  ``--figure PATH`` draws, for the first material, the two renderings and |dY| at
the (view, light) pair of largest mean |dY|, and the mean |dY| per view ring of every material.

    python benchmarks/bench_crosscheck.py --texels 32 --view-step 1 --spp 1,4,16,64 \
        --figure docs/guide/mitsuba-crosscheck.png
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from btfbench.data.colour import luminance  # noqa: E402
from btfbench.data.directions import get_sampling  # noqa: E402
from btfbench.data.synthetic import DEPTH_MATERIALS  # noqa: E402
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def main() -> None:
    from btfbench.data.synthetic.crosscheck import cross_check

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", default=",".join(DEPTH_MATERIALS))
    ap.add_argument("--texels", type=int, default=32)
    ap.add_argument("--sampling", default="ubo2003", choices=["ubo2003", "ubo2014"])
    ap.add_argument("--view-step", type=int, default=1, help="every n-th view of the sampling")
    ap.add_argument("--spp", default="", help="comma-separated spp of the footprint study (none: no study)")
    ap.add_argument("--footprint-view-step", type=int, default=9, help="every n-th view for the footprint study")
    ap.add_argument("--figure", default=None)
    args = ap.parse_args()
    s = get_sampling(args.sampling)
    views = np.arange(0, len(s), max(1, args.view_step))
    rings = sorted(set(s.theta[views].tolist()))
    results, rows, point_rows = {}, [], []
    for material in args.materials.split(","):
        t0 = time.perf_counter()
        c = cross_check(material, args.texels, s.vectors[views], s.vectors, shadows="texel")
        dt = time.perf_counter() - t0
        per_ring = [float(c.abs_dy[s.theta[views] == r].mean()) for r in rings]
        rows.append([material, args.texels, len(views), len(s), round(c.mean_abs_dy, 4), round(c.p99_abs_dy, 3),
                     round(c.mean_y, 3), *[round(x, 4) for x in per_ring]])
        print(f"{material:13s} {args.texels}^2, {len(views)} views x {len(s)} lights ({c.variant}, {dt:.0f} s), "
              f"texel-centre shadows: mean |dY| {c.mean_abs_dy:.4f}, p99 {c.p99_abs_dy:.3f}, mean Y {c.mean_y:.3f}; "
              "per view ring " + ", ".join(f"{r:g}: {x:.4f}" for r, x in zip(rings, per_ring)), flush=True)
        p = cross_check(material, args.texels, s.vectors[views], s.vectors, shadows="point")
        point_ring = [float(p.abs_dy[s.theta[views] == r].mean()) for r in rings]
        point_rows.append([material, round(p.mean_abs_dy, 4), round(p.p99_abs_dy, 3),
                           *[round(x, 4) for x in point_ring]])
        print(f"{material:13s} shadow rays from the visible point: mean |dY| {p.mean_abs_dy:.4f}, "
              f"p99 {p.p99_abs_dy:.3f}", flush=True)
        results[material] = (c, per_ring, point_ring)
    ring_cols = [f"view {r:g} deg" for r in rings]
    harness.table("cross-check (the generator's shadow model, texel-centre shadow rays)",
                  ["material", "texels", "views", "lights", "mean |dY|", "p99 |dY|", "mean Y", *ring_cols], rows)
    harness.table("shadow rays from the visible point (the generator's shadow-map interpolation)",
                  ["material", "mean |dY|", "p99 |dY|", *ring_cols], point_rows)
    spps = [int(x) for x in args.spp.split(",") if x.strip()]
    if spps:
        _footprint(args, s, spps)
    if args.figure:
        _figure(args.figure, results, rings, s, views)
        print(f"figure: {args.figure}")


def _footprint(args, s, spps) -> None:
    """The footprint study: jittered camera rays at each spp against the generator and the sharp camera."""
    from btfbench.data.synthetic.crosscheck import cross_check

    fviews = np.arange(0, len(s), max(1, args.footprint_view_step))
    rows = []
    for material in args.materials.split(","):
        sharp = luminance(cross_check(material, args.texels, s.vectors[fviews], s.vectors).mitsuba)
        for spp in spps:
            t0 = time.perf_counter()
            a, b = (cross_check(material, args.texels, s.vectors[fviews], s.vectors, spp=spp, footprint=True,
                                path_seed=k) for k in (0, 1))
            ya, yb = luminance(a.mitsuba), luminance(b.mitsuba)
            noise = float(np.abs(ya - yb).mean() / np.sqrt(2))
            to_sharp = float(np.abs(ya - sharp).mean())
            dt = time.perf_counter() - t0
            rows.append([material, spp, len(fviews), round(a.mean_abs_dy, 4), round(to_sharp, 4), round(noise, 4)])
            print(f"{material:13s} footprint, {spp} spp ({len(fviews)} views, {dt:.0f} s for two seeds): mean |dY| "
                  f"{a.mean_abs_dy:.4f} against the generator, {to_sharp:.4f} against the sharp camera, noise "
                  f"{noise:.4f}", flush=True)
    harness.table("camera footprint (rays jittered over the texel) against the point-sampling generator",
                  ["material", "spp", "views", "mean |dY| vs generator", "mean |dY| vs sharp camera",
                   "noise (seed to seed / sqrt 2)"], rows)


def _figure(path, results, rings, s, views) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(results))
    c = results[first][0]
    d = c.abs_dy.mean(axis=(2, 3))
    vi, li = np.unravel_index(d.argmax(), d.shape)
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.6))
    y_m, y_r = luminance(c.mitsuba[vi, li]), luminance(c.reference[vi, li])
    vmax = float(max(y_m.max(), y_r.max()))
    panels = ((ax[0], y_m, "Mitsuba (mesh, exact texel-centre shadows)"), (ax[1], y_r, "btfbench renderer"))
    for a, img, title in panels:
        a.imshow(img, cmap="gray", vmin=0, vmax=vmax, interpolation="nearest")
        a.set_title(title, fontsize=9)
        a.axis("off")
    im = ax[2].imshow(np.abs(y_m - y_r), cmap="magma", vmin=0, interpolation="nearest")
    ax[2].set_title(f"|dY|, view {s.theta[views[vi]]:g}/{s.phi[views[vi]]:g}, light {s.theta[li]:g}/{s.phi[li]:g}",
                    fontsize=9)
    ax[2].axis("off")
    fig.colorbar(im, ax=ax[2], fraction=0.046)
    for k, (material, (cc, per_ring, point_ring)) in enumerate(results.items()):
        ax[3].plot(rings, per_ring, marker="o", color=f"C{k}", label=f"{material} (mean {cc.mean_abs_dy:.4f})")
        ax[3].plot(rings, point_ring, marker=".", ls=":", color=f"C{k}", lw=0.9)
    ax[3].plot([], [], ls=":", color="gray", label="shadow rays from the visible point")
    ax[3].axhline(0.01, color="gray", lw=0.8, ls="--")
    ax[3].set_xlabel("view theta (deg)")
    ax[3].set_ylabel("mean |dY|")
    ax[3].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle(f"{first}: direct light with texel-centre shadows, Mitsuba vs btfbench ({c.mitsuba.shape[2]}^2 "
                 "texels)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    harness.run(main, "bench_crosscheck")
