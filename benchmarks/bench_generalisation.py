"""Held-out-light generalisation of klobe: the old lobe bounds against the new ones, measured in one run.

Part 1, real captures: every RTI capture under ``--root`` (folders with a ``dirs.lp``; default
``../shared/data``), downsampled to at most ``--size`` px (16: the quick run's ``[real_data] max_size``; 32:
table1's), with the real-data study's held-out lights (``experiments/studies.py`` ``real_data``: 20 % of the
lights drawn by ``numpy.random.default_rng(0)``).  Each model is fitted on the other 80 % and scored on the
held-out lights by :func:`btfbench.fitting.evaluation.score`: PTM, klobe k = 1, 2, 3 with the old bounds
(``btfbench.models.klobe.LEGACY_BOUNDS``: peak <= e^4 x the field maximum, exponents <= 256), with the new
defaults (a lobe's value half a light spacing off its axis <= 1.1 x the field maximum, exponents <= the
light-spacing bound), both with fixed k (``select="fixed"``), and klobe with the per-field k <= 2 or 3
chosen by cross-validation inside the fitted lights (``select="cv"``).

Part 2, synthetic (``--synthetic``): the fitted-light (Table 1) error of klobe k = 2 on the three synthetic
materials at ``--texels`` texels, 81 x 81 Bonn sampling, old bounds against new ones.

    python benchmarks/bench_generalisation.py                       # real captures at 16 px
    python benchmarks/bench_generalisation.py --size 32 --csv out.csv
    python benchmarks/bench_generalisation.py --capture rti-loewenkopf64     # one capture
    python benchmarks/bench_generalisation.py --no-real --synthetic --texels 8

Prints tables; no assertions.  Fit times are wall seconds on whatever the machine is doing (shared here), and
the first fit of each (lights, k) shape includes XLA compilation (the old-bounds rows run first), so they are
not rates.  LM settings: klobe's own (tol 1e-4); table1.toml's real-data study runs with ``tol = 1e-6``.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from btfbench.data.io.rti import read_rti
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.evaluation import score
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import get_model
from btfbench.models.klobe import LEGACY_BOUNDS
import harness  # noqa: E402  (machine, versions, peak RSS, --json)

ROOT = Path(__file__).resolve().parents[2] / "shared" / "data"

#: (label, model id, options) of part 1.
REAL_MODELS = [("ptm", "ptm", {})]
REAL_MODELS += [(f"klobe k={k} old bounds", "klobe", {"lobes": k, "select": "fixed", **LEGACY_BOUNDS})
                for k in (1, 2, 3)]
REAL_MODELS += [(f"klobe k={k}", "klobe", {"lobes": k, "select": "fixed"}) for k in (1, 2, 3)]
REAL_MODELS += [(f"klobe k<={k} cv", "klobe", {"lobes": k, "select": "cv"}) for k in (2, 3)]


def heldout_mask(n_lights: int, holdout: float = 0.2, seed: int = 0) -> np.ndarray:
    """The real-data study's fitted-light mask ``[L]`` (True = fitted): ``holdout`` of the lights drawn by
    ``default_rng(seed)`` are held out, exactly as ``btfbench.experiments.studies.real_data`` draws them."""
    rng = np.random.default_rng(seed)
    mask = np.ones(n_lights, dtype=bool)
    mask[rng.choice(n_lights, size=max(1, int(round(holdout * n_lights))), replace=False)] = False
    return mask


def captures(root: Path, only: str | None = None) -> list[Path]:
    """The RTI capture folders under ``root`` (``only``: those whose path relative to ``root`` matches it as a
    glob, e.g. ``rti-loewenkopf64``)."""
    found = sorted({p.parent for p in root.glob("**/dirs.lp")}) if root.is_dir() else []
    return [f for f in found if only is None or f.relative_to(root).match(only)]


def real_table(root: Path, size: int, max_iter: int, models=REAL_MODELS, only: str | None = None) -> pd.DataFrame:
    rows = []
    for folder in captures(root, only):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            btf = read_rti(folder, max_size=size)
        mask = heldout_mask(btf.n_lights)
        options = FitOptions(lm=LMOptions(max_iter=max_iter), light_mask=tuple(bool(b) for b in mask))
        for label, model_id, opts in models:
            model = get_model(model_id, **opts)
            t0 = time.perf_counter()
            fit = fit_btf(model, btf, options)
            seconds = time.perf_counter() - t0
            sc = score(btf, fit, lights=np.flatnonzero(~mask))
            used = fit.record.get("lobes_used")
            rows.append({"capture": folder.relative_to(root).as_posix(), "size": f"{btf.height}x{btf.width}",
                         "fitted": int(mask.sum()), "held_out": int((~mask).sum()), "model": label,
                         "heldout_psnr_db": sc["psnr"], "heldout_rmse": sc["rmse"],
                         "heldout_max_abs": sc["max_abs_luminance_error"],
                         "fitted_lights_rmse": float(np.sqrt(np.mean(fit.stats["loss"]))),
                         "lobes_used": "" if used is None else " ".join(f"{k}:{v}" for k, v in used.items()),
                         "fit_s": seconds})
            print(f"{rows[-1]['capture']:24s} {label:22s} held-out PSNR {sc['psnr']:6.2f} dB  "
                  f"RMSE {sc['rmse']:.5f}  max {sc['max_abs_luminance_error']:.4f}  {seconds:5.1f} s", flush=True)
    return pd.DataFrame(rows)


def synthetic_table(texels: int, max_iter: int) -> pd.DataFrame:
    from btfbench.data.synthetic import generate

    rows = []
    for name in ("corduroy", "knitted_wool", "proposte"):
        btf = generate(name, texels=texels, seed=0)
        for label, opts in (("klobe k=2 old bounds", {"lobes": 2, "select": "fixed", **LEGACY_BOUNDS}),
                            ("klobe k=2", {"lobes": 2, "select": "fixed"})):
            t0 = time.perf_counter()
            fit = fit_btf(get_model("klobe", **opts), btf, FitOptions(lm=LMOptions(max_iter=max_iter)))
            seconds = time.perf_counter() - t0
            sc = score(btf, fit)
            rows.append({"material": name, "texels": texels, "model": label,
                         "mean_abs_luminance_error": sc["mean_abs_luminance_error"], "rmse": sc["rmse"],
                         "max_abs": sc["max_abs_luminance_error"], "fit_s": seconds})
            print(f"{name:14s} {label:22s} mean |dY| {sc['mean_abs_luminance_error']:.5f}  RMSE {sc['rmse']:.5f}  "
                  f"{seconds:5.1f} s", flush=True)
    return pd.DataFrame(rows)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=ROOT)
    ap.add_argument("--size", type=int, default=16, help="longer side of each capture after downsampling")
    ap.add_argument("--capture", default=None, help="only the captures whose path under --root matches this glob")
    ap.add_argument("--max-iter", type=int, default=50)
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--synthetic", action="store_true", help="also part 2 (fitted-light errors, synthetic)")
    ap.add_argument("--texels", type=int, default=8)
    ap.add_argument("--csv", type=Path, help="write the tables here (part 2 as <stem>_synthetic.csv)")
    args = ap.parse_args(argv)
    pd.set_option("display.width", 200)
    pd.set_option("display.max_columns", 20)
    if not args.no_real:
        real = real_table(args.root, args.size, args.max_iter, only=args.capture)
        if len(real):
            print(real.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
            wide = real.pivot(index="capture", columns="model", values="heldout_psnr_db")
            print("\nheld-out PSNR (dB)\n" + wide[[m for m, _, _ in REAL_MODELS]].round(2).to_string())
            if args.csv:
                real.to_csv(args.csv, index=False)
        else:
            print(f"no RTI captures under {args.root}")
    if args.synthetic:
        syn = synthetic_table(args.texels, args.max_iter)
        print(syn.to_string(index=False, float_format=lambda v: f"{v:.5g}"))
        if args.csv:
            syn.to_csv(args.csv.with_name(args.csv.stem + "_synthetic.csv"), index=False)


if __name__ == "__main__":
    harness.run(main, "bench_generalisation")
