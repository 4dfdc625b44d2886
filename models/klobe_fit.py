"""Fitting ``klobe``: starts, the staged fit, the per-field choice of k by cross-validation, compiled shapes.

:func:`fit_fields` fits ``k`` lobes to reflectance fields (luminance ``[B, L]`` at the fitted lights) by
Levenberg-Marquardt (:func:`btfbench.fitting.solvers.problem.least_squares`), in the internal parametrisation
of :mod:`btfbench.models.klobe_params`, staged so that more lobes never fit worse:

1. one lobe, from two candidates fitted side by side, the better kept: the broad lobe on the axis of the field's
   low-pass (linear) part, and the lobe on the strongest high-pass principal direction (see
   :mod:`btfbench.fitting.init` for the exact filter), exponent from the peak width, scale from the peak value;
2. stage j = 2..k starts from the stage j-1 solution plus a lobe on the strongest high-pass peak of the residual
   (scale = residual peak value, exponent from its width), and LM refines all lobes jointly; if the result is
   worse than stage j-1 (LM is monotone from its start, but the start can be worse), stage j-1 plus a null lobe
   (peak value ``e^-30`` of the field maximum) is kept.

So the loss of k+1 lobes is never above the loss of k lobes on the same field (up to the null lobe, < 1e-12
relative).  Stage j of a k-lobe fit is the whole j-lobe fit, so fits of several k on the same fields share their
stages through the fit driver's :class:`btfbench.fitting.memo.StageMemo`: a fit continues from the deepest stage
stored for exactly its fields, lights and settings, with the same result bit for bit.  Dark fields (max <=
:data:`btfbench.data.chunks.DARK_LUMINANCE`) get null lobes ``(0, 0, 0, 1)`` and loss 0; fields with non-finite
samples get null lobes with ``fallback = True`` and loss :data:`btfbench.fitting.solvers.lm.LOSS_NONFINITE`;
neither disturbs the others.

Per-field choice of k (``select="cv"``, ``k`` = the largest): the fitted lights are split into ``folds`` seeded
random folds (:func:`cv_folds`); per fold the staged fit runs on the other folds' lights and each stage
j = 1..k is scored on the fold's lights; per field the smallest j whose validation squared error (summed over
all fitted lights) is within one standard error of the smallest is chosen (the one-standard-error rule), and
the stage-j fit on all fitted lights is kept, the remaining lobes stored as null lobes (same layout, same
shader); :func:`btfbench.models.klobe_params.lobes_used` counts them.

Compiled shapes (a compile of one LM solve costs more than a small fit itself): each solve is compiled per
(parameter count, light count, batch), so

* a small fit's solves (at most :data:`SMALL_FIELDS` fields: an RTI capture at 32 px) see the light axis
  padded to :func:`btfbench.models.buckets.light_bucket` with :data:`PAD_LIGHT` lights (below the horizon of
  every lobe axis) and data 0, where the residual and Jacobian rows are exactly 0 (equal up to round-off);
* a chunk of at most :data:`SHARED_SHAPE_FIELDS` fields fitted on some of the BTF's lights is padded the same
  way to all its lights, and its CV folds (``select="cv"``) to the fit's: they run the full fit's programs;
* fields are solved in batches padded to a power of two (at most :data:`MAX_BATCH`; a small fit's to at least
  :data:`SMALL_BATCH`); padded and dark fields start on null lobes, stationary: done after their start;
* the LM rounds of the refilled lanes are compiled per parameter count, light count and lane width, not per
  batch (:mod:`btfbench.fitting.solvers.lanes`), so small fits of any pixel count share them;
* a fit of at most :data:`ONE_WIDTH_FIELDS` fields runs its lanes at one width (its tails stay at the full
  width), one compiled round per parameter count instead of two;
* the steps between the solves (initialisation, the stage choices, the pinned form) are jitted functions.

LM settings arrive resolved (:func:`btfbench.fitting.driver.resolved_fit_options` fills ``"auto"`` / ``None``
from :data:`btfbench.models.klobe_spec.LM_DEFAULTS`); :func:`fit_fields` turns them into their solver once.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from btfbench.data.chunks import DARK_LUMINANCE
from btfbench.fitting import init as pinit
from btfbench.fitting import memo
from btfbench.fitting import threads as fit_threads
from btfbench.fitting.codegen import fast_compile_jit
from btfbench.fitting.options import LMOptions
from btfbench.fitting.solvers.lm import LOSS_NONFINITE, LMResult
from btfbench.fitting.solvers.problem import BatchedLM, LeastSquares, Solver, least_squares, solver_for
from btfbench.fitting.transfer import to_device
from btfbench.models.buckets import light_bucket, pow2_bucket
from btfbench.models.klobe_params import (N_MAX, _axis_to_pq, _inside, _Limits, _model, _null_where, _pad_null,
                                          bounds, internal_to_pinned, klobe_luminance, lobe_exponent_bound,
                                          lobe_jacobian, lobe_residual, lobes_used, peak_kappa)
from btfbench.models.klobe_spec import CV_FOLDS, PEAK_MAX, SELECTIONS

__all__ = ["fit_fields", "initial_theta", "cv_folds", "START_PEAK", "MAX_BATCH", "PAD_LIGHT", "SMALL_FIELDS",
           "SMALL_BATCH", "ONE_WIDTH_FIELDS", "SHARED_SHAPE_FIELDS"]

#: A new lobe starts at most at this fraction of ``peak_max``: a start on the bound would stay there under the
#: MINUIT reparametrisation of the jaxopt and optimistix backends (zero derivative at the bound).
START_PEAK = 0.9
#: Largest batch handed to one LM solve; smaller chunks are padded to a power of two, so only a few
#: shapes are ever compiled.
MAX_BATCH = 8192
#: A padded light: below the horizon of every lobe axis (which has z > 0), so every lobe is 0 there.
PAD_LIGHT = (0.0, 0.0, -1.0)
#: A :func:`fit_fields` call of at most this many fields is *small* (an RTI capture of up to 32 x 32 pixels, a
#: single-view crop): its light axis is padded to a power of two, at least
#: :data:`btfbench.models.buckets.SMALL_LIGHT_BUCKET` (:func:`btfbench.models.buckets.light_bucket`), and its batch
#: to at least :data:`SMALL_BATCH`, so that small fits of other pixel and light counts share their compiled
#: programs (the lanes' rounds are compiled per parameter count, light bucket and lane width only).
SMALL_FIELDS = 2048
#: Smallest batch of a small fit (:data:`SMALL_FIELDS`): at least the default lane width (``BatchedLM.lanes``), so
#: that every small fit runs its lanes at that one width and all of up to 1024 fields share one batch size (the
#: device-refilled lanes are compiled per batch size); the dark padding fields are done after their start.
SMALL_BATCH = 1024
#: A :func:`fit_fields` call of at most this many fields runs its LM lanes at one width (without
#: ``BatchedLM.narrow_tail``), one compiled round per parameter count instead of two: less compile for a little
#: more compute.  A default chunk (1024 texels x 81 views = 82,944 fields) keeps the narrow tail.
ONE_WIDTH_FIELDS = 65536
#: A chunk of at most this many fields (and more than SMALL_FIELDS) fitted on some of a BTF's lights
#: (``FitOptions.light_mask``: held-out lights, sparse-light studies) is solved with its light axis padded to
#: the bucket of all the BTF's lights (a CV fold of a chunk this small: to the fit's), so it runs the programs
#: compiled for the full-light fit (a 16^2 x 81 fit on 27 of the 81 Bonn lights: 81, not 27).  The padding
#: costs compute in every iteration (3x at 27 of 81), so a larger chunk (a default one: 82,944 fields) keeps its own.
SHARED_SHAPE_FIELDS = 65536


def _new_lobe(field, lights, score):
    """Initial ``(p, q, g, n)`` ``[B, 4]`` of a lobe on the strongest peak of ``score`` ``[B, L]``, sized on
    ``field`` ``[B, L]`` (the normalised data or the current residual)."""
    direction, index, _ = pinit.principal_directions(score, lights, 1)
    direction = direction[:, 0]
    peak = jnp.take_along_axis(field, index, axis=-1)[:, 0]
    peak = jnp.maximum(peak, 1e-3)
    n = pinit.peak_exponent(field, lights, direction, peak)
    return jnp.concatenate([_axis_to_pq(direction), jnp.log(peak)[:, None], n[:, None]], axis=-1)


def _broad_lobe(field, lights):
    """Initial broad lobe ``[B, 4]``: axis of the linear (low-pass) fit, exponent 1, peak = field maximum."""
    direction = pinit.cosine_direction(field, lights)
    peak = jnp.maximum(jnp.max(field, axis=-1), 1e-3)
    return jnp.concatenate([_axis_to_pq(direction), jnp.log(peak)[:, None], jnp.ones_like(peak)[:, None]],
                           axis=-1)


def initial_theta(normalised, lights, k: int):
    """Joint (unstaged) principal-direction start ``[B, 4k]`` for normalised fields ``[B, L]``: the broad
    low-pass lobe plus lobes on the ``k - 1`` separated high-pass peaks (exponent from the peak width, scale
    from the high-pass peak value).  :func:`fit_fields` stages instead; this is the start of a single k-lobe LM
    solve (benchmarks compare solvers on it)."""
    normalised = jnp.asarray(normalised, jnp.float32)
    lights = jnp.asarray(lights, jnp.float32)
    high = pinit.highpass(normalised, pinit.lowpass_matrix(np.asarray(lights)))
    parts = [_broad_lobe(normalised, lights)]
    if k > 1:
        direction, index, _ = pinit.principal_directions(high, lights, k - 1)
        for i in range(k - 1):
            peak = jnp.maximum(jnp.take_along_axis(high, index[:, i:i + 1], axis=-1)[:, 0], 1e-3)
            n = pinit.peak_exponent(high, lights, direction[:, i], peak)
            parts.append(jnp.concatenate([_axis_to_pq(direction[:, i]), jnp.log(peak)[:, None], n[:, None]],
                                         axis=-1))
    return jnp.concatenate(parts, axis=-1)


def _pad_lights(lights, n_padded: int) -> np.ndarray:
    """``lights [L, 3]`` followed by copies of :data:`PAD_LIGHT` -> ``[n_padded, 3]`` float32."""
    lights = np.asarray(lights, np.float32)
    return np.concatenate([lights, np.tile(np.asarray(PAD_LIGHT, np.float32), (n_padded - len(lights), 1))])


def _pad_axis(fields, n_padded: int):
    """``fields [B, L]`` with zeros appended on the light axis -> ``[B, n_padded]``."""
    return jnp.pad(fields, ((0, 0), (0, n_padded - fields.shape[1])))


def _solve(theta0, target, lights_padded, solver, limits: _Limits):
    """One LM solve of internal ``theta0 [B, 4k]`` (``(p, q, h, n)``) on normalised fields ``target [B, Lp]`` at
    ``lights_padded [Lp, 3]``, padded on the light axis to :func:`light_bucket` (module docstring: the padded
    residual and Jacobian rows are exactly 0; the returned loss is the mean over all ``Lp`` rows, which only the
    comparisons between solves of the same fields read)."""
    lower, upper = bounds(theta0.shape[1] // 4, limits.peak_max, limits.n_max)
    shared = (lights_padded, jnp.asarray(limits.kappa, jnp.float32))
    problem = LeastSquares(lobe_residual, target, jacobian=lobe_jacobian, shared=shared, lower=lower, upper=upper,
                           broadcasting=True)
    return least_squares(problem, solver, theta0)


# The steps between the LM solves are jitted (op by op: about a hundred small compilations per light count);
# the solves stay outside jit, so that the batched backend can refill its lanes.


@fast_compile_jit(static_argnames=("n_padded",))
def _first_starts(normalised, dark, lights, lowpass, kappa, h_cap, n_padded: int):
    """Stage 1: the two candidate starts ``[2B, 4]`` (the broad low-pass lobe, then the lobe on the strongest
    high-pass peak) and the target ``[2B, n_padded]`` they are solved on, for normalised fields ``[B, L]``."""
    high = pinit.highpass(normalised, lowpass)
    starts = jnp.concatenate([_broad_lobe(normalised, lights), _new_lobe(normalised, lights, high)], axis=0)
    target = _pad_axis(normalised, n_padded)
    return (_null_where(_inside(starts, kappa, h_cap), jnp.concatenate([dark, dark])),
            jnp.concatenate([target, target], axis=0))


@fast_compile_jit
def _better_candidate(result: LMResult):
    """Per field the better of the two stage-1 solves ``result`` (``[2B]`` problems): ``(theta [B, 4], loss,
    converged, iterations, fallback)`` ``[B]`` (iterations: the larger, fallback: both)."""
    b = result.params.shape[0] // 2
    first_better = result.loss[:b] <= result.loss[b:]
    theta = jnp.where(first_better[:, None], result.params[:b], result.params[b:])
    loss = jnp.where(first_better, result.loss[:b], result.loss[b:])
    converged = jnp.where(first_better, result.converged[:b], result.converged[b:])
    iterations = jnp.maximum(result.iterations[:b], result.iterations[b:])
    return theta, loss, converged, iterations, result.fallback[:b] & result.fallback[b:]


@fast_compile_jit
def _next_start(theta, normalised, dark, lights, lowpass, kappa, h_cap):
    """Stage j: ``theta [B, 4(j-1)]`` plus a lobe on the strongest high-pass peak of the residual -> ``[B, 4j]``."""
    unexplained = normalised - _model(theta, lights, kappa)
    lobe = _inside(_new_lobe(unexplained, lights, pinit.highpass(unexplained, lowpass)), kappa, h_cap)
    return _null_where(jnp.concatenate([theta, lobe], axis=-1), dark)


@fast_compile_jit
def _keep_better(stage: LMResult, theta, loss, converged, iterations, fallback):
    """Stage j's solve where it fits better than stage j-1 (``theta [B, 4(j-1)]``), else stage j-1 plus a null
    lobe: ``(theta [B, 4j], loss, converged, iterations, fallback)`` ``[B]``."""
    keep_new = stage.loss <= loss
    theta = jnp.where(keep_new[:, None], stage.params, _pad_null(theta, theta.shape[1] // 4 + 1))
    converged = jnp.where(keep_new, stage.converged, converged)
    return (theta, jnp.minimum(stage.loss, loss), converged, iterations + stage.iterations,
            fallback | stage.fallback)


def _fit_normalised(fields, dark, lights, k, solver, lowpass, init, limits, n_padded):
    """Staged (or, ``init="fixed"``, single) fit of normalised fields ``[B, L]`` (``dark [B]``: all-zero or dark
    fields, started on null lobes) at ``lights [L, 3]``, the light axis of the solves padded to ``n_padded >= L``
    (:func:`light_bucket`).

    Returns ``(stages, iterations [B], fallback [B])``: ``stages`` lists ``(theta [B, 4j], converged [B])`` for
    j = 1..k (the stage-j solution; ``init="fixed"``: one entry, j = k); ``iterations`` is the sum over stages.
    """
    b = fields.shape[0]
    lights_host = np.asarray(lights, np.float32)
    lights_padded = to_device(_pad_lights(lights_host, n_padded))
    lights = to_device(lights_host)
    lowpass = to_device(lowpass)
    kappa = to_device(limits.kappa, jnp.float32)
    h_cap = to_device(np.log(START_PEAK * limits.peak_max), jnp.float32)
    if init == "fixed":
        # A data-independent guess: all lobes at the normal, exponents 1, 10, 20, 30, equal peaks.
        guess = np.concatenate([[0.0, 0.0, np.log(0.5 / k), 1.0 + 10.0 * i] for i in range(k)]).astype(np.float32)
        start = _null_where(_inside(jnp.broadcast_to(jnp.asarray(guess), (b, 4 * k)), kappa, h_cap), dark)
        result = _solve(start, _pad_axis(fields, n_padded), lights_padded, solver, limits)
        return [(result.params, result.converged)], result.iterations, result.fallback
    session = memo.active()
    key = None
    if session is not None:
        key = memo.content_key("klobe-stages", np.asarray(fields), np.asarray(dark), lights_host, np.asarray(lowpass),
                               n_padded, solver, limits)
    stored = [] if key is None else session.stages(key, k)
    if stored:  # stages 1..J of an earlier fit on exactly these fields and settings (fitting/memo.py)
        theta, loss, converged, iterations, fallback = (to_device(x) for x in stored[-1])
        stages = [(to_device(s[0]), to_device(s[2])) for s in stored]
        target = _pad_axis(fields, n_padded)  # the values of the first stage's target2[:b]
    else:
        starts, target2 = _first_starts(fields, dark, lights, lowpass, kappa, h_cap, n_padded)
        theta, loss, converged, iterations, fallback = _better_candidate(
            _solve(starts, target2, lights_padded, solver, limits))
        target = target2[:b]
        stages = [(theta, converged)]
        if key is not None:
            session.put(key, 1, (theta, loss, converged, iterations, fallback))
    for j in range(len(stages) + 1, k + 1):
        start = _next_start(theta, fields, dark, lights, lowpass, kappa, h_cap)
        stage = _solve(start, target, lights_padded, solver, limits)
        theta, loss, converged, iterations, fallback = _keep_better(stage, theta, loss, converged, iterations,
                                                                    fallback)
        stages.append((theta, converged))
        if key is not None:
            session.put(key, j, (theta, loss, converged, iterations, fallback))
    return stages, iterations, fallback


def cv_folds(n_lights: int, folds: int, seed: int = 0) -> np.ndarray:
    """Fold of each fitted light ``[L]`` (int, ``0..folds-1``): a seeded random permutation dealt round-robin,
    so fold sizes differ by at most one."""
    if not 2 <= folds <= n_lights:
        raise ValueError(f"select='cv' needs 2 <= folds <= fitted lights, got {folds} folds for {n_lights} lights")
    order = np.random.default_rng(seed).permutation(n_lights)
    fold_of = np.empty(n_lights, np.int64)
    fold_of[order] = np.arange(n_lights) % folds
    return fold_of


def fit_fields(fields, lights, k: int, options: LMOptions | Solver, init: str = "principal",
               peak_max: float = PEAK_MAX, exponent_max: float | None = None, select: str = "fixed",
               folds: int = CV_FOLDS, seed: int = 0, peak_reference: str = "half_spacing",
               all_lights: int | None = None):
    """Fit k lobes to reflectance fields ``fields`` ``[B, L]`` (luminance) at ``lights`` ``[L, 3]`` (unit, tangent
    frame, z = normal; the fitted lights).

    ``init``: ``"principal"`` (the staged principal-direction initialisation of the module docstring) or
    ``"fixed"`` (a data-independent guess, for comparison).  ``peak_max``: largest value of a lobe at
    ``peak_reference`` (``"half_spacing"``: half the mean light spacing off its axis; ``"axis"``: its peak)
    relative to the field's maximum (module docstring); ``exponent_max``: largest exponent (``None``:
    :func:`lobe_exponent_bound` of ``lights``; capped at :data:`N_MAX`); ``select``: ``"fixed"`` (k lobes) or
    ``"cv"`` (per field the k' <= k chosen by cross-validation on ``folds`` folds of ``lights``, seeded by
    ``seed``; needs ``init="principal"``; module docstring).  ``all_lights``: the light count of the BTF that
    ``lights`` were taken from (``None``: these are all): a fit of more than :data:`SMALL_FIELDS` and at most
    :data:`SHARED_SHAPE_FIELDS` fields runs the solves compiled for that count (the padding changes the fit by
    float round-off only).

    Returns ``(lobes [B, k, 4] float32 pinned (a, b, c, n), stats)`` with stats ``converged``, ``iterations``
    (every LM iteration spent on the field, CV folds included), ``loss`` (mean squared luminance residual of the
    pinned parameters), ``fallback`` and ``lobes_used`` (:func:`lobes_used`) -> ``[B]`` numpy arrays.

    ``options``: resolved LM settings (no ``"auto"`` / ``None``; else ``ValueError`` before any work):
    ``btfbench.fitting.driver.resolved_fit_options(KLobe(k), FitOptions(lm=...)).lm``, or
    ``LMOptions.resolved(**LM_DEFAULTS)`` for klobe's preferences, turned into their solver here
    (:func:`btfbench.fitting.solvers.problem.solver_for`); or a solver object itself.  Fields whose maximum is at
    most :data:`btfbench.data.chunks.DARK_LUMINANCE` are dark (null lobes, not fitted).
    """
    solver = solver_for(options) if isinstance(options, LMOptions) else options
    if select not in SELECTIONS:
        raise ValueError(f"select must be one of {SELECTIONS}, got {select!r}")
    if select == "cv" and init != "principal":
        raise ValueError("select='cv' scores the stages of the staged fit: it needs init='principal'")
    fields = np.asarray(fields, dtype=np.float32)
    lights = np.asarray(lights, dtype=np.float32)
    n_fields = fields.shape[0]
    n_max = lobe_exponent_bound(lights) if exponent_max is None else float(min(N_MAX, exponent_max))
    limits = _Limits(float(peak_max), n_max, peak_kappa(lights, peak_reference))
    lowpass = pinit.lowpass_matrix(lights)
    cv = None
    if select == "cv" and k > 1:
        fold_of = cv_folds(len(lights), int(folds), seed)
        cv = [(fold_of != f, to_device(pinit.lowpass_matrix(lights[fold_of != f]))) for f in range(int(folds))]
    small = n_fields <= SMALL_FIELDS
    batch = min(MAX_BATCH, pow2_bucket(n_fields, SMALL_BATCH if small else 64))
    # The light count whose shapes the solves of a chunk of at most SHARED_SHAPE_FIELDS fields share (module
    # docstring, "Compiled shapes"): the fit's for its CV folds, and the BTF's unless the fit is small (a small
    # fit's power-of-two buckets are shared across light counts anyway; an RTI capture is fitted on some of its
    # lights only).  0: every solve keeps its own light count.
    full_count = len(lights) if small or all_lights is None else max(len(lights), int(all_lights))
    shared_count = full_count if n_fields <= SHARED_SHAPE_FIELDS else 0

    def n_padded(count: int) -> int:
        return light_bucket(max(int(count), shared_count), small)

    if n_fields <= ONE_WIDTH_FIELDS and isinstance(solver, BatchedLM) and solver.narrow_tail:
        solver = dataclasses.replace(solver, narrow_tail=False)
    out_lobes = np.empty((n_fields, k, 4), np.float32)
    out = {"converged": np.empty(n_fields, bool), "iterations": np.empty(n_fields, np.int32),
           "loss": np.empty(n_fields, np.float32), "fallback": np.empty(n_fields, bool)}
    def one(start):
        part = fields[start:start + batch]
        m = part.shape[0]
        if m < batch:
            part = np.concatenate([part, np.zeros((batch - m, part.shape[1]), np.float32)], axis=0)
        lobes, stats = _fit_batch(to_device(part), lights, k, solver, to_device(lowpass), init, limits, cv,
                                  n_padded)
        out_lobes[start:start + m] = np.asarray(lobes)[:m]
        for name, value in stats.items():
            out[name][start:start + m] = np.asarray(value)[:m]

    # The batches are independent: solved side by side on the threads the fit driver lends a one-tile fit
    # (btfbench.fitting.threads), each by the same programs on the same inputs whichever thread takes it.
    fit_threads.map_ordered(one, range(0, n_fields, batch), fit_threads.lent())
    out["lobes_used"] = lobes_used(out_lobes)
    return out_lobes, out


@fast_compile_jit
def _normalise(fields):
    """``(clean [B, L], normalised [B, L], scale [B], dark [B], bad [B])``: non-finite fields zeroed, each
    divided by its maximum (1 for dark fields)."""
    bad = ~jnp.all(jnp.isfinite(fields), axis=-1)
    clean = jnp.where(bad[:, None], 0.0, fields)
    scale = jnp.max(clean, axis=-1)
    dark = scale <= DARK_LUMINANCE
    scale = jnp.where(dark, 1.0, scale)
    return clean, clean / scale[:, None], scale, dark, bad


def _cv_choice(clean, dark, lights, k, solver, limits, cv, n_padded):
    """Per field the index ``j - 1`` ``[B]`` of the chosen stage j in 1..k, by the one-standard-error rule on
    the folds ``cv`` (``[(train mask [L], lowpass of the training lights)]``): the smallest j whose validation
    squared error, summed over all fitted lights, is at most the smallest one plus its standard error
    (``sqrt(L var)`` of the per-light squared errors); also the LM iterations spent ``[B]``."""
    sse = jnp.zeros((k, clean.shape[0]), jnp.float32)
    sq_sq = jnp.zeros((k, clean.shape[0]), jnp.float32)
    iterations = jnp.zeros(clean.shape[0], jnp.int32)
    # Each fold is normalised by the maximum over *all* fitted lights, as the final fit is: the peak bound is
    # then the same for the fold fits as for the fit they choose for (with the training maximum instead, a held-
    # out brightest sample tightened the bound and k = 1 lost to stacked lobes on one-lobe fields).
    _, _, scale, _, _ = _normalise(clean)
    kappa = to_device(limits.kappa, jnp.float32)
    for train, lowpass in cv:
        train_idx, test_idx = to_device(np.flatnonzero(train)), to_device(np.flatnonzero(~train))
        normalised, truth = _fold_split(clean, scale, train_idx, test_idx)
        stages, its, _ = _fit_normalised(normalised, dark, to_device(lights[train]), k, solver, lowpass,
                                         "principal", limits, n_padded(int(train.sum())))
        iterations = iterations + its
        fold_sse, fold_sq_sq = _fold_errors(tuple(theta for theta, _ in stages), scale, to_device(lights[~train]),
                                            truth, kappa)
        sse, sq_sq = sse + fold_sse, sq_sq + fold_sq_sq
    return _one_se_choice(sse, sq_sq, to_device(float(len(lights)), jnp.float32)), iterations


# The CV steps around the fold fits are jitted (compiled per fold shape) rather than run op by op.


@fast_compile_jit
def _fold_split(clean, scale, train_idx, test_idx):
    """``(training fields normalised by scale [B, L_train], held-out fields [B, L_test])`` of ``clean [B, L]``."""
    return clean[:, train_idx] / scale[:, None], clean[:, test_idx]


@fast_compile_jit
def _fold_errors(thetas, scale, test_lights, truth, kappa):
    """Per stage j the held-out squared error summed over the fold's lights, and the sum of its squares:
    ``(sse [k, B], sq_sq [k, B])`` for the stage solutions ``thetas`` (``[B, 4j]`` each)."""
    sse, sq_sq = [], []
    for theta in thetas:
        squared = jnp.square(scale[:, None] * _model(theta, test_lights, kappa) - truth)
        sse.append(jnp.sum(squared, axis=-1))
        sq_sq.append(jnp.sum(squared * squared, axis=-1))
    return jnp.stack(sse), jnp.stack(sq_sq)


@fast_compile_jit
def _one_se_choice(sse, sq_sq, n):
    """Index ``[B]`` of the smallest stage whose ``sse [k, B]`` is within one standard error of the smallest."""
    se = jnp.sqrt(jnp.maximum(sq_sq / n - jnp.square(sse / n), 0.0) * n)
    best = jnp.argmin(sse, axis=0)
    limit = jnp.take_along_axis(sse + se, best[None], axis=0)
    return jnp.argmax(sse <= limit, axis=0)


@fast_compile_jit
def _finish(theta, converged, iterations, fallback, clean, scale, dark, bad, lights, kappa):
    """Pinned lobes ``[B, k, 4]`` of the internal ``theta [B, 4k]`` and the per-field stats (``loss``: mean
    squared luminance residual of the pinned lobes at the unpadded ``lights [L, 3]``); dark and non-finite
    fields get the lobes ``(0, 0, 0, 1)``."""
    lobes = internal_to_pinned(theta, scale, kappa)
    null = dark | bad
    lobes = jnp.where(null[:, None, None], jnp.asarray([0.0, 0.0, 0.0, 1.0], lobes.dtype), lobes)
    lobes = jnp.where(jnp.isfinite(lobes), lobes, 0.0)
    residual = klobe_luminance(lobes[:, None], lights[None]) - clean
    loss = jnp.where(bad, LOSS_NONFINITE, jnp.mean(residual * residual, axis=-1))
    stats = {"converged": (converged | dark) & ~bad, "iterations": jnp.where(null, 0, iterations),
             "loss": loss, "fallback": (fallback & ~dark) | bad}
    return lobes, stats


def _fit_batch(fields, lights, k, solver, lowpass, init, limits, cv, n_padded):
    """``n_padded(L) ->`` the light bucket of the solves of a fit on ``L`` of the lights (:func:`fit_fields`)."""
    # Not jitted as a whole: each LM solve is, and staying outside jit lets the batched backend compact its
    # active set between rounds (it needs concrete convergence flags).
    clean, normalised, scale, dark, bad = _normalise(fields)
    stages, iterations, fallback = _fit_normalised(normalised, dark, lights, k, solver, lowpass, init, limits,
                                                   n_padded(len(lights)))
    if cv is None:
        theta, converged = stages[-1]
    else:
        chosen, cv_iterations = _cv_choice(clean, dark, lights, k, solver, limits, cv, n_padded)
        iterations = iterations + cv_iterations
        every = jnp.stack([_pad_null(t, k) for t, _ in stages])  # [k, B, 4k]
        theta = jnp.take_along_axis(every, chosen[None, :, None], axis=0)[0]
        converged = jnp.take_along_axis(jnp.stack([c for _, c in stages]), chosen[None], axis=0)[0]
    return _finish(theta, converged, iterations, fallback, clean, scale, dark, bad, to_device(lights),
                   to_device(limits.kappa, jnp.float32))
