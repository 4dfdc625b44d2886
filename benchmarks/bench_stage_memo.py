"""klobe k = 1..K fitted one after another with a shared stage memo, against each fitted from scratch (prints
numbers; no assertions).

    python benchmarks/bench_stage_memo.py                    # corduroy 16^2 x 81 x 81, k = 1..4, tol 1e-6
    python benchmarks/bench_stage_memo.py --texels 32 --reps 2

What is measured, all in this process on this machine (the fits of Table 1: ``experiments/table1.toml``'s
``[fit]``, max_iter 50, tol 1e-6, the driver's default fit threads):

* **scratch**: each k fitted with no memo (``fit_btf(..., memo=None)``), k = 1..K;
* **memo**: the same fits in the same order with one :class:`btfbench.fitting.memo.StageMemo`, as the experiment
  runner makes them: the fit of k continues from the stages the fit of k - 1 stored.

Both passes run after a warm-up pass of the same fits (so neither pays jax compilation), alternating ``--reps``
times (a shared machine's speed can drift by tens of percent within minutes, and alternating spreads the drift
over both passes), and every time is the median over the reps of the driver's ``fit_wall_s`` minus ``compile_s`` (what
the tables report).  Per k the memo pass prints the time its
record charges (its own time plus the charged time of the fit it continued from: :mod:`btfbench.fitting.memo`)
and its own time; "charged / scratch" >= 1 means the accounting does not undercount a fit from scratch.  The
parameters of the two passes are compared bit for bit.  The machine may be shared: the load average is printed.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=16)
    ap.add_argument("--material", default="corduroy")
    ap.add_argument("--max-lobes", type=int, default=4)
    ap.add_argument("--reps", type=int, default=3, help="alternating scratch / memo passes")
    args = ap.parse_args()

    from btfbench.data import synthetic
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.memo import StageMemo
    from btfbench.fitting.options import FitOptions, LMOptions
    from btfbench.models import get_model

    btf = synthetic.generate(args.material, texels=args.texels, seed=0, progress=False)
    options = FitOptions(lm=LMOptions(max_iter=50, tol=1e-6), progress=False)
    ks = range(1, args.max_lobes + 1)
    print(f"{args.material} {args.texels}^2 x {btf.n_views} x {btf.n_lights}, klobe k = 1..{args.max_lobes}, "
          f"load average at start: {os.getloadavg()[0]:.2f}")

    def seconds(fit, key="fit_wall_s", compile_key="compile_s"):
        return fit.record[key] - fit.record[compile_key]

    def chain(memo_factory):
        memo = memo_factory()
        return {k: fit_btf(get_model("klobe", lobes=k, select="fixed"), btf, options, memo=memo) for k in ks}

    chain(StageMemo)  # warm-up: compiles every program both passes run
    passes = {"scratch": [], "memo": []}
    for _ in range(args.reps):
        passes["scratch"].append(chain(lambda: None))
        passes["memo"].append(chain(StageMemo))
    for a, b in zip(passes["scratch"], passes["memo"]):
        for k in ks:
            for name in a[k].params:
                if not np.array_equal(a[k].params[name], b[k].params[name]):
                    print(f"  k = {k}: {name} differs between the passes")

    def own(fit):
        return seconds(fit, "own_wall_s", "own_compile_s") if "own_wall_s" in fit.record else seconds(fit)

    def median(name, k, fn=seconds):
        return float(np.median([fn(p[k]) for p in passes[name]]))

    print(f"medians of {args.reps} alternating passes")
    print(f"{'k':>2} {'scratch s':>10} {'memo charged s':>15} {'memo own s':>11} {'charged / scratch':>18} "
          f"{'continued from':>16}")
    for k in ks:
        source = ", ".join(s["label"] for s in passes["memo"][0][k].record.get("continued_from", [])) or "-"
        print(f"{k:>2} {median('scratch', k):>10.2f} {median('memo', k):>15.2f} {median('memo', k, own):>11.2f} "
              f"{median('memo', k) / median('scratch', k):>17.3f}x {source:>16}")
    total_scratch = sum(median("scratch", k) for k in ks)
    total_own = sum(median("memo", k, own) for k in ks)
    print(f"all {len(ks)} fits: scratch {total_scratch:.2f} s, memo {total_own:.2f} s "
          f"({total_scratch / total_own:.2f}x faster); load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    harness.run(main, "bench_stage_memo")
