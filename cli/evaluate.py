"""``btfbench evaluate DATA FIT [FIT ...] [--frames N] [--size S] [--json] [--out DIR]``: image-space evaluation.

Renders every FIT on the frames of the protocol ``btfbench-eval/1`` (:mod:`btfbench.experiments.imageeval`;
docs/reference/evaluation.md) for the data source DATA and scores each frame against its truth: LDR-FLIP,
HDR-FLIP (HDR data), SSIM, PSNR, mean |dY| and Delta E 2000 over the covered pixels.  Prints one row per model
(mean over the frames, and the worst frame's FLIP); ``--json`` prints the summary and the protocol's facts as
one JSON object instead.

Each FIT is what ``btfbench render`` takes: a fit folder, a ``.ptm`` file, or a data source, which evaluates as
the ``raw`` model (the data themselves, interpolated between measured views; of the training views and lights
where DATA is measured, so that the held-out frames stay unseen).  A fit of another BTF is refused before any
rendering.  On measured data every fit must be made on the protocol's training split
(``btfbench fit DATA --model ID --holdout eval``); a fit that saw a held-out view or light is refused, one line
naming it.

``--out DIR`` writes, atomically, the per-frame metrics (CSV and JSON), the summary, one result file per model
(``results/*.json``, the input of ``btfbench leaderboard``), the frames' scene and directions (``frames.json``)
and per frame the truth and every model's render as float32 linear ``.npy`` and tone-mapped sRGB ``.png``, and
each model's FLIP map (:mod:`btfbench.experiments.imageeval.results` lists the files).
"""

from __future__ import annotations

import json
from pathlib import Path

from btfbench.cli.checks import check_output, int_range, open_data

# btfbench.data, btfbench.experiments.imageeval and btfbench.models (numpy, PIL, scipy) are imported inside the
# functions that need them: `btfbench evaluate --help` imports no numpy.

HELP = "render fits at unmeasured directions and score them against the truth (FLIP, SSIM, PSNR, |dY|, Delta E)"
USES_JAX = True

__all__ = ["HELP", "USES_JAX", "add_arguments", "run", "MAX_SIZE", "MAX_FRAMES"]

#: Largest frame side ``--size`` accepts.
MAX_SIZE = 4096
#: Most frames ``--frames`` accepts.
MAX_FRAMES = 1000


def add_arguments(p) -> None:
    p.add_argument("data", help="the data source the fits were made of")
    p.add_argument("fit", nargs="+", help="fit folder, .ptm file or data source (evaluated as the raw model)")
    p.add_argument("--frames", type=int_range(1, MAX_FRAMES), default=12, help="frames per material (default 12)")
    p.add_argument("--size", type=int_range(1, MAX_SIZE), default=256,
                   help=f"frame side in pixels (default 256; 1..{MAX_SIZE})")
    p.add_argument("--device", default="auto", choices=["auto", "gl", "cpu"],
                   help="renderer: the OpenGL shader, the CPU reference, or GL where a context exists (default)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--out", default=None, metavar="DIR", help="write metrics, result files, frames and FLIP maps")
    p.add_argument("--force", action="store_true", help="replace an existing --out folder of btfbench evaluate")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native store (trust the hash its sidecar records)")


def _load(path, btf, data_path):
    """A fit from ``path``; a data source becomes the raw model (of the training split where ``btf`` is measured)."""
    from btfbench.data.fit import Fit

    if Fit.is_fit(path):
        from btfbench.models import load_fit

        return load_fit(path)
    from btfbench.data.io import detect_layout

    if detect_layout(path) == "ptm":
        from btfbench.data.io.ptm import load_ptm

        return load_ptm(path)
    from btfbench.experiments.imageeval import fit_for_protocol
    from btfbench.models import get_model

    source = btf if Path(path).resolve() == Path(data_path).resolve() else open_data(path)
    if source is not btf and source.content_hash != btf.content_hash:
        raise ValueError(f"{path}: another data source than {data_path} (its content hash differs); "
                         f"a data source given as a FIT must be DATA itself")
    return fit_for_protocol(btf, get_model("raw"))


def _print_table(result) -> None:
    s = result.summary
    info = result.info
    print(f"{info['protocol']}: {info['data']['name']} ({info['data']['truth']} truth), {info['frames']} frames of "
          f"{info['size']}x{info['size']}, {info['device']}, exposure {info['exposure']:.4g}")
    header = ("model", "FLIP", "worst", "frame", "SSIM", "PSNR dB", "|dY|", "dE2000", "bytes/texel")
    width = max([len(header[0])] + [len(str(m)) for m in s.model])
    print(f"{header[0]:<{width}}  " + "  ".join(f"{h:>11}" for h in header[1:]))
    for r in s.itertuples():
        cells = (f"{r.flip_mean:.4f}", f"{r.flip_worst:.4f}", f"{r.worst_frame}", f"{r.ssim_mean:.4f}",
                 f"{r.psnr_mean:.2f}", f"{r.abs_dy_mean:.4f}", f"{r.delta_e2000_mean:.3f}", f"{r.bytes_per_texel:.1f}")
        print(f"{r.model:<{width}}  " + "  ".join(f"{c:>11}" for c in cells))


def run(args) -> int:
    from btfbench.data.files import json_safe
    from btfbench.experiments.imageeval import check_fit, evaluate

    for path in [args.data] + list(args.fit):
        if not Path(path).exists():
            raise FileNotFoundError(f"{path}: does not exist")
    out = None
    if args.out:
        from btfbench.experiments.imageeval.results import OUTPUT_KIND

        out = check_output(args.out, inputs=[args.data] + list(args.fit), force=args.force, flag="--out",
                           replaces=OUTPUT_KIND)
    btf = open_data(args.data, verify=not args.no_verify)
    fits = [_load(p, btf, args.data) for p in args.fit]
    for path, fit in zip(args.fit, fits):
        check_fit(btf, fit, str(path))
    result = evaluate(btf, fits, frames=args.frames, size=args.size, device=args.device, names=list(args.fit))
    if out is not None:
        result.save(out, overwrite=args.force)
    if args.json:
        print(json.dumps(json_safe({"info": result.info, "models": result.models,
                                    "summary": result.summary.to_dict(orient="records")}), indent=1))
    else:
        _print_table(result)
        if out is not None:
            print(f"wrote {out} (metrics, results/, frames/ with truth, renders and FLIP maps)")
    return 0
