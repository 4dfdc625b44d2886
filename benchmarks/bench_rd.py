"""The rate-distortion study (``[rate_distortion]`` of a config) on three materials: its wall time and its tables.

    python benchmarks/bench_rd.py                                   # table1's study, 3 materials at 32^2
    python benchmarks/bench_rd.py --texels 16 --materials corduroy   # a reduced setting

The config's materials (``--materials``, clean synthetic ones at ``--texels`` texels) are generated into
``--out`` (kept: a rerun loads them and reuses the fit and score caches unless ``--fresh``), then
:func:`btfbench.experiments.rd_study.rate_distortion` runs with the config's ``[rate_distortion]`` and ``[fit]``
settings (``--frames`` / ``--size`` override the image-space frames).  Prints the study's wall time against the
target, the seconds per step kind (fits run two at a time, so their sum exceeds the wall time), the operating
points per material, the hull at held-out PSNR, the BD-rate table and the budget picks.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import harness  # noqa: E402  (machine, versions, peak RSS, --json)

#: The study on three materials at 32 x 32 texels should take at most this long on 2 cores.
TARGET_S = 20 * 60.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="table1")
    p.add_argument("--materials", default="corduroy,knitted_wool,proposte")
    p.add_argument("--texels", type=int, default=32)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--size", type=int, default=None)
    p.add_argument("--families", default=None, help="comma-separated model ids (default: the config's)")
    p.add_argument("--out", default="/tmp/btfbench-bench-rd", help="folder of the materials, caches and tables")
    p.add_argument("--fresh", action="store_true", help="recompute every fit and score")
    a = p.parse_args(argv)

    from btfbench.experiments.config import load_config
    from btfbench.experiments.context import RunContext
    from btfbench.experiments.materials import load_material
    from btfbench.experiments.rd_study import rate_distortion
    from btfbench.experiments.store import Store

    cfg = load_config(a.config)
    names = a.materials.split(",")
    known = {m.name: m for m in cfg.materials}
    missing = [n for n in names if n not in known]
    if missing:
        raise SystemExit(f"bench_rd: {a.config} has no material {missing} (its materials: {', '.join(known)})")
    cfg.materials = [dataclasses.replace(known[n], texels=a.texels) for n in names]
    cfg.rate_distortion = {**cfg.rate_distortion, "enabled": True,
                           **({"frames": a.frames} if a.frames else {}), **({"size": a.size} if a.size else {}),
                           **({"families": a.families.split(",")} if a.families else {})}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = RunContext(config=cfg, store=Store(out, force=a.fresh), out=out, quick=False)
    for m in cfg.materials:
        ctx.materials[m.name] = load_material(ctx, m)
    settings = {k: v for k, v in cfg.rate_distortion.items() if k != "knobs"}
    print(f"{a.config} [rate_distortion] {settings}, knobs {cfg.rate_distortion.get('knobs', {})}; "
          f"materials {', '.join(names)} at {a.texels}x{a.texels}", flush=True)

    t0 = time.perf_counter()
    r = rate_distortion(ctx)
    wall = time.perf_counter() - t0
    per_kind = collections.defaultdict(lambda: [0, 0.0, 0])
    for rec in ctx.store.records:
        if rec["kind"] == "material":
            continue
        k = per_kind[rec["kind"]]
        k[0] += 1
        k[1] += float(rec.get("seconds") or 0.0)
        k[2] += bool(rec.get("cached"))
    print(f"\nrate-distortion study: {wall:.1f} s wall ({len(r.table)} rows: operating points x precisions)")
    print(f"  target: three materials at 32x32 under {TARGET_S / 60:.0f} min: "
          + ("met" if wall < TARGET_S else "NOT met") + (" (this setting differs)" if a.texels != 32
                                                          or len(names) != 3 else ""))
    rows = [[kind, n, round(sec, 1), cached] for kind, (n, sec, cached) in sorted(per_kind.items())]
    for kind, n, sec, cached in rows:
        print(f"  {kind:<24} {n:4d} steps {sec:8.1f} s  ({cached} cached)")
    harness.table("steps", ["kind", "steps", "seconds (sum)", "cached"], rows)
    harness.table("study", ["materials", "texels", "rows", "wall seconds"], [[len(names), a.texels, len(r.table),
                                                                              round(wall, 1)]])
    cols = ["model", "precision", "bytes_per_texel", "bytes_per_texel_1024", "flip_mean", "image_psnr_db",
            "heldout_psnr_db"]
    for mname, sub in r.table.groupby("material", sort=False):
        hull = sub[sub["hull_heldout_psnr_db"]].sort_values("bytes_per_texel")
        print(f"\n{mname}: {len(sub)} rows; the held-out-PSNR hull:")
        print(hull[cols].to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    if r.bd_rate is not None and len(r.bd_rate):
        print("\nBD-rate against PTM (percent bytes at equal PSNR):")
        print(r.bd_rate.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    print("\nThe cheapest model from the hull per budget:")
    print(r.budget.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    return 0


if __name__ == "__main__":
    harness.run(main, "bench_rd")
