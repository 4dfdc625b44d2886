"""What multiple bounces and translucency do to the Table 1 models on a path-traced yarn material.

Renders ``--material`` twice with the same seed and spp: with the path tracer's default depth (interreflection
between and inside the translucent yarns) and with ``max_depth = 1`` (direct light with shadows only), fits
Lafortune (2 lobes), PTM and k-lobe (k = 2 fixed, the paper's) to each (``max_iter`` 50, as the Table 1 configs)
and prints each model's mean |dY|, the change, and the two ratios to PTM.  The mean |dY| between the two
renderings says how much light the bounces add.

    python benchmarks/bench_interreflection.py --material yarn_twill --texels 16 --spp 64
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from btfbench.data.colour import luminance  # noqa: E402
from btfbench.data.synthetic import PATH_TRACED_MATERIALS, generate  # noqa: E402
import harness  # noqa: E402  (machine, versions, peak RSS, --json)

MODELS = (("lafortune", {"lobes": 2}), ("ptm", {}), ("klobe", {"lobes": 2, "select": "fixed"}))


def main() -> None:
    from btfbench.data.synthetic.pathtrace import PathSettings
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.evaluation import score
    from btfbench.fitting.options import FitOptions, LMOptions
    from btfbench.models.registry import get_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="yarn_twill", choices=PATH_TRACED_MATERIALS)
    ap.add_argument("--texels", type=int, default=16)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--models", default="lafortune,ptm,klobe", help="a subset of lafortune, ptm, klobe")
    args = ap.parse_args()
    chosen = [(m, o) for m, o in MODELS if m in args.models.split(",")]
    full = PathSettings(spp=args.spp)
    variants = {"bounces": full, "direct": dataclasses.replace(full, max_depth=1)}
    btfs = {}
    for name, settings in variants.items():
        t0 = time.perf_counter()
        btfs[name] = generate(args.material, args.texels, settings=settings)
        print(f"{args.material} {args.texels}^2, {args.spp} spp, max_depth {settings.max_depth}: "
              f"mean Y {luminance(btfs[name].data).mean():.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    added = np.abs(luminance(btfs["bounces"].data) - luminance(btfs["direct"].data)).mean()
    print(f"the bounces add a mean |dY| of {added:.4f}", flush=True)
    errors = {name: {} for name in variants}
    for name, btf in btfs.items():
        for model_id, options in chosen:
            model = get_model(model_id, **options)
            fit = fit_btf(model, btf, FitOptions(lm=LMOptions(max_iter=50)))
            errors[name][model_id] = score(btf, fit)["mean_abs_luminance_error"]
            print(f"  {name:8s} {model.label:20s} mean |dY| {errors[name][model_id]:.5f}", flush=True)
    rows = []
    for model_id in errors["direct"]:
        d, b = errors["direct"][model_id], errors["bounces"][model_id]
        rows.append([model_id, round(d, 5), round(b, 5), round(b - d, 5)])
        print(f"{model_id:10s} direct {d:.5f}  with bounces {b:.5f}  change {b - d:+.5f}")
    for name in variants:
        e = errors[name]
        if "ptm" in e:
            print(f"{name:8s} " + ", ".join(f"{m}/PTM {e[m] / e['ptm']:.2f}" for m in e if m != "ptm"))
    harness.table("models", ["model", "direct only", "with bounces", "change"], rows)


if __name__ == "__main__":
    harness.run(main, "bench_interreflection")
