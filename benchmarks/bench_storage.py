"""Scores at each texture storage precision (f32, f16, u8) of every model fitted once to one material.

    python benchmarks/bench_storage.py                          # corduroy, 16^2 texels, ubo2003 81 x 81
    python benchmarks/bench_storage.py --material proposte --texels 32

Each model is fitted with ``btfbench fit`` (klobe k = 2 fixed, ptm, lafortune k = 2, pca c = 8, neural at its
defaults) and scored on all lights at each precision (:func:`btfbench.gpu.storage.stored_fit`, what the shader
sees; the same as ``btfbench score --precision``).  For klobe, the u8 loss is split by channel group (lobe axes
a, b, c; exponents n; colour: one group at 8 bits, the rest float32) and the exponents stored linearly instead
of as log2 are scored too.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

import harness  # noqa: E402  (machine, versions, peak RSS, --json)

MODELS = (("klobe", ["--lobes", "2", "--select", "fixed"]), ("ptm", []), ("lafortune", ["--lobes", "2"]),
          ("pca", ["--components", "8"]), ("neural", []))
PRECISIONS = ("f32", "f16", "u8")


def main() -> None:
    from btfbench.cli import main as cli
    from btfbench.data.io import open_btf
    from btfbench.fitting.evaluation import score
    from btfbench.gpu.storage import quantise, stored_fit
    from btfbench.models import load_fit

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="corduroy")
    ap.add_argument("--texels", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data.btfn"
        cli(["generate", args.material, "-o", str(data), "--texels", str(args.texels), "--seed", str(args.seed),
             "--quiet"])
        btf = open_btf(data)
        rows, fits = [], {}
        for model_id, flags in MODELS:
            out = Path(tmp) / f"{model_id}.fit"
            cli(["fit", str(data), "--model", model_id, *flags, "-o", str(out), "--quiet"])
            fits[model_id] = fit = load_fit(out)
            s = {p: score(btf, stored_fit(fit, p)) for p in PRECISIONS}
            rows.append([model_id] + [round(s[p]["psnr"], 2) for p in PRECISIONS]
                        + [round(s[p]["mean_abs_luminance_error"], 5) for p in PRECISIONS]
                        + [round(s["u8"]["psnr"] - s["f32"]["psnr"], 2)])
            print(f"{model_id:10s} PSNR f32 {rows[-1][1]:6.2f}  f16 {rows[-1][2]:6.2f}  u8 {rows[-1][3]:6.2f} dB",
                  flush=True)
        harness.table(f"{args.material} {args.texels}^2: scores per storage precision",
                      ["model", "psnr f32", "psnr f16", "psnr u8", "mean |dY| f32", "mean |dY| f16", "mean |dY| u8",
                       "u8 - f32 dB"], rows)

        fit = fits["klobe"]
        u8 = stored_fit(fit, "u8")
        full = np.asarray(fit.params["lobes"], np.float32)
        split = []
        for label, idx in (("a, b, c", [0, 1, 2]), ("n (log2)", [3])):
            mixed = full.copy()
            mixed[..., idx] = u8.params["lobes"][..., idx]
            split.append([label, round(score(btf, dataclasses.replace(fit, params={**fit.params, "lobes": mixed}))
                                       ["psnr"], 2)])
        split.append(["colour", round(score(btf, dataclasses.replace(fit, colour=u8.colour))["psnr"], 2)])
        linear = quantise(full).values()                      # every channel linear, the exponents too
        split.append(["all, n linear", round(score(btf, dataclasses.replace(u8, params={**u8.params,
                                                                                        "lobes": linear}))["psnr"], 2)])
        split.append(["all, n log2 (u8)", rows[0][3]])
        for label, psnr in split:
            print(f"klobe with {label:18s} at 8 bits: PSNR {psnr:6.2f} dB")
        harness.table("klobe: u8 PSNR by channel group (the rest float32)", ["at 8 bits", "psnr"], split)


if __name__ == "__main__":
    harness.run(main, "bench_storage")
