"""``btfbench fit`` as a user runs it against the model's own rate on the same fields (prints numbers; no assertions).

    python benchmarks/bench_cli_fit.py                      # corduroy 64^2 x 81 x 81, klobe k = 2
    python benchmarks/bench_cli_fit.py --texels 32 --runs 3

What is measured, all in this run on this machine:

* **start-up**: a child process that imports what ``btfbench fit`` imports (the CLI, the driver, the model, jax)
  and exits -- the part of a CLI run no fit rate can hide;
* **CLI**: ``python -m btfbench.cli fit DATA --model klobe --lobes 2 --select fixed`` (the paper's fixed k) in a
  child process, ``--runs`` times (the first run fills the persistent jax compile cache, later runs load from it,
  as a user's second fit does), with
  its default fit threads (one per core), then once more with ``--threads 1``;
  per run: process wall, the driver's ``fit_wall_s`` and ``compile_s`` from the fit record, and the rate
  ``fields / (wall - start-up)`` ("after start-up");
* **model**: the model's ``fit_chunk`` (what the driver calls) in this process on the same reflectance fields (all of
  them, read into RAM first, warm: compiled by a first call on the same shapes) -- the benchmark rate the CLI
  should match;
* **refill**: the same model passes with the LM lanes refilled by the host between rounds
  (``LMOptions.refill = "host"``) and on the device (klobe's default), alternated ``--refill-runs`` times each:
  the best pass of each and their ratio;
* **stages** (``--stage-lobes``, default ``2,3,4``; ``""``: skip): where a field's time goes.  ``fit_fields`` (the
  staged fit under ``fit_chunk``, select="fixed") on the first ``--stage-fields`` fields of the first chunk, one
  thread, warm, each k timed ``--stage-runs`` times in alternating order; per k the best pass, its share spent in
  the LM solves and outside them (starts, stage choices, pinned form, transfers), and per solve (stage 1's two
  candidates side by side: ``2B`` problems of 4 parameters; stage j: ``B`` problems of ``4j``) its time, mean and
  largest iterations, the share stopped by the iteration cap, and problem-iterations per second; the time per
  field of each k as a ratio to k = 2's.  The stages of one k are timed by wrapping the solve of
  ``btfbench.models.klobe_fit`` (the wrapper waits for each result, which the fit does anyway before the next
  stage).

The ratio CLI / model is the share of the model's rate that loading, validation, initialisation and writing
leave.  The machine may be shared: the load average is printed with the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
import harness  # noqa: E402  (machine, versions, peak RSS, --json)

IMPORTS = ("import btfbench.cli, btfbench.cli.fit, btfbench.fitting.driver, btfbench.models.klobe, "
           "btfbench.data.io.native, jax, jax.numpy")


def _child(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=64)
    ap.add_argument("--material", default="corduroy")
    ap.add_argument("--lobes", type=int, default=2)
    ap.add_argument("--runs", type=int, default=2, help="CLI runs (the first one compiles)")
    ap.add_argument("--refill-runs", type=int, default=2, help="model passes per LM refill schedule (0: skip)")
    ap.add_argument("--stage-lobes", default="2,3,4", help="lobe counts of the stage profile ('': skip)")
    ap.add_argument("--stage-fields", type=int, default=16384, help="fields of the stage profile")
    ap.add_argument("--stage-runs", type=int, default=2, help="timed passes per lobe count of the stage profile")
    ap.add_argument("--workdir", default="/tmp/btfbench-cli-fit")
    args = ap.parse_args()

    from btfbench.data.synthetic import generate_to

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    data = work / f"{args.material}-{args.texels}.btfn"
    if not data.exists():
        generate_to(data, args.material, texels=args.texels, seed=0, progress=False)
    out = work / "fit.btffit"
    print(f"load average at start: {os.getloadavg()[0]:.2f}")

    startup = min(_child([sys.executable, "-c", IMPORTS]) for _ in range(2))
    print(f"start-up (imports of btfbench fit, fastest of 2): {startup:.2f} s")

    cmd = [sys.executable, "-m", "btfbench.cli", "fit", str(data), "--model", "klobe", "--lobes", str(args.lobes),
           "--select", "fixed", "-o", str(out), "--force", "--quiet"]
    cli_rates = []
    for run in range(args.runs + 1):
        single = run == args.runs  # the last run: one fit thread, for the threads' gain in the same run
        wall = _child(cmd + (["--threads", "1"] if single else []))
        record = json.loads((out / "fit.json").read_text())["record"]
        v, _, h, w = record["data_shape"]
        fields = v * h * w
        rate = fields / max(wall - startup, 1e-9)
        if not single:
            cli_rates.append(rate)
        print(f"CLI run {run + 1} ({record.get('fit_threads', 1)} fit thread(s)): {wall:.2f} s wall, "
              f"driver {record['fit_wall_s']:.2f} s "
              f"(compile {record.get('compile_s', float('nan')):.2f} s), {fields} fields -> "
              f"{rate:,.0f} fields/s after start-up, {fields / record['fit_wall_s']:,.0f} fields/s in the driver "
              f"(load {os.getloadavg()[0]:.2f})")

    import numpy as np

    from btfbench.data.chunks import iter_chunks
    from btfbench.data.io.native import load_native
    from btfbench.fitting.driver import resolved_fit_options
    from btfbench.fitting.options import FitOptions
    from btfbench.models import get_model

    btf = load_native(data)
    model = get_model("klobe", lobes=args.lobes, select="fixed")
    options = resolved_fit_options(model, FitOptions())
    views = np.asarray(btf.views, dtype=np.float32)
    lights = np.asarray(btf.lights, dtype=np.float32)
    chunks = [c.lum for c in iter_chunks(btf, None, options.chunk_texels)]  # [V, L, N] each, the CLI's chunks
    fields = sum(c.shape[0] * c.shape[2] for c in chunks)
    model.fit_chunk(chunks[0], views, lights, options)  # warm-up: compile on these shapes
    t0 = time.perf_counter()
    for lum in chunks:
        model.fit_chunk(lum, views, lights, options)
    model_s = time.perf_counter() - t0
    model_rate = fields / model_s
    print(f"model (klobe fit_chunk, fields in RAM, warm): {model_s:.2f} s, {model_rate:,.0f} fields/s "
          f"(load {os.getloadavg()[0]:.2f})")
    best = max(cli_rates[1:] or cli_rates)
    print(f"CLI after start-up / model: {best / model_rate:.2f} (best warm-cache CLI run {best:,.0f} fields/s)")

    if args.refill_runs > 0:
        import dataclasses

        schedules = {name: dataclasses.replace(options, lm=dataclasses.replace(options.lm, refill=name))
                     for name in ("host", "device")}
        model.fit_chunk(chunks[0], views, lights, schedules["host"])  # warm-up of the host's rounds
        passes = {name: [] for name in schedules}
        for run in range(args.refill_runs):
            for name in (("host", "device") if run % 2 == 0 else ("device", "host")):
                t0 = time.perf_counter()
                for lum in chunks:
                    model.fit_chunk(lum, views, lights, schedules[name])
                passes[name].append(time.perf_counter() - t0)
        for name, times in passes.items():
            print(f"model, LM lanes refilled on the {name}: best of {len(times)} passes {min(times):.2f} s, "
                  f"{fields / min(times):,.0f} fields/s")
        print(f"refilled on the device / on the host: {min(passes['device']) / min(passes['host']):.2f} of the time "
              f"(load {os.getloadavg()[0]:.2f})")

    lobe_counts = [int(k) for k in args.stage_lobes.split(",") if k.strip()]
    if lobe_counts:
        _stage_profile(chunks[0], lights, options.lm, lobe_counts, args.stage_fields, args.stage_runs)


def _stage_profile(lum, lights, lm, lobe_counts, n_fields, runs) -> None:
    """The stage profile of the module docstring on the fields of ``lum [V, L, N]`` (the first ``n_fields``)."""
    import jax
    import numpy as np

    from btfbench.models import klobe_fit

    fields = np.ascontiguousarray(np.moveaxis(lum, 1, -1).reshape(-1, lum.shape[1])[:n_fields], np.float32)
    solves: list[tuple] = []
    plain = klobe_fit._solve

    def timed(theta0, *rest):
        t0 = time.perf_counter()
        result = plain(theta0, *rest)
        jax.block_until_ready(result.params)
        iters = np.asarray(result.iterations)
        solves.append((theta0.shape[1], theta0.shape[0], time.perf_counter() - t0, iters.mean(), iters.max(),
                       float(np.mean(iters >= lm.max_iter))))
        return result

    klobe_fit._solve = timed
    try:
        for k in lobe_counts:  # warm-up: compile every stage's shapes
            klobe_fit.fit_fields(fields, lights, k, lm)
        best: dict[int, tuple] = {}
        for run in range(runs):
            for k in (lobe_counts if run % 2 == 0 else lobe_counts[::-1]):
                solves.clear()
                t0 = time.perf_counter()
                _, stats = klobe_fit.fit_fields(fields, lights, k, lm)
                wall = time.perf_counter() - t0
                if k not in best or wall < best[k][0]:
                    best[k] = (wall, list(solves), float(np.mean(stats["loss"])))
    finally:
        klobe_fit._solve = plain
    n = len(fields)
    print(f"stages: fit_fields, {n} fields x {fields.shape[1]} lights, select=fixed, 1 thread, best of {runs} "
          f"(load {os.getloadavg()[0]:.2f})")
    for k in lobe_counts:
        wall, parts, loss = best[k]
        in_solves = sum(part[2] for part in parts)
        ratio = f", {wall / best[2][0]:.2f}x k=2's time per field" if 2 in best else ""
        print(f"  k={k}: {wall:.3f} s, {n / wall:,.0f} fields/s{ratio}; LM solves {in_solves / wall:.0%}, "
              f"outside them {1 - in_solves / wall:.0%}; mean loss {loss:.5e}")
        for n_params, problems, seconds, mean_it, max_it, capped in parts:
            print(f"    {n_params:2d} params x {problems:5d} problems: {seconds:.3f} s ({seconds / wall:.0%}), "
                  f"iterations mean {mean_it:.1f} max {max_it}, capped {capped:.1%}, "
                  f"{problems * mean_it / seconds:,.0f} problem-iterations/s")


if __name__ == "__main__":
    harness.run(main, "bench_cli_fit")
