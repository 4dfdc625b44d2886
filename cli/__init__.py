"""``btfbench`` command line.

Each subcommand's handler lives beside the code it drives and is imported only when that subcommand runs
(``module:function`` below), so ``btfbench info`` does not pay for jax or OpenGL start-up.
"""

from __future__ import annotations

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")

import argparse
import importlib
import json
import sys
from pathlib import Path

from btfbench.data.errors import BTFFormatError

HANDLERS = {
    "info": "btfbench.cli:cmd_info",
    "generate": "btfbench.cli:cmd_generate",
    "fit": "btfbench.cli.fit_score:cmd_fit",
    "score": "btfbench.cli.fit_score:cmd_score",
    "render": "btfbench.cli.render:cmd_render",
    "synthesize": "btfbench.data.texsynth:cmd_synthesize",
    "run": "btfbench.experiments.runner:cmd_run",
}


def _dir_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def cmd_info(args) -> int:
    from btfbench.data.io import detect_layout, open_btf

    path = Path(args.path)
    layout = detect_layout(path)
    if layout == "ptm":
        from btfbench.data.io.ptm import load_ptm

        fit = load_ptm(path)
        info = {"layout": "ptm", "model": fit.model_id, "views": len(fit.view_sampling), "lights": None,
                "height": fit.height, "width": fit.width, "channels": 3,
                "ptm_format": fit.record.get("ptm_format")}
    else:
        btf = open_btf(path)
        info = dict(btf.describe(), layout=layout)
        info["content_hash"] = btf.content_hash
    info["size_on_disk_bytes"] = _dir_size(path)
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        width = max(len(k) for k in info)
        for k, v in info.items():
            print(f"{k:<{width}}  {v}")
    return 0


def cmd_generate(args) -> int:
    from btfbench.data.io import save_native
    from btfbench.data.synthetic import generate

    out = Path(args.output)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: already exists (use --force to replace it)")
    if args.layout == "native" and args.texels > 128:
        # Too large to hold in memory (5 GB at 256^2): stream view by view into the native writer.
        from btfbench.data.synthetic import generate_to

        generate_to(out, args.material, texels=args.texels, sampling=args.sampling, seed=args.seed,
                    progress=not args.quiet, dtype=args.dtype, overwrite=args.force)
        print(f"wrote {out} (native, streamed): {args.material} {args.texels}x{args.texels} texels, "
              f"sampling {args.sampling}")
        return 0
    btf = generate(args.material, texels=args.texels, sampling=args.sampling, seed=args.seed,
                   progress=not args.quiet)
    if args.layout == "native":
        save_native(btf, out, dtype=args.dtype, overwrite=args.force)
    else:
        from btfbench.data.io.ubo2003 import write_ubo2003

        write_ubo2003(btf, out, overwrite=args.force)
    d = btf.describe()
    print(f"wrote {out} ({args.layout}): {d['name']} {d['views']} views x {d['lights']} lights x "
          f"{d['height']}x{d['width']} texels, sampling {d['view_sampling']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="btfbench", description="Fit, score and render BTF reflectance models.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="describe a BTF data source (native, UBO2003, UTIA, RTI folder, .ptm)")
    s.add_argument("path")
    s.add_argument("--json", action="store_true", help="print a JSON object")

    s = sub.add_parser("generate", help="render a synthetic BTF material")
    s.add_argument("material", help="corduroy, knitted_wool, proposte, flat, klobe, lafortune")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--texels", type=int, default=64, help="texels per side (8..256)")
    s.add_argument("--sampling", default="ubo2003", choices=["ubo2003", "ubo2014"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--layout", default="native", choices=["native", "ubo2003"])
    s.add_argument("--dtype", default="float32", choices=["float32", "float16"], help="native on-disk dtype")
    s.add_argument("--force", action="store_true", help="replace an existing output")
    s.add_argument("--quiet", action="store_true")

    s = sub.add_parser("fit", help="fit a model to a data source")
    s.add_argument("data")
    s.add_argument("--model", required=True)
    s.add_argument("--lobes", type=int, default=None, help="lobes k (klobe, lafortune)")
    s.add_argument("--components", type=int, default=None, help="components c (pca)")
    s.add_argument("--holdout", type=float, default=0.0, help="fraction of lights held out from the fit")
    s.add_argument("--seed", type=int, default=0, help="seed of the held-out light choice")
    s.add_argument("--max-iter", type=int, default=None)
    s.add_argument("--tol", type=float, default=None,
                   help="LM convergence tolerance (default: the model's, klobe 1e-4, others 1e-6)")
    s.add_argument("--solver", default=None, help="LM backend: auto (default: batched for klobe, jaxopt otherwise), jaxopt, batched or optimistix")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--force", action="store_true")
    s.add_argument("--quiet", action="store_true")

    s = sub.add_parser("score", help="score a fit against data")
    s.add_argument("data")
    s.add_argument("fit")
    s.add_argument("--json", action="store_true")
    s.add_argument("--lights", default="all", choices=["all", "heldout", "fitted"],
                   help="which lights to score (a fit made with --holdout records its held-out lights)")

    s = sub.add_parser("render", help="render a fit (or a data source, as the raw model) on a scene")
    s.add_argument("fit")
    s.add_argument("--scene", default="plane", choices=["plane", "sphere", "torus"])
    s.add_argument("--view", default="0,0", help="THETA,PHI in degrees")
    s.add_argument("--light", default="0,0", help="THETA,PHI in degrees (repeatable with ';')")
    s.add_argument("--point-light", action="store_true", help="treat --light as a point light position")
    s.add_argument("--size", type=int, default=512)
    s.add_argument("--tiling", type=float, default=1.0)
    s.add_argument("--dtype", default="f32", choices=["f32", "f16"])
    s.add_argument("--device", default="gl", choices=["gl", "cpu"])
    s.add_argument("--index", default=None, help="index texture from `btfbench synthesize`")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--raw", default=None, help="also save the linear float image as .npy")
    s.add_argument("--force", action="store_true")

    s = sub.add_parser("synthesize", help="BTF texture synthesis (Tong et al. 2002): write an index texture")
    s.add_argument("data")
    s.add_argument("--sample", type=int, default=64, help="side of the sample crop in texels")
    s.add_argument("--size", type=int, default=256, help="side of the synthesised index texture")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--origin", default=None, help="Y,X of the sample crop in DATA (default 0,0)")
    s.add_argument("--dims", type=int, default=16, help="PCA dimensions m of the appearance vectors")
    s.add_argument("--textons", type=int, default=128, help="k-means textons r")
    s.add_argument("--wrap", action="store_true", help="the sample is a tileable tile (toroidal neighbourhoods)")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--force", action="store_true")

    s = sub.add_parser("run", help="run an experiment config (TOML) and write tables, figures and a report")
    s.add_argument("config", help="path or name of a config in experiments/ (table1, quick)")
    s.add_argument("--out", default=None)
    s.add_argument("--force", action="store_true", help="refit even when a cached fit exists")
    s.add_argument("--quick", action="store_true", help="small materials, finishes in minutes")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command in ("fit", "score", "run", "render"):
        from btfbench.cli.jaxcache import enable_compilation_cache

        enable_compilation_cache()
    module_name, func_name = HANDLERS[args.command].split(":")
    handler = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(handler(args) or 0)
    except (BTFFormatError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"btfbench {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
