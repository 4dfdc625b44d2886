"""The neural family against PTM at a tenth of its bytes: held-out-light PSNR per decoder size and schedule.

    python benchmarks/bench_neural_goal.py                                     # 3 materials at 64^2
    python benchmarks/bench_neural_goal.py --materials corduroy --texels 32 \\
        --configs "latent=8,hidden=32;latent=32,hidden=64,steps=8000"

The goal it measures: on a synthetic material, a ``neural`` configuration at no more than a tenth of PTM's
bytes per texel (float32, the shared decoder amortised over the material's texels,
:func:`btfbench.experiments.ratedistortion.storage_bytes`) that reaches PTM's held-out-light PSNR or better.
Held-out lights are the rate-distortion study's split (:func:`btfbench.experiments.rd_study._split`: a seeded
20 % of the lights left out of every fit, scored on those only), so the numbers are the RD study's
``heldout_psnr_db``.  Per material: PTM once, then every ``--configs`` entry (``;``-separated lists of
``knob=value``, the neural model's options: ``latent``, ``hidden``, ``layers``, ``steps``, ``batch``,
``learning_rate``, ``epochs``); each row prints bytes per texel (at the material's size and at 256^2), the
held-out PSNR and its difference to PTM's, the final training MSE, the training time and samples/s, and the
loss curve's first, middle and last windows (the curve of every fit is in ``--json``'s output).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402

import harness  # noqa: E402  (machine, versions, peak RSS, --json)
from bench_neural import _fit, _material  # noqa: E402  (the same rendering cache and fit call)

MATERIALS = ("corduroy", "knitted_wool", "proposte")
DEFAULT_CONFIGS = ("latent=8,hidden=32", "latent=16,hidden=64,steps=8000",
                   "latent=32,hidden=64,steps=8000", "latent=32,hidden=128,layers=3,steps=16000")


def _parse_configs(text: str) -> list[dict]:
    """``"latent=8,hidden=32;latent=16"`` -> ``[{"latent": 8, "hidden": 32}, {"latent": 16}]``."""
    out = []
    for entry in (e.strip() for e in text.split(";")):
        if not entry:
            continue
        options = {}
        for pair in entry.split(","):
            key, _, value = pair.partition("=")
            if not value:
                raise SystemExit(f"--configs: {pair!r} is not knob=value")
            options[key.strip()] = float(value) if key.strip() == "learning_rate" else int(value)
        out.append(options)
    return out


def _fit_and_score(model, btf, fitted, held):
    """``(fit, held-out score, fit seconds)`` of ``model`` fitted on the ``fitted`` lights of ``btf``."""
    from btfbench.fitting.evaluation import score

    fit, seconds = _fit(model, btf, fitted)
    return fit, score(btf, fit, lights=np.flatnonzero(held)), seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--texels", type=int, default=64)
    ap.add_argument("--configs", default=";".join(DEFAULT_CONFIGS),
                    help="';'-separated neural configurations, each 'knob=value,...'")
    ap.add_argument("--workdir", default="/tmp/btfbench-bench-neural-goal")
    args = ap.parse_args()

    from btfbench.experiments.ratedistortion import storage_bytes
    from btfbench.experiments.rd_study import DEFAULTS, _split
    from btfbench.models import get_model

    configs = _parse_configs(args.configs)
    models = [get_model("neural", **c) for c in configs]  # bad knobs stop here, before any rendering
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    rows, goal = [], {}
    for name in args.materials.split(","):
        btf = _material(name, args.texels, workdir)
        _, fitted, held = _split(btf, float(DEFAULTS["holdout"]))
        shape = (btf.height, btf.width, btf.n_views, btf.n_lights)

        def size(model):
            sb = storage_bytes(model, *shape)
            return sb.bytes_per_texel, sb.per_texel_amortised[256 * 256]

        ptm = get_model("ptm")
        _, sc, seconds = _fit_and_score(ptm, btf, fitted, held)
        ptm_bytes, ptm_bytes_256 = size(ptm)
        ptm_psnr = float(sc["psnr"])
        rows.append([name, "ptm", round(ptm_bytes, 1), round(ptm_bytes_256, 1), 1.0, round(ptm_psnr, 2), 0.0,
                     "", round(seconds, 1), "", ""])
        print(f"{name} {args.texels}^2: PTM {ptm_bytes:.1f} B/texel, held-out PSNR {ptm_psnr:.2f} dB "
              f"({seconds:.1f} s)", flush=True)
        goal[name] = []
        for options, model in zip(configs, models):
            fit, sc, seconds = _fit_and_score(model, btf, fitted, held)
            nbytes, nbytes_256 = size(model)
            psnr = float(sc["psnr"])
            tr = fit.record.get("training", {})
            curve = [float(x) for x in tr.get("loss_curve", [])]
            shown = " -> ".join(f"{curve[i]:.2e}" for i in sorted({0, len(curve) // 2, len(curve) - 1})) if curve \
                else ""
            label = ",".join(f"{k}={v}" for k, v in options.items())
            met = nbytes <= ptm_bytes / 10 and psnr >= ptm_psnr
            if met:
                goal[name].append(label)
            rows.append([name, f"neural({label})", round(nbytes, 1), round(nbytes_256, 1),
                         round(nbytes / ptm_bytes, 4), round(psnr, 2), round(psnr - ptm_psnr, 2),
                         f"{tr.get('final_train_mse') or float('nan'):.3g}", round(seconds, 1),
                         f"{tr.get('samples_per_s') or float('nan'):,.0f}", shown])
            print(f"  neural({label}): {nbytes:.1f} B/texel ({nbytes / ptm_bytes:.3f} of PTM), held-out PSNR "
                  f"{psnr:.2f} dB ({psnr - ptm_psnr:+.2f} vs PTM), {seconds:.1f} s, loss {shown}"
                  f"{'  <- goal met' if met else ''}", flush=True)
    import pandas as pd

    columns = ["material", "model", "B/texel", "B/texel at 256^2", "bytes / PTM's", "held-out PSNR dB",
               "dB vs PTM", "final train MSE", "fit s", "samples/s", "loss curve (first -> mid -> last)"]
    print()
    print(pd.DataFrame(rows, columns=columns).to_markdown(index=False))
    harness.table(f"neural vs PTM, {args.texels}^2, held-out lights ({int(100 * DEFAULTS['holdout'])} %)",
                  columns, rows)
    for name, met in goal.items():
        print(f"{name}: goal (<= 1/10 of PTM's bytes at >= PTM's held-out PSNR) "
              + (f"met by {'; '.join(met)}" if met else "not met by any configuration"))


if __name__ == "__main__":
    harness.run(main, "bench_neural_goal")
