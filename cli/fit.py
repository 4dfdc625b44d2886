"""``btfbench fit DATA --model ID [--lobes K] [--components C] [--model-option KEY=VALUE] [--holdout F] -o FIT``.

Fits any data source :func:`btfbench.data.io.open_btf` reads and writes a fit folder
(:meth:`btfbench.data.fit.Fit.save`); refuses to overwrite without ``--force`` (checked before fitting).
``--holdout F`` fits on a random ``1 - F`` of the lights (seeded by ``--seed``; the held-out indices are
recorded in the fit) so that ``btfbench score --lights heldout`` (:mod:`btfbench.cli.score`) measures
interpolation to unseen lights (the ``-E`` idea of the ``relight`` RTI tools).  ``--holdout eval`` fits on the
training split of the image-space evaluation protocol (:func:`btfbench.experiments.imageeval.fit_for_protocol`):
on measured data the protocol's held-out views and lights are left out, and the fit records the split
(``record["eval_split"]``), so that ``btfbench evaluate DATA FIT`` accepts it; on a clean synthetic rendering
nothing is held out (its truth is rendered off the grid).  Bad input raises exactly one
error that :func:`btfbench.cli.main` prints (BTFFormatError / ValueError / FileExistsError / FileNotFoundError).

``--workers N`` (a LocalCluster of N single-threaded worker processes on 127.0.0.1, dashboard with
``--dashboard``) or ``--scheduler ADDRESS`` (an existing Dask cluster) fits the texel-row tiles as tasks
(:mod:`btfbench.fitting.distributed`; a bar over tiles): the same bits as without, for the same
``--chunk-texels``; the tiles go to ``OUTPUT.parts`` next to the output, so an interrupted fit run again resumes
from its finished tiles; the folder is removed once the fit is saved.

Checked before the fit (:mod:`btfbench.cli.checks`): ``-o`` is not the input, not inside it and does not hold
it (``fit X -o X --force`` is refused), its folder is writable (not under a file, not read-only); the model and
its options, against the model's spec (:meth:`btfbench.models.spec.ModelSpec.check`: one line naming the model,
the option and what it allows); a native store's content hash (``--no-verify`` skips it); ``--holdout`` leaves
at least as many fitted lights as the model has parameters per texel and field (the average colour not counted).

The per-model flags (``--lobes``, ``--components``, ``--latent``, ``--hidden``, ``--layers``) are the options the
built-in models' specs mark as flags (:func:`model_flags`); every option of any model, a plugin's too, is
``--model-option KEY=VALUE``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

from btfbench.cli.checks import add_allow_subset, allow_negative_values, check_output, int_range, open_data
from btfbench.cli.dask_options import add_cluster_arguments, cluster_client, task_bar
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models.spec import builtin_specs

# numpy, btfbench.data, btfbench.experiments.imageeval, btfbench.fitting's driver and btfbench.models (numpy, PIL,
# jax) are imported inside the functions that need them: `btfbench fit --help` imports no numpy.

HELP = "fit a model to a data source"
USES_JAX = True

__all__ = ["HELP", "USES_JAX", "add_arguments", "run", "holdout_mask", "holdout_value", "EVAL_SPLIT",
           "model_from_args", "model_flags",
           "option_value", "SOLVER_CHOICES"]

#: ``--solver`` values: ``auto`` and :data:`btfbench.fitting.solvers.lm.SOLVERS` (spelled out: no jax import here).
SOLVER_CHOICES = ("auto", "jaxopt", "batched", "optimistix")


def model_flags() -> dict[str, list[tuple[str, object]]]:
    """The per-model flags ``--NAME``: the built-in models' options with :attr:`Option.flag
    <btfbench.models.spec.Option.flag>`, each name -> ``[(model id, option), ...]`` (from the specs alone)."""
    flags: dict[str, list] = {}
    for model_id, spec in builtin_specs().items():
        for opt in spec.options:
            if opt.flag:
                flags.setdefault(opt.name, []).append((model_id, opt))
    return flags


def option_value(text: str):
    """A model option's value as given on the command line: JSON when it parses (``2``, ``2.5``, ``true``,
    ``null``, ``"cv"``), else the string itself."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def add_arguments(p) -> None:
    allow_negative_values(p)  # "--tol -1e-3" is a (refused) value, not an unknown option
    p.add_argument("data")
    p.add_argument("--model", required=True)
    for name, owners in model_flags().items():
        p.add_argument(f"--{name}", default=None, metavar=name.upper(),
                       help="; ".join(f"{mid}: {opt.help or name}, {opt.allowed()} (default {opt.default})"
                                      for mid, opt in owners))
    p.add_argument("--model-option", action="append", default=[], metavar="KEY=VALUE",
                   help="any option of the model, e.g. --model-option order=2 (repeatable; VALUE is read as JSON "
                        "when it parses, else as a string; `btfbench models` lists every model's options)")
    p.add_argument("--holdout", type=holdout_value, default=0.0, metavar="F|eval",
                   help="fraction of lights held out from the fit, in [0, 1) (random, --seed); or 'eval': the "
                        "held-out views and lights of the image-space evaluation protocol, so that btfbench "
                        "evaluate accepts the fit of measured data")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="seed of the held-out light choice")
    p.add_argument("--max-iter", type=int_range(1, 1_000_000), default=None)
    p.add_argument("--tol", type=float, default=None,
                   help="LM convergence tolerance, finite and > 0 (default: the model's, klobe 1e-4, others 1e-6)")
    p.add_argument("--solver", default=None, choices=SOLVER_CHOICES,
                   help="LM backend: auto (default: batched for klobe, jaxopt otherwise), jaxopt, batched or optimistix")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native store (trust the hash its sidecar records)")
    p.add_argument("--chunk-texels", type=int, default=None,
                   help="texels per chunk, the unit of work of a fit and a tile of a distributed one (default: 1024 "
                        "for klobe, ptm and lafortune, 4096 for the streaming models pca, raw and neural; the result "
                        "depends on it, not on the thread or worker count)")
    p.add_argument("--threads", type=int, default=0,
                   help="tiles fitted at once in this process, one thread each (default 0: one per CPU core; "
                        "independent-texel models only; never changes the result)")
    add_cluster_arguments(p, what="fit the tiles", sees="DATA and the output folder")
    add_allow_subset(p)


#: ``--holdout`` value of the evaluation protocol's training split.
EVAL_SPLIT = "eval"


def holdout_value(text: str):
    """``--holdout``: a fraction (float) or :data:`EVAL_SPLIT`."""
    if text.strip().lower() == EVAL_SPLIT:
        return EVAL_SPLIT
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1) or {EVAL_SPLIT!r}, got {text!r}") from None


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


def min_lights(model, n_lights: int) -> int:
    """The fewest fitted lights a fit of ``model`` needs: its luminance parameters per texel and field (the
    average colour excluded; an RGB-native model fits each channel on its own)."""
    import numpy as np

    floats = sum(int(np.prod(s)) for s in model.param_shapes(n_lights).values())
    return -(-floats // 3) if model.rgb_native else floats


def check_holdout(model, n_lights: int, mask) -> None:
    """Refuse a fit with more unknowns per texel and field than samples: fewer fitted lights (all of them, or
    those a held-out choice leaves) than :func:`min_lights` (a 6-coefficient PTM on one light)."""
    if mask is None:
        need = min_lights(model, n_lights)
        if n_lights < need:
            raise ValueError(f"the data has {n_lights} light(s), fewer than the {need} parameters per texel of "
                             f"{model.label}: the fit would be underdetermined (use a smaller model or more lights)")
        return
    kept = int(sum(mask))
    need = min_lights(model, kept)
    if kept < need:
        raise ValueError(f"--holdout leaves {kept} of {n_lights} lights, fewer than the {need} parameters per "
                         f"texel of {model.label}: hold out fewer lights")


def model_from_args(args):
    """The model named by ``--model`` with the options given on the command line (the per-model flags of
    :func:`model_flags`, then ``--model-option KEY=VALUE``), checked against the model's spec first."""
    from btfbench.models import get_model, spec_of

    spec = spec_of(args.model)
    opts = {}
    for name in model_flags():
        value = getattr(args, name, None)
        if value is None:
            continue
        opt = spec.option(name)
        if opt is None or not opt.flag:
            raise ValueError(f"model {args.model!r} takes no --{name} ({spec.options_text()})")
        opts[name] = option_value(value)
    for item in getattr(args, "model_option", None) or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--model-option {item!r}: expected KEY=VALUE")
        opts[key] = option_value(value)
    spec.check(opts)
    try:
        return get_model(args.model, **opts)
    except TypeError as exc:  # an option of the wrong type is bad input, not an internal error
        raise ValueError(f"model {args.model!r}: {exc}") from None


def _fit_on_cluster(args, model, btf, options, out):
    """The tiled fit of :mod:`btfbench.fitting.distributed` on ``--workers N`` / ``--scheduler ADDRESS``, with a
    progress bar over tiles; returns ``(fit, parts folder)`` (the parts are removed once the fit is saved; an
    interrupted fit resumes from them)."""
    from btfbench.data.io import detect_layout
    from btfbench.fitting.distributed import fit_tiled, parts_folder

    parts = parts_folder(out)
    open_kwargs = ({"allow_subset": True} if args.allow_subset and detect_layout(args.data) in ("ubo2003", "utia")
                   else {})
    with cluster_client(args, quiet=args.quiet) as client, \
            task_bar(f"fit {model.label}", unit="tile", quiet=args.quiet) as on_tile:
        fit = fit_tiled(model, args.data, options, client=client, parts=parts, btf=btf, open_kwargs=open_kwargs,
                        on_tile=on_tile)
    return fit, parts


def run(args) -> int:
    from btfbench.fitting.driver import fit_btf

    if not Path(args.data).exists():
        raise FileNotFoundError(f"{args.data}: does not exist")
    out = check_output(args.output, inputs=[args.data], force=args.force, replaces="fit")
    model = model_from_args(args)
    if args.holdout == EVAL_SPLIT and (args.workers is not None or args.scheduler is not None):
        raise ValueError("--holdout eval fits in this process: not with --workers or --scheduler")
    btf = open_data(args.data, verify=not args.no_verify, allow_subset=args.allow_subset)
    lm_kwargs = {}
    if args.max_iter is not None:
        if args.max_iter < 1:
            raise ValueError(f"--max-iter must be >= 1, got {args.max_iter}")
        lm_kwargs["max_iter"] = args.max_iter
    if args.tol is not None:
        if not (args.tol > 0 and math.isfinite(args.tol)):  # inf would stop at once, "converged"
            raise ValueError(f"--tol must be > 0 and finite, got {args.tol}")
        lm_kwargs["tol"] = args.tol
    if args.solver is not None:
        lm_kwargs["solver"] = args.solver
    full, split = btf, None
    if args.holdout == EVAL_SPLIT:
        from btfbench.experiments.imageeval import split_record, training_data

        btf, light_mask = training_data(full)
        split = split_record(full)
    else:
        light_mask = holdout_mask(btf.n_lights, args.holdout, args.seed)
    check_holdout(model, btf.n_lights, light_mask)
    # The fit's size is known up front (parameters + per-texel convergence): a full disk fails now, not after it.
    from btfbench.data.io.native import check_free_space

    fields = btf.n_views if model.per_view else 1
    need = model.memory_bytes(btf.height, btf.width, btf.n_views, btf.n_lights) + 12 * btf.height * btf.width * fields
    folder = out.resolve().parent
    while not folder.exists():
        folder = folder.parent
    check_free_space(folder, int(1.25 * need), out)
    chunk = {} if args.chunk_texels is None else {"chunk_texels": args.chunk_texels}
    if args.chunk_texels is not None and args.chunk_texels < 1:
        raise ValueError(f"--chunk-texels must be >= 1, got {args.chunk_texels}")
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0 (0: one per CPU core), got {args.threads}")
    if args.threads > 1024:  # one thread each: more would only exhaust the process's threads
        raise ValueError(f"--threads must be <= 1024, got {args.threads}")
    options = FitOptions(lm=LMOptions(**lm_kwargs), light_mask=light_mask, seed=args.seed, progress=not args.quiet,
                         threads=args.threads, **chunk)
    parts = None
    if args.workers is not None or args.scheduler is not None:
        fit, parts = _fit_on_cluster(args, model, btf, options, out)
    else:
        fit = fit_btf(model, btf, options)
    if split is not None:
        fit.record["eval_split"] = split
        fit.record["holdout_fraction"] = len(fit.record["heldout_lights"]) / btf.n_lights
    else:
        fit.record["holdout_fraction"] = float(args.holdout)
        fit.record["holdout_seed"] = int(args.seed)
    fit.record["source"] = str(args.data)
    fit.save(out, overwrite=args.force)
    if parts is not None:
        shutil.rmtree(parts, ignore_errors=True)
    conv = fit.record["convergence"]
    if not args.quiet:
        held = f"{len(fit.record['heldout_lights'])} lights held out"
        if split is not None:
            held = (f"the {split['protocol']} training split: {full.n_views - btf.n_views} views and "
                    f"{len(split['heldout_lights'])} lights held out")
        print(f"wrote {out}: {model.label} on {btf.name} ({btf.n_views} views x {btf.n_lights} lights x "
              f"{btf.height}x{btf.width} texels, {held}) in "
              f"{fit.record['fit_wall_s']:.1f} s; converged {conv['converged_fraction']:.3f}, "
              f"fallbacks {conv['fallback_count']}")
    return 0
