"""The neural baseline (``models/neural.py``) beside the paper's models on the same data: training throughput
(samples/s), final training loss, fit time as a ratio to PTM and klobe fitted in the same run, memory, held-out
light and view errors, GL frame time and GL-vs-CPU agreement (prints numbers; no assertions).

    python benchmarks/bench_neural.py                                   # 3 materials, 16^2 texels, 81 x 81
    python benchmarks/bench_neural.py --materials corduroy --texels 32 --steps 4000
    python benchmarks/bench_neural.py --baselines ptm,klobe,lafortune   # lafortune is the slow one

Data: the synthetic ``corduroy``, ``knitted_wool`` and ``proposte`` materials (the quick run's), rendered once
into ``--workdir`` (native stores, memory-mapped like every fit of the runner).

Per material and model, three fits:

* **all**: every light and view; scored on all of them (the Table 1 number);
* **held-out lights**: 20 % of the lights (seeded) left out of the fit, scored on those only;
* **held-out views**: every 5th view (17 of 81) left out of the fit (``BTF.subset``), scored on those only --
  per-view models interpolate them from the 4 nearest fitted views (paper eq. 3), the per-texel ``neural`` and
  ``lafortune`` evaluate them directly.

Throughput: every model is fitted once on the first material before anything is timed (the neural model's
first fit, which includes jax's compilation, is reported as ``cold``); every number after it is warm.
``samples/s`` = optimiser steps x minibatch size / training seconds (``record["training"]``: the jitted Adam
blocks plus the host-side minibatch draws).  Fit-time ratios are wall times of ``fit_btf`` in the same process.  The machine may be shared with other
jobs: the load average is printed, and rates move with it.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import harness  # noqa: E402  (machine, versions, peak RSS, --json)

MATERIALS = ("corduroy", "knitted_wool", "proposte")
BASELINES = {"ptm": {}, "klobe": {"lobes": 2}, "lafortune": {"lobes": 2}}


def _material(name: str, texels: int, workdir: Path):
    from btfbench.data import synthetic
    from btfbench.data.io import load_native, save_native

    path = workdir / f"{name}-{texels}.btfn"
    if not path.exists():
        btf = synthetic.generate(name, texels=texels, seed=0)
        btf.name = name
        save_native(btf, path)
    btf = load_native(path)
    btf.name = name
    return btf


def _fit(model, btf, mask=None):
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.options import FitOptions

    t0 = time.perf_counter()
    fit = fit_btf(model, btf, FitOptions(light_mask=None if mask is None else tuple(bool(m) for m in mask)))
    return fit, time.perf_counter() - t0


def _frame_ms(fit) -> float:
    from btfbench.gpu.context import gl_available
    from btfbench.gpu.renderer import GLRenderer
    from btfbench.gpu.scene import Camera, Light

    if not gl_available():
        return float("nan")
    r = GLRenderer(fit)
    try:
        return 1e3 * r.time_frames("sphere", Camera(60.0, 30.0), [Light.directional(40.0, 120.0)], 256, frames=10,
                                   warmup=2)
    finally:
        r.release()


def _gl_vs_cpu(fit) -> float:
    from btfbench.gpu.context import gl_available
    from btfbench.gpu.reference import shade
    from btfbench.gpu.renderer import GLRenderer
    from btfbench.gpu.scene import Camera, Light

    if not gl_available():
        return float("nan")
    lights = [Light.directional(40.0, 200.0), Light.point([1.07, 2.13, 3.01], 14.0)]
    r = GLRenderer(fit, cube_resolution=64)
    try:
        worst = 0.0
        for scene, cam in (("plane", Camera(50.0, 100.0)), ("sphere", Camera(50.0, 100.0)),
                           ("torus", Camera(60.0, 30.0, distance=4.5))):
            img, _ = r.render(scene, cam, lights, size=64)
            ref = shade(fit, r.gbuffer(scene, cam, 64), cam, lights, cube_resolution=64)
            worst = max(worst, float(np.abs(img - ref).max()))
        return worst
    finally:
        r.release()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--texels", type=int, default=16)
    ap.add_argument("--steps", type=int, default=None, help="neural steps (default: the model's, 2000)")
    ap.add_argument("--batch", type=int, default=None, help="neural minibatch (default: the model's, 4096)")
    ap.add_argument("--baselines", default="ptm,klobe", help=f"comma list of {sorted(BASELINES)}")
    ap.add_argument("--workdir", default="/tmp/btfbench-bench-neural")
    args = ap.parse_args()

    from btfbench.fitting.evaluation import score
    from btfbench.models import get_model

    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    opts = {k: v for k, v in (("steps", args.steps), ("batch", args.batch)) if v is not None}
    neural = get_model("neural", **opts)
    models = [("neural", neural)] + [
        (m + "".join(f"({k}={v})" for k, v in BASELINES[m].items()), get_model(m, **BASELINES[m]))
        for m in args.baselines.split(",") if m]
    names = args.materials.split(",")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {neural.label}")

    first = _material(names[0], args.texels, workdir)
    cold, cold_s = _fit(neural, first)
    print(f"cold neural fit (jit compilation included): {cold_s:.2f} s; training "
          f"{cold.record['training']['samples_per_s']:,.0f} samples/s")
    for _, model in models:  # warm-up: every timed fit below runs compiled code
        _fit(model, first)

    rows = []
    for name in names:
        btf = _material(name, args.texels, workdir)
        rng = np.random.default_rng(0)
        mask = np.ones(btf.n_lights, bool)
        mask[rng.choice(btf.n_lights, size=int(round(0.2 * btf.n_lights)), replace=False)] = False
        held_views = np.arange(0, btf.n_views, 5)
        kept_views = np.setdiff1d(np.arange(btf.n_views), held_views)
        fit_views, scored_views = btf.subset(views=kept_views), btf.subset(views=held_views)
        for label, model in models:
            fit, wall = _fit(model, btf)
            y_all = score(btf, fit)["mean_abs_luminance_error"]
            held, _ = _fit(model, btf, mask)
            y_lights = score(btf, held, lights="heldout")["mean_abs_luminance_error"]
            vfit, _ = _fit(model, fit_views)
            y_views = score(scored_views, vfit)["mean_abs_luminance_error"]
            tr = fit.record.get("training", {})
            rows.append({"material": name, "model": label, "fit_s": wall,
                         "bytes_per_texel": model.memory_bytes(btf.height, btf.width, btf.n_views, btf.n_lights)
                         / (btf.height * btf.width),
                         "err_all": y_all, "err_heldout_lights": y_lights, "err_heldout_views": y_views,
                         "samples_per_s": tr.get("samples_per_s"), "final_train_mse": tr.get("final_train_mse"),
                         "frame_ms": _frame_ms(fit),
                         "gl_vs_cpu_max": _gl_vs_cpu(fit) if label == "neural" else float("nan")})
            print(f"  {name} {rows[-1]['model']}: {wall:.2f} s, |dY| {y_all:.5f}", flush=True)

    import pandas as pd

    df = pd.DataFrame(rows)
    for name, sub in df.groupby("material", sort=False):
        base = sub.set_index("model")["fit_s"]
        df.loc[sub.index, "fit_time_vs_ptm"] = sub["fit_s"] / base.get("ptm", np.nan)
        klobe = next((m for m in base.index if m.startswith("klobe")), None)
        df.loc[sub.index, "fit_time_vs_klobe"] = sub["fit_s"] / (base[klobe] if klobe else np.nan)
    print()
    print(df.to_markdown(index=False, floatfmt=".4g"))
    nn = df[df["model"] == "neural"]
    print(f"\nneural training throughput (warm, this machine): {nn['samples_per_s'].min():,.0f} to "
          f"{nn['samples_per_s'].max():,.0f} samples/s; final training MSE {nn['final_train_mse'].min():.3g} to "
          f"{nn['final_train_mse'].max():.3g}; load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    harness.run(main, "bench_neural")
