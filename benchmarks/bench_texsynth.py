"""Benchmark of BTF texture synthesis (btfbench.data.texsynth; Tong et al. 2002 as in Meseth et al. 2003 sec. 6).

Prints (measured, nothing asserted):

1. texture memory with and without synthesis for every registered model (256^2 surface, 81 x 81, 64^2 sample,
   float32; index 2 x int16 per texel) next to the paper's numbers (400 MB -> 24 MB + < 1 MB);
2. the time to synthesise a 256^2 index from a 64^2 sample (analysis and synthesis separately), on random
   data at the full UBO2003 size (81 views x 81 lights x RGB per texel);
3. per synthetic material (corduroy, knitted_wool, proposte; skipped when btfbench.data.synthetic is absent): seam,
   histogram and orientation measures.  The material is rendered at ``--texels`` (default 128) so that the 64^2
   sample is a crop of a larger tile, not the periodic tile itself (whose toroidal wrap would hide every seam),
   with a subset of the views (``--views``) to keep rendering short.

    python benchmarks/bench_texsynth.py [--texels 128] [--views 9] [--size 256] [--figures DIR] [--cache DIR]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from btfbench.data import texsynth as ts  # noqa: E402
from btfbench.data.container import BTF  # noqa: E402
from btfbench.data.directions import Sampling, ubo2003  # noqa: E402
from btfbench.experiments.texsynth_figure import figure6  # noqa: E402
import harness  # noqa: E402  (machine, versions, peak RSS, --json)

PAPER = {"full_MB": 400.0, "sample_MB": 24.0, "index_MB_below": 1.0, "total_MB": 25.0}
MB = 1e6


def memory_table() -> None:
    from btfbench.models import MODELS, get_model

    import btfbench.models  # noqa: F401  (fills the registry)

    print("== memory: 256^2 surface, 81 views x 81 lights, float32, 64^2 sample + 256^2 index (2 x int16) ==")
    print(f"paper (klobe, sec. 6): {PAPER['full_MB']:.0f} MB without synthesis; {PAPER['sample_MB']:.0f} MB "
          f"sample + < {PAPER['index_MB_below']:.0f} MB index = about {PAPER['total_MB']:.0f} MB with it")
    options = {"klobe": [{"lobes": 2}, {"lobes": 3}], "lafortune": [{"lobes": 2}], "pca": [{"components": 8}]}
    print(f"{'model':<40}{'floats/texel':>13}{'full MB':>10}{'sample MB':>11}{'index MB':>10}{'synth MB':>10}"
          f"{'x less':>8}")
    for mid in sorted(MODELS):
        for opt in options.get(mid, [{}]):
            model = get_model(mid, **opt)
            r = ts.memory_report(model, 256, 256, 81, 81, 64, "float32")
            print(f"{r['model']:<40}{model.param_count(81):>13}{r['full_bytes'] / MB:>10.2f}"
                  f"{r['sample_bytes'] / MB:>11.2f}{r['index_bytes'] / MB:>10.3f}{r['synthesis_bytes'] / MB:>10.2f}"
                  f"{r['reduction']:>8.2f}")


def timing(size: int, sample: int, seed: int) -> None:
    s = ubo2003()
    rng = np.random.default_rng(seed)
    data = rng.random((len(s), len(s), sample, sample, 3), dtype=np.float32)
    btf = BTF(data=data, view_sampling=s, light_sampling=s, name="random-ubo2003")
    t0 = time.perf_counter()
    t = ts.synthesize(btf, sample=sample, size=size, seed=seed)
    wall = time.perf_counter() - t0
    tm = t.meta["time_s"]
    print(f"== timing: {size}^2 index from a {sample}^2 sample, 81 x 81 x RGB = {81 * 81 * 3} values per texel ==")
    print(f"analysis (streamed PCA to 16 dims, k-means 128 textons) {tm['analysis']:.2f} s, "
          f"synthesis {tm['synthesis']:.2f} s, total {wall:.2f} s (content hash included)")


def materials(texels: int, n_views: int, sample: int, size: int, seed: int, figures: Path | None,
              cache: Path | None) -> None:
    from btfbench.data.io import load_native, save_native
    from btfbench.data.synthetic import generate

    full = ubo2003()
    view_ids = np.unique(np.linspace(0, len(full) - 1, n_views).round().astype(int))
    views = Sampling(name=f"ubo2003[{len(view_ids)} views]", theta=full.theta[view_ids], phi=full.phi[view_ids])
    print(f"== quality: synthetic materials at {texels}^2, {len(view_ids)} views x 81 lights, {sample}^2 sample "
          f"at (0, 0) -> {size}^2 ==")
    cols = ["seam_fraction", "step_ratio", "continuation_error", "chi2", "emd_rel",
            "coherence_sample", "coherence_synth", "angle_change_deg",
            "local_coherence_sample", "local_coherence_synth"]
    for material in ("corduroy", "knitted_wool", "proposte"):
        t0 = time.perf_counter()
        cached = None if cache is None else cache / f"{material}_{texels}_{len(view_ids)}v_s{seed}"
        if cached is not None and cached.exists():
            btf = load_native(cached)
        else:
            btf = generate(material, texels=texels, sampling=full, view_sampling=views, seed=seed)
            if cached is not None:
                save_native(btf, cached)
        gen = time.perf_counter() - t0
        samples = (sample, 96) if material == "knitted_wool" and sample != 96 and texels >= 96 else (sample,)
        for smp in samples:
            t = ts.synthesize(btf, sample=smp, size=size, seed=seed)
            q = ts.quality_report(btf, t)
            tm = t.meta["time_s"]
            print(f"{material} sample {smp}^2 (render/load {gen:.1f} s, analysis {tm['analysis']:.2f} s, "
                  f"synthesis {tm['synthesis']:.2f} s, {t.meta['n_textons']} textons, "
                  f"{100 * t.meta['explained_variance']:.1f}% variance), pairs (view, light) {q['pairs_used']}")
            print("   " + "  ".join(f"{c}={q[c]:.3f}" for c in cols))
            print("   orientation per pair (angle sample -> synth, coherence sample -> synth): " + "; ".join(
                f"{o['pair']}: {o['angle_deg_sample']:.1f} -> {o['angle_deg_synth']:.1f} deg, "
                f"{o['coherence_sample']:.2f} -> {o['coherence_synth']:.2f}" for o in q["orientation"]))
            # The same measures for a plain periodic repetition of the sample, the no-synthesis baseline.
            tiled = ts.TextureIndex(index=np.stack(np.mgrid[0:size, 0:size], axis=-1) % smp,
                                    sample_origin=(0, 0), sample_size=smp)
            qt = ts.quality_report(btf, tiled)
            print("   tiling: " + "  ".join(f"{c}={qt[c]:.3f}" for c in cols))
            if figures is not None:
                figures.mkdir(parents=True, exist_ok=True)
                path = figure6(btf, t, [tuple(p) for p in q["pairs_used"][:3]],
                               figures / f"fig6_{material}_{smp}.png", title=f"{material}, {smp}^2 sample")
                print(f"   figure: {path}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--texels", type=int, default=128)
    p.add_argument("--views", type=int, default=9)
    p.add_argument("--sample", type=int, default=64)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--figures", type=Path, default=None)
    p.add_argument("--cache", type=Path, default=None, help="folder to keep/reuse the rendered materials")
    p.add_argument("--skip-timing", action="store_true")
    args = p.parse_args()
    memory_table()
    if not args.skip_timing:
        timing(args.size, args.sample, args.seed)
    if importlib.util.find_spec("btfbench.data.synthetic") is None:
        print("btfbench.data.synthetic not available: material quality skipped")
    else:
        materials(args.texels, args.views, args.sample, args.size, args.seed, args.figures, args.cache)
    return 0


if __name__ == "__main__":
    harness.run(main, "bench_texsynth")
