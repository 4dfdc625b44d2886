"""``btfbench synthesize DATA --sample S --size N [--seed] [--origin Y,X] [--dims M] [--textons R] [--wrap]
-o INDEX [--force]``: BTF texture synthesis (Tong et al. 2002, :func:`btfbench.data.texsynth.synthesize`).

Writes an index file (:func:`btfbench.data.texsynth.save_index`, the format is described in
:mod:`btfbench.data.texsynth`) that ``btfbench render --index`` (:mod:`btfbench.cli.render`) reads; refuses to
overwrite without ``--force``.
"""

from __future__ import annotations

import argparse

from btfbench.cli.checks import check_output, int_range, open_data

# btfbench.data.texsynth (numpy) is imported inside run(): `btfbench synthesize --help` imports no numpy.

HELP = "BTF texture synthesis (Tong et al. 2002): write an index texture"


def add_arguments(p) -> None:
    p.add_argument("data")
    p.add_argument("--sample", type=int_range(2, 4096), default=64, help="side of the sample crop in texels")
    p.add_argument("--size", type=int_range(1, 16384), default=256, help="side of the synthesised index texture")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    p.add_argument("--origin", default=None, type=_origin, help="Y,X of the sample crop in DATA (default 0,0)")
    p.add_argument("--dims", type=int_range(1, 4096), default=16, help="PCA dimensions m of the appearance vectors")
    p.add_argument("--textons", type=int_range(1, 1 << 16), default=128, help="k-means textons r")
    p.add_argument("--wrap", action="store_true", help="the sample is a tileable tile (toroidal neighbourhoods)")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--force", action="store_true")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native store (trust the hash its sidecar records)")


def _origin(text: str) -> str:
    """argparse ``type=``: ``Y,X``, two integers >= 0."""
    parts = text.split(",")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"{text!r} is not Y,X (two integers >= 0)")
    return text


def run(args) -> int:
    from btfbench.data.texsynth import save_index, synthesize

    out = check_output(args.output, inputs=[args.data], force=args.force, replaces="npz")
    btf = open_data(args.data, verify=not args.no_verify)
    origin = getattr(args, "origin", None)
    origin = (0, 0) if origin is None else tuple(int(c) for c in str(origin).split(","))
    tindex = synthesize(btf, sample=args.sample, size=args.size, seed=args.seed, origin=origin,
                        dims=getattr(args, "dims", None) or 16, textons=getattr(args, "textons", None) or 128,
                        wrap=bool(getattr(args, "wrap", False)))
    save_index(tindex, out, overwrite=args.force)
    times = tindex.meta["time_s"]
    print(f"wrote {out}: {tindex.height}x{tindex.width} index into a {tindex.sample_size}^2 sample at "
          f"{tindex.sample_origin} of {btf.name}; {tindex.meta['n_textons']} textons, "
          f"{100 * tindex.meta['explained_variance']:.1f}% variance in {tindex.meta['params']['dims']} dims; "
          f"analysis {times['analysis']:.2f} s, synthesis {times['synthesis']:.2f} s")
    return 0
