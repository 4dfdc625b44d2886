"""Image-space evaluation of every Table 1 model on one material: time per stage (truth, renders, metrics).

    python benchmarks/bench_evaluate.py                      # corduroy 64^2, table1's models, 12 frames of 256^2
    python benchmarks/bench_evaluate.py --frames 4 --size 64 --texels 16     # a quick look
    python benchmarks/bench_evaluate.py --material yarn_twill --texels 16 --spp 16   # path-traced (btfbench[mitsuba])

The material is generated (:func:`btfbench.data.synthetic.generate`, ``--material``, ``--texels``) and every model
of ``experiments/table1.toml`` is fitted once with that config's ``[fit]`` settings (not timed as part of the
evaluation; the fits are kept under ``--cache`` so a rerun starts at the evaluation).  Then
:func:`btfbench.experiments.imageeval.evaluate` renders the protocol's frames (``--frames`` of ``--size`` pixels,
``--device``: GL when an EGL context exists, else the CPU reference) and scores them; the stages are the
evaluation's own clock (``info["timings"]``: the truth frames, every model's renders, the metrics), next to the
wall time of the whole call.  Prints one line per stage and one per model (mean FLIP, worst FLIP, ms per frame).
``--check`` then scores every (frame, model) pair again with the ``flip-evaluator`` package itself (the metrics'
``backend="flip-evaluator"``, one package call per pair and FLIP kind: the slow way) and prints the largest
difference of each metric and of the FLIP maps from the evaluation's own values, and the time that took.
``--flip-threads N`` sets ``OMP_NUM_THREADS`` before anything is imported: the OpenMP threads of the package in
``--check``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if "--flip-threads" in sys.argv[:-1]:      # before flip-evaluator's OpenMP runtime starts
    os.environ["OMP_NUM_THREADS"] = sys.argv[sys.argv.index("--flip-threads") + 1]

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import harness  # noqa: E402  (machine, versions, peak RSS, --json)

TARGET_S = 120.0


def _fits(btf, cache: Path, only):
    """Every table1 model fitted on ``btf`` with table1's ``[fit]`` settings, loaded from ``cache`` when there."""
    from btfbench.experiments.config import load_config
    from btfbench.experiments.services import LM_KEYS
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.options import FitOptions, LMOptions
    from btfbench.models import get_model, load_fit

    cfg = load_config("table1")
    lm = LMOptions(**{k: v for k, v in cfg.fit.items() if k in LM_KEYS})
    options = FitOptions(lm=lm, progress=False, **{k: v for k, v in cfg.fit.items() if k not in LM_KEYS})
    fits, labels = [], []
    for spec in cfg.models:
        if only and spec.label not in only:
            continue
        path = cache / f"{btf.content_hash[:16]}-{spec.label}"
        t0 = time.perf_counter()
        if path.is_dir():
            fit, how = load_fit(path), "loaded"
        else:
            fit = fit_btf(get_model(spec.id, **spec.options), btf, options)
            if spec.id != "raw":
                fit.save(path)
            how = "fitted"
        print(f"  {how:<7} {spec.label:<48} {time.perf_counter() - t0:7.1f} s", flush=True)
        fits.append(fit)
        labels.append(spec.label)
    return fits, labels


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--material", default="corduroy")
    p.add_argument("--texels", type=int, default=64)
    p.add_argument("--spp", type=int, default=None,
                   help="camera paths per texel of a path-traced material (yarn_*; default the generator's)")
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--device", default="auto", choices=["auto", "gl", "cpu"])
    p.add_argument("--models", default=None, help="comma-separated table1 labels (default: all of them)")
    p.add_argument("--cache", default="/tmp/btfbench-bench-evaluate", help="folder the fits are kept in")
    p.add_argument("--flip-threads", type=int, default=None,
                   help="OMP_NUM_THREADS for flip-evaluator's OpenMP in --check (default: the environment's)")
    p.add_argument("--check", action="store_true",
                   help="score every pair again with the flip-evaluator package and print the largest differences")
    a = p.parse_args(argv)

    from btfbench.data.synthetic import generate
    from btfbench.experiments.imageeval import PROTOCOL, evaluate

    t0 = time.perf_counter()
    btf = generate(a.material, a.texels, spp=a.spp)
    print(f"{a.material} {a.texels}x{a.texels} ({btf.n_views} views x {btf.n_lights} lights) generated in "
          f"{time.perf_counter() - t0:.1f} s; fits (table1.toml models and [fit]):", flush=True)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    fits, labels = _fits(btf, cache, a.models.split(",") if a.models else None)

    t1 = time.perf_counter()
    result = evaluate(btf, fits, a.frames, a.size, labels=labels, device=a.device)
    wall = time.perf_counter() - t1
    tm = result.info["timings"]
    print(f"\nevaluate ({PROTOCOL}): {len(fits)} models, {a.frames} frames of {a.size}x{a.size}, "
          f"device {result.info['device']}, truth {result.info['data']['truth']}, OMP_NUM_THREADS "
          f"{os.environ.get('OMP_NUM_THREADS', 'unset')}")
    rows = [["truth", tm["truth_s"]], ["renders", tm["render_s"]], ["metrics", tm["metrics_s"]],
            ["evaluate (wall)", wall]]
    for name, sec in rows:
        print(f"  {name:<16} {sec:8.1f} s")
    print(f"  target: evaluate under {TARGET_S:.0f} s: {'met' if wall < TARGET_S else 'NOT met'}")
    harness.table("stages (seconds)", ["stage", "seconds"], [[n, round(s, 2)] for n, s in rows])
    print(f"\n{'model':<48}{'FLIP mean':>10}{'FLIP worst':>11}{'ms/frame':>10}")
    model_rows = []
    for r in result.summary.itertuples():
        ms = 1e3 * r.frame_time_s
        print(f"{r.model:<48}{r.flip_mean:>10.4f}{r.flip_worst:>11.4f}{ms:>10.1f}")
        model_rows.append([r.model, round(r.flip_mean, 4), round(r.flip_worst, 4), round(ms, 1)])
    harness.table("models", ["model", "FLIP mean", "FLIP worst", "ms/frame"], model_rows)
    if result.info["data"]["truth"] == "pathtraced":
        _noise_floor(btf, result)
    if a.check:
        _check(result)
    return 0


