"""Table 1's ratios to PTM on a synthetic material, clean and through measured-like captures with misregistration.

Renders ``--material`` once (clean), then applies the measured-like capture
(:mod:`btfbench.data.synthetic.measured`: sensor noise, clipping, misregistration, 8-bit sRGB JPEG) with each
``--registration`` length (texels) per view (one shift per view, shared by its lights) and per image (one shift
per view and light, as when every (view, light) image is rectified on its own), fits Lafortune (2 lobes), PTM and
k-lobe (k = 2 fixed, the paper's) to each (``max_iter`` 50, as the Table 1 configs) and prints each model's mean
|dY| against the data it was fitted to, klobe/PTM and Lafortune/PTM beside the paper's range on real cloth, and
the mean |dY| the capture adds to the clean data.  A per-view error can be absorbed by the per-view models (PTM,
k-lobe: one fit per view); a per-image one cannot be absorbed by any of them.

    python benchmarks/bench_capture_ratios.py --material yarn_twill --texels 16 --spp 64 --registration 0.5,0.75,1
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from btfbench.data.colour import luminance  # noqa: E402
from btfbench.data.synthetic import MATERIALS, generate  # noqa: E402
from btfbench.data.synthetic.measured import MeasuredSettings  # noqa: E402
from btfbench.experiments.tables import PAPER_TABLE1  # noqa: E402
from btfbench.fitting.driver import fit_btf  # noqa: E402
from btfbench.fitting.evaluation import score  # noqa: E402
from btfbench.fitting.options import FitOptions, LMOptions  # noqa: E402
from btfbench.models.registry import get_model  # noqa: E402
import harness  # noqa: E402  (machine, versions, peak RSS, --json)

MODELS = (("lafortune", {"lobes": 2}), ("ptm", {}), ("klobe", {"lobes": 2, "select": "fixed"}))


def _paper_range() -> str:
    k = [p["klobe(lobes=2)"] / p["ptm"] for p in PAPER_TABLE1.values()]
    lf = [p["lafortune(lobes=2)"] / p["ptm"] for p in PAPER_TABLE1.values()]
    return f"klobe/PTM {min(k):.2f}-{max(k):.2f}, Lafortune/PTM {min(lf):.2f}-{max(lf):.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="yarn_twill", choices=MATERIALS)
    ap.add_argument("--texels", type=int, default=16)
    ap.add_argument("--spp", type=int, default=64, help="camera paths per texel (path-traced materials)")
    ap.add_argument("--registration", default="0.5,1", help="comma-separated largest shifts, texels")
    args = ap.parse_args()
    t0 = time.perf_counter()
    spp = args.spp if args.material.startswith("yarn_") else None
    clean = generate(args.material, args.texels, spp=spp, seed=0)
    print(f"{args.material} {args.texels}^2 rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    variants = [("clean", "", 0.0, None)]
    for px in (float(x) for x in args.registration.split(",") if x.strip()):
        for per in ("view", "image"):
            variants.append((f"capture, {px:g} texel per {per}", per, px,
                             MeasuredSettings(registration_per=per, registration_px=px)))
    rows = []
    for name, per, px, settings in variants:
        t0 = time.perf_counter()
        btf = clean if settings is None else generate(args.material, args.texels, spp=spp, seed=0,
                                                      measured=settings, clean=clean)
        added = float(np.abs(luminance(btf.data) - luminance(clean.data)).mean())
        err = {}
        for model_id, options in MODELS:
            fit = fit_btf(get_model(model_id, **options), btf, FitOptions(lm=LMOptions(max_iter=50)))
            err[model_id] = score(btf, fit)["mean_abs_luminance_error"]
        k_ratio, l_ratio = err["klobe"] / err["ptm"], err["lafortune"] / err["ptm"]
        rows.append([name, round(added, 4), *(round(err[m], 4) for m, _ in MODELS), round(k_ratio, 3),
                     round(l_ratio, 3)])
        print(f"{name:28s} adds {added:.4f}; mean |dY| Lafortune {err['lafortune']:.4f}, PTM {err['ptm']:.4f}, "
              f"k-lobe {err['klobe']:.4f}; klobe/PTM {k_ratio:.3f}, Lafortune/PTM {l_ratio:.3f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"the paper's real cloth: {_paper_range()}")
    harness.table(f"{args.material} {args.texels}^2: ratios to PTM", ["data", "mean |dY| added", "Lafortune",
                                                                       "PTM", "k-lobe", "klobe/PTM",
                                                                       "Lafortune/PTM"], rows)


if __name__ == "__main__":
    harness.run(main, "bench_capture_ratios")
