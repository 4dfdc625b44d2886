"""``btfbench score DATA FIT [--json] [--lights all|heldout|fitted]``.

FIT is a fit folder (:func:`btfbench.models.load_fit`) or a ``.ptm`` file
(:func:`btfbench.data.io.ptm.load_ptm`).  ``--json`` prints one JSON object
(:func:`btfbench.fitting.evaluation.score`, non-finite floats as null); otherwise one ``key  value`` line each.
Besides the mean |dY| it holds the tail errors over the same samples: ``p99_abs_luminance_error``,
``max_abs_luminance_error`` and ``frac_abs_luminance_error_over_0.1``.
``--lights heldout`` scores the lights a fit made with ``btfbench fit --holdout`` (:mod:`btfbench.cli.fit`)
held out.  ``--precision f16|u8`` scores what the shader sees at that texture storage
(:func:`btfbench.gpu.storage.stored_fit`: half floats, or 8-bit codes with a scale and offset per channel); the
output's ``precision`` says which was scored.  Bad input raises exactly one error that :func:`btfbench.cli.main` prints
(BTFFormatError / ValueError / FileExistsError / FileNotFoundError).  A native store's content hash is checked
first (:func:`btfbench.cli.checks.open_data`; ``--no-verify`` skips it), so changed data is an error, not a
silently different score.
"""

from __future__ import annotations

import json
from pathlib import Path

from btfbench.cli.checks import add_allow_subset, open_data
from btfbench.models.spec import PRECISIONS

# btfbench.data, btfbench.fitting, btfbench.gpu and btfbench.models (numpy, jax) are imported inside the functions
# that need them: `btfbench score --help` imports no numpy.

HELP = "score a fit against data"
USES_JAX = True

__all__ = ["HELP", "USES_JAX", "add_arguments", "run", "load_fit"]


def add_arguments(p) -> None:
    p.add_argument("data")
    p.add_argument("fit")
    p.add_argument("--json", action="store_true")
    p.add_argument("--lights", default="all", choices=["all", "heldout", "fitted"],
                   help="which lights to score (a fit made with --holdout records its held-out lights)")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native store (trust the hash its sidecar records)")
    p.add_argument("--precision", default="f32", choices=list(PRECISIONS),
                   help="score the parameters as the shader stores them: f32 (as fitted), f16 or u8 (8-bit with a "
                        "scale and offset per channel, where the model supports it)")
    add_allow_subset(p)


def load_fit(path):
    """A fit folder, or a ``.ptm`` file through :func:`btfbench.data.io.ptm.load_ptm`."""
    from btfbench.models import load_fit as load_checked

    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".ptm":
        from btfbench.data.io.ptm import load_ptm

        return load_ptm(p)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such fit")
    return load_checked(p)


def run(args) -> int:
    from btfbench.data.files import json_safe
    from btfbench.fitting.evaluation import score

    fit = load_fit(args.fit)
    if args.precision != "f32":
        from btfbench.gpu.storage import check_precision, stored_fit
        from btfbench.models import model_of

        check_precision(model_of(fit), args.precision)   # before the data is read
    btf = open_data(args.data, verify=not args.no_verify, allow_subset=args.allow_subset)
    if args.precision != "f32":
        fit = stored_fit(fit, args.precision)
    result = json_safe(dict(score(btf, fit, lights=args.lights), precision=args.precision))
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    width = max(len(k) for k in result)
    for key, value in result.items():
        if isinstance(value, float):
            value = f"{value:.6g}"
        elif isinstance(value, dict):
            value = ", ".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in value.items())
        print(f"{key:<{width}}  {value}")
    return 0
