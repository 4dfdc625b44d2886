"""``btfbench fit DATA --model ID [--lobes K] [--components C] [--holdout F --seed S] -o FIT``.

Fits any data source :func:`btfbench.data.io.open_btf` reads and writes a fit folder
(:meth:`btfbench.data.fit.Fit.save`); refuses to overwrite without ``--force`` (checked before fitting).
``--holdout F`` fits on a random ``1 - F`` of the lights (seeded by ``--seed``; the held-out indices are
recorded in the fit) so that ``btfbench score --lights heldout`` (:mod:`btfbench.cli.score`) measures
interpolation to unseen lights (the ``-E`` idea of the ``relight`` RTI tools).  Bad input raises exactly one
error that :func:`btfbench.cli.main` prints (BTFFormatError / ValueError / FileExistsError / FileNotFoundError).
"""

from __future__ import annotations

HELP = "fit a model to a data source"
USES_JAX = True

__all__ = ["HELP", "USES_JAX", "add_arguments", "run", "holdout_mask", "model_from_args"]


def add_arguments(p) -> None:
    p.add_argument("data")
    p.add_argument("--model", required=True)
    p.add_argument("--lobes", type=int, default=None, help="lobes k (klobe, lafortune)")
    p.add_argument("--components", type=int, default=None, help="components c (pca)")
    p.add_argument("--model-option", action="append", default=[], metavar="KEY=VALUE",
                   help="any other option of the model's class, e.g. --model-option order=2 (repeatable; VALUE is "
                        "read as JSON when it parses, else as a string)")
    p.add_argument("--holdout", type=float, default=0.0, help="fraction of lights held out from the fit")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out light choice")
    p.add_argument("--max-iter", type=int, default=None)
    p.add_argument("--tol", type=float, default=None,
                   help="LM convergence tolerance (default: the model's, klobe 1e-4, others 1e-6)")
    p.add_argument("--solver", default=None, help="LM backend: auto (default: batched for klobe, jaxopt otherwise), jaxopt, batched or optimistix")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")


def holdout_mask(n_lights: int, fraction: float, seed: int) -> tuple[bool, ...] | None:
    """Light mask keeping a random ``1 - fraction`` of ``n_lights`` (None for ``fraction == 0``)."""
    import numpy as np

    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"--holdout must lie in [0, 1), got {fraction}")
    n_hold = int(round(fraction * n_lights))
    if n_hold == 0:
        return None
    if n_hold >= n_lights:
        raise ValueError(f"--holdout {fraction} leaves no light of {n_lights} to fit")
    held = np.random.default_rng(seed).choice(n_lights, size=n_hold, replace=False)
    mask = np.ones(n_lights, bool)
    mask[held] = False
    return tuple(bool(m) for m in mask)


def model_from_args(args):
    """The model named by ``--model`` with the options given on the command line (``--lobes``, ``--components``)."""
    import dataclasses
    import json

    from btfbench.models import get_model, model_class

    opts = {}
    if args.lobes is not None:
        opts["lobes"] = args.lobes
    if args.components is not None:
        opts["components"] = args.components
    for item in getattr(args, "model_option", None) or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--model-option {item!r}: expected KEY=VALUE")
        try:
            opts[key] = json.loads(value)
        except ValueError:
            opts[key] = value
    cls = model_class(args.model)
    fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    unknown = sorted(set(opts) - fields)
    if unknown:
        flags = ", ".join(f"--{u}" for u in unknown)
        raise ValueError(f"model {args.model!r} takes no {flags}")
    return get_model(args.model, **opts)


def run(args) -> int:
    from pathlib import Path

    from btfbench.data.io import open_btf
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.options import FitOptions, LMOptions

    out = Path(args.output)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: already exists (use --force to replace it)")
    model = model_from_args(args)
    btf = open_btf(args.data)
    lm_kwargs = {}
    if args.max_iter is not None:
        if args.max_iter < 1:
            raise ValueError(f"--max-iter must be >= 1, got {args.max_iter}")
        lm_kwargs["max_iter"] = args.max_iter
    if args.tol is not None:
        if not args.tol > 0:
            raise ValueError(f"--tol must be > 0, got {args.tol}")
        lm_kwargs["tol"] = args.tol
    if args.solver is not None:
        lm_kwargs["solver"] = args.solver
    options = FitOptions(lm=LMOptions(**lm_kwargs), light_mask=holdout_mask(btf.n_lights, args.holdout, args.seed),
                         seed=args.seed, progress=not args.quiet)
    fit = fit_btf(model, btf, options)
    fit.record["holdout_fraction"] = float(args.holdout)
    fit.record["holdout_seed"] = int(args.seed)
    fit.record["source"] = str(args.data)
    fit.save(out, overwrite=args.force)
    conv = fit.record["convergence"]
    if not args.quiet:
        print(f"wrote {out}: {model.label} on {btf.name} ({btf.n_views} views x {btf.n_lights} lights x "
              f"{btf.height}x{btf.width} texels, {len(fit.record['heldout_lights'])} lights held out) in "
              f"{fit.record['fit_wall_s']:.1f} s; converged {conv['converged_fraction']:.3f}, "
              f"fallbacks {conv['fallback_count']}")
    return 0
