"""Handlers of ``btfbench fit`` and ``btfbench score`` (arguments are defined in :mod:`btfbench.cli`).

``btfbench fit DATA --model ID [--lobes K] [--components C] [--holdout F --seed S] -o FIT``: fits any data source
:func:`btfbench.data.io.open_btf` reads and writes a fit folder (:meth:`btfbench.data.fit.Fit.save`); refuses to overwrite
without ``--force`` (checked before fitting).  ``--holdout F`` fits on a random ``1 - F`` of the lights (seeded by
``--seed``; the held-out indices are recorded in the fit) so that ``btfbench score --lights heldout`` measures
interpolation to unseen lights (the ``-E`` idea of the ``relight`` RTI tools).

``btfbench score DATA FIT [--json] [--lights all|heldout|fitted]``: FIT is a fit folder or a ``.ptm`` file.
``--json`` prints one JSON object (:func:`btfbench.fitting.evaluation.score`).  Bad input raises exactly one error that
:func:`btfbench.cli.main` prints (BTFFormatError / ValueError / FileExistsError / FileNotFoundError).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.fitting.driver import fit_btf

__all__ = ["cmd_fit", "cmd_score", "holdout_mask", "model_from_args", "load_fit"]


def holdout_mask(n_lights: int, fraction: float, seed: int) -> tuple[bool, ...] | None:
    """Light mask keeping a random ``1 - fraction`` of ``n_lights`` (None for ``fraction == 0``)."""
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
    from btfbench.models import MODELS, get_model

    opts = {}
    if args.lobes is not None:
        opts["lobes"] = args.lobes
    if args.components is not None:
        opts["components"] = args.components
    if args.model not in MODELS:
        raise ValueError(f"unknown model {args.model!r}; known: {', '.join(sorted(MODELS))}")
    cls = MODELS[args.model]
    fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    unknown = sorted(set(opts) - fields)
    if unknown:
        flags = ", ".join(f"--{u}" for u in unknown)
        raise ValueError(f"model {args.model!r} takes no {flags}")
    return get_model(args.model, **opts)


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


def cmd_fit(args) -> int:
    from btfbench.data.io import open_btf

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


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj


def cmd_score(args) -> int:
    from btfbench.data.io import open_btf
    from btfbench.fitting.evaluation import score

    fit = load_fit(args.fit)
    btf = open_btf(args.data)
    result = _json_safe(score(btf, fit, lights=args.lights))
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