def _noise_floor(btf, result) -> None:
    """Path-traced truth: FLIP between each frame's truth and the same frame path-traced from other streams (frame
    index + 1000), at the evaluation's exposure: what the truth's own noise costs a perfect model, roughly."""
    import dataclasses

    import numpy as np

    from btfbench.experiments.imageeval.metrics import FrameScorer
    from btfbench.experiments.imageeval.truth import PathTracedTruth
    from btfbench.gpu.reference import raycast_gbuffer

    maker, flips = PathTracedTruth(btf), []
    for f in result.frames:
        gb = raycast_gbuffer(f.scene, f.camera, f.size)
        a, b = maker.render(f, gb), maker.render(dataclasses.replace(f, index=f.index + 1000), gb)
        flips.append(FrameScorer(a, gb["mask"], result.info["exposure"], hdr=True).score(b)[0]["flip"])
    print(f"\ntruth noise floor (truth vs the truth from other path-tracer streams): FLIP mean {np.mean(flips):.4f}, "
          f"worst {np.max(flips):.4f}")
    harness.table("truth noise floor", ["FLIP mean", "FLIP worst"], [[round(float(np.mean(flips)), 4),
                                                                       round(float(np.max(flips)), 4)]])


def _check(result) -> None:
    """Every (frame, model) pair scored again with the flip-evaluator backend; the largest differences."""
    import numpy as np

    from btfbench.experiments.imageeval.metrics import METRICS, FrameScorer

    t0 = time.perf_counter()
    worst = dict.fromkeys(METRICS, 0.0)
    worst_map = 0.0
    pf = result.per_frame.set_index(["model", "frame"])
    for j, (f, truth, mask) in enumerate(zip(result.frames, result.truth, result.masks)):
        scorer = FrameScorer(truth, mask, result.info["exposure"], hdr=result.info["data"]["hdr"],
                             backend="flip-evaluator")
        for label in result.labels:
            values, fmap = scorer.score(result.renders[label][j])
            for m in METRICS:
                mine = float(pf.loc[(label, f.index), m])
                if np.isfinite(mine) or np.isfinite(values[m]):
                    worst[m] = max(worst[m], abs(mine - values[m]))
            worst_map = max(worst_map, float(np.abs(fmap - result.flip_maps[label][j]).max()))
    seconds = time.perf_counter() - t0
    ours = result.info["timings"]["metrics_s"]
    print(f"\ncheck against flip-evaluator ({len(result.frames) * len(result.labels)} pairs): largest |difference| "
          + ", ".join(f"{m} {v:.2g}" for m, v in worst.items()) + f"; FLIP maps {worst_map:.2g} per pixel")
    print(f"  metrics with flip-evaluator, one call per pair and FLIP kind: {seconds:.1f} s; this evaluation's "
          f"metrics stage: {ours:.1f} s (ratio {seconds / ours:.2f})")
    harness.table("check against flip-evaluator", ["metric", "largest |difference|"],
                  [[m, float(f"{v:.3g}")] for m, v in worst.items()] + [["flip map (per pixel)", float(f"{worst_map:.3g}")]])
    harness.table("metrics stage, same run", ["FLIP", "seconds"],
                  [["flip-evaluator per pair (--check)", round(seconds, 1)], ["btfbench (evaluate)", round(ours, 1)]])


if __name__ == "__main__":
    harness.run(main, "bench_evaluate")
