"""Scoring fitted models against data: reconstruction at measured (view, light) pairs and error metrics.

The paper's metric (Meseth et al. 2003, Table 1) is ``mean_abs_luminance_error``: the mean absolute
difference of luminance Y (:func:`btfbench.data.colour.luminance`) between data and model over all texels, views and
(scored) lights.  :func:`score` also reports RMSE and PSNR of luminance (peak 1.0, i.e. linear luminance
1 = white), errors per view theta ring and per light theta ring (grazing angles are the hard cases), the mean
CIE Delta E 2000 of the RGB reconstruction (on a regular subsample of at most :data:`DELTA_E_SAMPLES` samples
per view, :func:`delta_e_subsample`), and the number of non-finite predictions (``nan_count``; such
predictions count as 0, a black texel, in every error, as the renderer would show them).

Tail errors, over exactly the samples of the mean (all texels, views and scored lights; the held-out lights
when scoring held-out): ``p99_abs_luminance_error`` (the 99th percentile of |dY|, numpy's default "linear"
percentile), ``max_abs_luminance_error`` and ``frac_abs_luminance_error_over_0.1`` (the fraction of samples
with |dY| > :data:`TAIL_THRESHOLD`).  A mean hides a model that is exact on most samples and wildly wrong on a
few (an over-fitted lobe on held-out lights); these do not.

Reconstruction at a view: per-view models use the stored field when the view is a measured one of the
fit, otherwise the paper's 4-nearest view interpolation (eq. 3, :func:`btfbench.data.directions.nearest4` on the fit's
view sampling) of the neighbouring fields' predictions.  Everything streams over views, so a large BTF is
never held in RAM twice (one view of data plus one view of prediction at a time).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.data.colour import delta_e2000_sum, luminance
from btfbench.data.directions import Sampling
from btfbench.fitting.transfer import pad_rows, to_device
from btfbench.models import model_of
from btfbench.models.base import Model
from btfbench.data.lightsets import light_weights_host

__all__ = ["reconstruct", "iter_reconstruction", "fields_prediction", "score", "select_lights", "PSNR_PEAK",
           "EVAL_TEXELS", "EVAL_CALL_BYTES", "eval_rows", "DELTA_E_SAMPLES", "delta_e_subsample", "TAIL_THRESHOLD", "TAIL_PERCENTILE", "METRIC_KEYS",
           "EVAL_LIGHT_BUCKET"]

#: Peak signal of the PSNR: linear luminance 1.0.
PSNR_PEAK = 1.0
#: Texels per jitted evaluation call at most (bounds the memory of one call).
EVAL_TEXELS = 4096
#: Bytes of one intermediate array of an evaluation call (rows x padded lights x the model's ``eval_floats``
#: floats) that :func:`eval_rows` aims at: within a CPU's last-level cache.  A 2 x 64 neural decoder at 4096
#: rows x 96 lights holds 100 MB per intermediate and was 5.5x slower per sample than at 512 rows (12.6 MB) on a
#: 32 MiB-L3 CPU; PTM and Lafortune were fastest at 4096 rows.
EVAL_CALL_BYTES = 12 << 20
#: At most this many (light, texel) samples per view enter the Delta E 2000 mean (:func:`delta_e_subsample`: a
#: regular stride over the view's samples, shifted from view to view; all of them for BTFs of at most 101 texels
#: at 81 lights).  Delta E 2000 costs far more per sample than the luminance errors, so the full 81 x 81 x 256^2
#: (4.3e8 samples) would add minutes to a score, while the mean of a regular subsample stays close to the full
#: one (``tests/fitting/test_evaluation.py`` compares them).
DELTA_E_SAMPLES = 1 << 13
#: |dY| above this (linear luminance; 1.0 = white) counts into ``frac_abs_luminance_error_over_0.1``: a large
#: fraction of a typical fabric's mean luminance, and many times a good fit's mean error.
TAIL_THRESHOLD = 0.1
#: The percentile of |dY| reported as ``p99_abs_luminance_error``.
TAIL_PERCENTILE = 99.0
#: The scalar and per-ring metric keys of a :func:`score` dict (the values an experiment record carries).
METRIC_KEYS = ("mean_abs_luminance_error", "rmse", "psnr", "p99_abs_luminance_error", "max_abs_luminance_error",
               "frac_abs_luminance_error_over_0.1", "delta_e2000", "nan_count", "n_lights_scored", "lights",
               "view_theta_error", "light_theta_error")


def _samplings(target) -> tuple[Sampling, Sampling]:
    if isinstance(target, (tuple, list)) and len(target) == 2:
        return target[0], target[1]
    return target.view_sampling, target.light_sampling


#: Light and texel counts of one evaluation call are padded up to these buckets (lights: a multiple of
#: :data:`EVAL_LIGHT_BUCKET`; texels: a power of two, at most :data:`EVAL_TEXELS`), so that scoring on held-out
#: lights of captures with 9, 10 or 15 of them, or on crops of different sizes, reuses one compiled evaluator.
#: Every (texel, light) sample is evaluated on its own, so the padding (copies of the last light and texel,
#: sliced off) does not change the values.
EVAL_LIGHT_BUCKET = 16


def _luminance_times_colour(model) -> bool:
    """True for a model whose RGB is its luminance times the stored colour (the base
    :meth:`btfbench.models.base.Model.evaluate_rgb`, not overridden, and not ``rgb_native``)."""
    return not model.rgb_native and type(model).evaluate_rgb is Model.evaluate_rgb


@functools.lru_cache(maxsize=256)
def _evaluator(model, per_field: bool = False):
    """jit(vmap over rows) of the model: (row params, shared, colour, lights, row views) ->
    ``(rgb [n, L, 3] or None, luminance [n, L] or None)``; a row is one texel of one field (per-view models) or
    one texel at one view (per-texel models), ``views [n, 3]``.  ``per_field``: a second vmap over ``F`` fields
    with shared arrays of their own (:func:`_shares_per_field`: pca's basis, raw's light directions): texel
    params, colour and views ``[F, n, ...]``, shared ``[F, ...]``, outputs ``[F, n, L, ...]``.

    A luminance-times-colour model (:func:`_luminance_times_colour`) returns only its luminance; the caller forms
    RGB = Y x colour on the host, which is the definition of :meth:`btfbench.models.base.Model.evaluate_rgb`.
    Besides saving the second output, this avoids a wrong result seen with jax/jaxlib 0.10.2 on CPU: jit(vmap)
    of pca's ``evaluate_rgb`` (light interpolation, then times the colour) returned the luminance of other
    texels for 256 texels x 81 lights (max |RGB - Y x colour| 1.2), while the same function without jit, or
    with <= 128 texels, or its ``evaluate`` alone, were right (``tests/fitting/test_evaluation.py``).
    """
    lum_only = _luminance_times_colour(model)

    def one(texel, shared, colour, lights, view):
        params = dict(texel, **shared)
        if lum_only:
            return None, model.evaluate(params, lights, view)
        rgb = model.evaluate_rgb(params, colour, lights, view)
        return rgb, None if model.rgb_native else model.evaluate(params, lights, view)

    rows = jax.vmap(one, in_axes=(0, None, 0, None, 0))
    return jax.jit(jax.vmap(rows, in_axes=(0, 0, 0, None, 0)) if per_field else rows)


def _stacks_fields(model, n_lights: int) -> bool:
    """True when several fields (or views) of a fit can be evaluated in one call as rows of one batch: a per-view
    model without per-field shared arrays, or a per-texel model (its shared arrays, e.g. the ``neural`` decoder,
    are the same for every view).  ``pca`` and ``raw`` share per-field arrays: their fields are stacked along an
    axis of their own instead (:func:`_shares_per_field`)."""
    return not model.per_view or not model.shared_shapes(n_lights)


def _shares_per_field(model, n_lights: int) -> bool:
    """True for a per-view model with shared arrays per field (``pca``, ``raw``): several of its fields are
    evaluated in one call by a vmap over the fields (``_evaluator(model, per_field=True)``)."""
    return bool(model.per_view and model.shared_shapes(n_lights))


def _fields_prediction_per_field(fit, model, fields, view_vecs, light_vecs):
    """:func:`fields_prediction` of several fields of a model with per-field shared arrays, in one call of
    :func:`_evaluator` ``(model, per_field=True)`` while the ``F x H x W`` rows fit in :data:`EVAL_TEXELS`
    (else field by field).  The field axis is padded to a power of two by copies of the last field (sliced
    off), so a few compiled shapes serve every group; each (field, texel) row is evaluated on its own."""
    h, w = fit.height, fit.width
    n = h * w
    n_f = len(fields)
    if n_f * n > EVAL_TEXELS:
        parts = [fields_prediction(fit, model, [f], view_vecs[i:i + 1], light_vecs) for i, f in enumerate(fields)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    n_l = len(fit.light_sampling)
    shared_names = set(model.shared_shapes(n_l))
    size = 1 << int(np.ceil(np.log2(n_f)))
    index = list(fields) + [fields[-1]] * (size - n_f)
    shared = {k: to_device(np.asarray(v[index])) for k, v in fit.params.items() if k in shared_names}
    flat = {k: to_device(np.asarray(v[index]).reshape((size, n) + v.shape[3:]))
            for k, v in fit.params.items() if k not in shared_names}
    if fit.colour is None:
        colour = np.ones((size, n, 3), np.float32)
    elif fit.colour.ndim == 4:
        colour = np.asarray(fit.colour[index], np.float32).reshape(size, n, 3)
    else:
        colour = np.broadcast_to(np.asarray(fit.colour, np.float32).reshape(1, n, 3), (size, n, 3))
    views = np.repeat(pad_rows(view_vecs, size)[:, None, :], n, axis=1)  # [size, n, 3]
    light_vecs = np.asarray(light_vecs, np.float32).reshape(-1, 3)
    n_lights = light_vecs.shape[0]
    lights = to_device(pad_rows(light_vecs, -(-n_lights // EVAL_LIGHT_BUCKET) * EVAL_LIGHT_BUCKET))
    rgb_part, lum_part = _evaluator(model, True)(flat, shared, to_device(colour), lights, to_device(views))
    lum = None if lum_part is None else np.asarray(lum_part)[:n_f, :, :n_lights]  # [F, n, L]
    if rgb_part is None:  # RGB = Y x colour (see _evaluator)
        rgb = lum[..., None] * colour[:n_f, :, None, :]
    else:
        rgb = np.asarray(rgb_part)[:n_f, :, :n_lights]
    rgb = rgb.reshape(n_f, h, w, n_lights, 3).transpose(0, 3, 1, 2, 4)
    if model.rgb_native:
        return luminance(rgb), rgb
    return lum.reshape(n_f, h, w, n_lights).transpose(0, 3, 1, 2), rgb


def eval_rows(model, n_lights: int) -> int:
    """Rows (texels) per evaluation call for ``model`` at ``n_lights`` lights: the largest power of two in
    ``[64, EVAL_TEXELS]`` whose intermediate arrays (rows x lights padded to :data:`EVAL_LIGHT_BUCKET` x
    ``model.eval_floats`` float32) fit in :data:`EVAL_CALL_BYTES`.  Speed only: every row is evaluated on its
    own, so the values do not depend on it."""
    lights = -(-max(1, int(n_lights)) // EVAL_LIGHT_BUCKET) * EVAL_LIGHT_BUCKET
    floats = max(1, int(model.eval_floats))
    rows = EVAL_CALL_BYTES // (lights * floats * 4)
    return int(min(EVAL_TEXELS, max(64, 1 << max(0, int(rows).bit_length() - 1))))


def fields_prediction(fit, model, fields, view_vecs, light_vecs) -> tuple[np.ndarray, np.ndarray]:
    """Luminance ``[F, L, H, W]`` and RGB ``[F, L, H, W, 3]`` of ``F`` stored fields at once.

    ``fields``: ``F`` field indices of a per-view fit (``view_vecs`` then only sets ``F``: per-view models
    ignore the view), or ``None`` for a per-texel fit, evaluated at each of the ``F`` views ``view_vecs``
    ``[F, 3]``.  The ``F x H x W`` rows are evaluated in calls of at most :func:`eval_rows` rows, padded to a
    power of two by copies of the last row (sliced off); every row is evaluated on its own.  A model with
    per-field shared arrays (:func:`_shares_per_field`) stacks its fields along an axis of their own
    (:func:`_fields_prediction_per_field`).
    """
    n_l = len(fit.light_sampling)
    view_vecs = np.asarray(view_vecs, np.float32).reshape(-1, 3)
    n_f = view_vecs.shape[0]
    if fields is not None and len(fields) != n_f:
        raise ValueError(f"{len(fields)} fields but {n_f} view vectors")
    if n_f > 1 and not _stacks_fields(model, n_l):
        if fields is None or not _shares_per_field(model, n_l):
            raise ValueError(f"{model.id}: its fields cannot be evaluated together")
        return _fields_prediction_per_field(fit, model, [int(f) for f in fields], view_vecs, light_vecs)
    shared_names = set(model.shared_shapes(n_l))
    h, w = fit.height, fit.width
    n = h * w
    if fields is None:
        params = dict(fit.params)
        shared = {k: to_device(v) for k, v in params.items() if k in shared_names}
        # One row per (view, texel), view-major: the texel arrays repeated for each view.
        flat = {k: np.tile(np.asarray(v).reshape((n,) + v.shape[2:]), (n_f,) + (1,) * (v.ndim - 2))
                for k, v in params.items() if k not in shared_names}
        colour = np.ones((n, 3), np.float32) if fit.colour is None else np.asarray(fit.colour, np.float32).reshape(n, 3)
        colour = np.tile(colour, (n_f, 1))
    else:
        fields = [int(f) for f in fields]
        shared = {k: to_device(v[fields[0]]) for k, v in fit.params.items() if k in shared_names}
        flat = {k: np.asarray(v[fields]).reshape((n_f * n,) + v.shape[3:])
                for k, v in fit.params.items() if k not in shared_names}
        if fit.colour is None:
            colour = np.ones((n_f * n, 3), np.float32)
        elif fit.colour.ndim == 4:
            colour = np.asarray(fit.colour[fields], np.float32).reshape(n_f * n, 3)
        else:
            colour = np.tile(np.asarray(fit.colour, np.float32).reshape(n, 3), (n_f, 1))
    views = np.repeat(view_vecs, n, axis=0)  # [F n, 3]
    light_vecs = np.asarray(light_vecs, np.float32).reshape(-1, 3)
    n_lights = light_vecs.shape[0]
    lights = to_device(pad_rows(light_vecs, -(-n_lights // EVAL_LIGHT_BUCKET) * EVAL_LIGHT_BUCKET))
    evaluate = _evaluator(model)
    rows = n_f * n
    rgb = np.empty((rows, n_lights, 3), np.float32)
    lum = None if model.rgb_native else np.empty((rows, n_lights), np.float32)
    call = eval_rows(model, n_lights)
    for t0 in range(0, rows, call):
        t1 = min(rows, t0 + call)
        size = min(call, 1 << int(np.ceil(np.log2(t1 - t0))))
        chunk = {k: to_device(pad_rows(v[t0:t1], size)) for k, v in flat.items()}
        rgb_part, lum_part = evaluate(chunk, shared, to_device(pad_rows(colour[t0:t1], size)), lights,
                                      to_device(pad_rows(views[t0:t1], size)))
        if lum is not None:
            lum[t0:t1] = np.asarray(lum_part)[:t1 - t0, :n_lights]
        if rgb_part is None:  # RGB = Y x colour (see _evaluator)
            rgb[t0:t1] = lum[t0:t1, :, None] * colour[t0:t1, None, :]
        else:
            rgb[t0:t1] = np.asarray(rgb_part)[:t1 - t0, :n_lights]
    rgb = rgb.reshape(n_f, h, w, -1, 3).transpose(0, 3, 1, 2, 4)
    if model.rgb_native:
        return luminance(rgb), rgb
    # The luminance error is the model's own luminance, never one recovered from RGB.
    return lum.reshape(n_f, h, w, -1).transpose(0, 3, 1, 2), rgb


def field_prediction(fit, model, field: int | None, view_vec, light_vecs) -> tuple[np.ndarray, np.ndarray]:
    """Luminance ``[L, H, W]`` and RGB ``[L, H, W, 3]`` of one stored field (``field`` None: per-texel model)."""
    lum, rgb = fields_prediction(fit, model, None if field is None else [field], view_vec, light_vecs)
    return lum[0], rgb[0]


def _blend(parts, weights):
    """``sum_i w_i y_i`` in the order of the fields (the paper's eq. 3 for the 4 nearest views)."""
    out = None
    for y, wt in zip(parts, weights):
        out = wt * y if out is None else out + wt * y
    return out


def iter_reconstruction(fit, view_vecs, light_vecs):
    """Yield ``(lum [L, H, W], rgb [L, H, W, 3])`` for each view vector ``[V', 3]`` at lights ``[L', 3]``.

    The fields of consecutive views are evaluated together (as rows of one batch, :func:`_stacks_fields`, or
    along a field axis for models with per-field shared arrays, :func:`_shares_per_field`),
    up to :data:`EVAL_TEXELS` rows per call (a 16^2 fit: 16 views per call instead of one), the last group
    padded to the same count with copies of its last view (so every group runs one compiled evaluator); the
    values are those of one view at a time.
    """
    model = model_of(fit)
    view_vecs = np.asarray(view_vecs, np.float64).reshape(-1, 3)
    n_texels = fit.height * fit.width
    n_l = len(fit.light_sampling)
    group = max(1, EVAL_TEXELS // n_texels) if _stacks_fields(model, n_l) or _shares_per_field(model, n_l) else 1
    if not model.per_view:
        for g0 in range(0, len(view_vecs), group):
            part = view_vecs[g0:g0 + group]
            count = len(part)
            part = pad_rows(part, group) if len(view_vecs) > group else part
            lum, rgb = fields_prediction(fit, model, None, part, light_vecs)
            for i in range(count):
                yield lum[i], rgb[i]
        return
    plans = [light_weights_host(fit.view_sampling, v) for v in view_vecs]  # 4-nearest views, snapped if measured
    measured = [int(ids[0]) if wts[0] == 1.0 and not wts[1:].any() else None for ids, wts in plans]
    pending: list = []  # the predictions of the measured views evaluated ahead
    for v, (ids, wts) in enumerate(plans):
        if measured[v] is not None:  # a measured view: its own field (1 x y is y)
            if not pending:
                run = []
                for m in measured[v:]:
                    if m is None or len(run) == group:
                        break
                    run.append(m)
                fields = pad_rows(np.asarray(run), group) if len(view_vecs) > group else run
                lum, rgb = fields_prediction(fit, model, fields, np.repeat(view_vecs[v:v + 1], len(fields), axis=0),
                                             light_vecs)
                pending = [(lum[i], rgb[i]) for i in range(len(run))]
            yield pending.pop(0)
            continue
        used = [(int(f), float(wt)) for f, wt in zip(ids.tolist(), wts.tolist()) if wt > 0]
        if group > 1:  # stackable and small: the (up to 4) fields in one call
            lum, rgb = fields_prediction(fit, model, [f for f, _ in used],
                                         np.repeat(view_vecs[v:v + 1], len(used), axis=0), light_vecs)
            parts = [(lum[i], rgb[i]) for i in range(len(used))]
        else:
            parts = [field_prediction(fit, model, f, view_vecs[v], light_vecs) for f, _ in used]
        weights = [wt for _, wt in used]
        yield _blend([p[0] for p in parts], weights), _blend([p[1] for p in parts], weights)



def reconstruct(fit, btf_or_samplings, views=None, lights=None, kind: str = "luminance") -> np.ndarray:
    """The model at the measured (view, light) pairs of a BTF, as :func:`score` evaluates it.

    Holds the whole result in RAM: for large BTFs use :func:`iter_reconstruction` or :func:`score`.

    Arguments:
        fit: a :class:`btfbench.data.fit.Fit`.
        btf_or_samplings: a :class:`btfbench.data.container.BTF` or a ``(view_sampling, light_sampling)`` pair
            (directions in the tangent frame, z = normal).
        views: index array into the view sampling (default all).
        lights: index array into the light sampling (default all).
        kind: ``"luminance"`` or ``"rgb"`` (linear Rec.709).

    Returns:
        Luminance ``[V', L', H, W]`` or RGB ``[V', L', H, W, 3]`` float32.
    """
    if kind not in ("luminance", "rgb"):
        raise ValueError(f"kind must be 'luminance' or 'rgb', got {kind!r}")
    view_s, light_s = _samplings(btf_or_samplings)
    vi = np.arange(len(view_s)) if views is None else np.asarray(views).reshape(-1)
    li = np.arange(len(light_s)) if lights is None else np.asarray(lights).reshape(-1)
    out = [y if kind == "luminance" else c
           for y, c in iter_reconstruction(fit, view_s.vectors[vi], light_s.vectors[li])]
    return np.stack(out)


def select_lights(fit, n_lights: int, lights=None) -> tuple[np.ndarray, str]:
    """Indices of the scored lights and a label: None/"all", "heldout", "fitted" or an index array."""
    if lights is None or (isinstance(lights, str) and lights == "all"):
        return np.arange(n_lights), "all"
    if isinstance(lights, str):
        key = {"heldout": "heldout_lights", "fitted": "fitted_lights"}.get(lights)
        if key is None:
            raise ValueError(f"lights must be 'all', 'heldout', 'fitted' or indices, got {lights!r}")
        if key not in fit.record and lights == "fitted":
            return np.arange(n_lights), "fitted"
        idx = np.asarray(fit.record.get(key, []), dtype=np.int64)
        if idx.size == 0:
            raise ValueError(f"the fit records no {lights} lights (fit with --holdout to hold lights out)")
        if idx.max() >= n_lights:
            raise ValueError(f"the fit's {lights} lights index {idx.max()} but the data has {n_lights} lights")
        return idx, lights
    idx = np.asarray(lights, dtype=np.int64).reshape(-1)
    if idx.size == 0 or idx.min() < 0 or idx.max() >= n_lights:
        raise ValueError(f"light indices must lie in [0, {n_lights}), got {idx.tolist()}")
    return idx, "custom"


def _theta_groups(sampling: Sampling, idx: np.ndarray) -> np.ndarray:
    """Theta ring (degrees) of each selected direction; arbitrary sets are binned in 15-degree steps."""
    theta = sampling.theta[idx]
    if sampling.is_ring:
        rings = np.asarray(sampling.ring_theta, float)
        return rings[np.argmin(np.abs(theta[:, None] - rings[None, :]), axis=1)]
    return np.floor(theta / 15.0) * 15.0


class _UpperTail:
    """Exact ``q``-th percentile (numpy's "linear" method) of ``n`` values that arrive in parts.

    Only the largest ``n - floor(q / 100 * (n - 1))`` values can enter the result, so only those are kept:
    about 1 % of the samples for q = 99 (float64; 8 MB per 1e8 samples).  A part adds only its values above
    the current cut once the buffer is full, so later views cost little.
    """

    def __init__(self, n: int, q: float):
        self.n = int(n)
        self.q = float(q)
        self.pos = (self.n - 1) * (self.q / 100.0)
        self.keep = self.n - int(np.floor(self.pos))
        self.top = np.empty(0, np.float64)

    def add(self, values: np.ndarray) -> None:
        v = np.asarray(values, np.float64).reshape(-1)
        if self.top.size >= self.keep:
            v = v[v > self.top[0]]  # top[0] is the current cut (the smallest kept value)
            if v.size == 0:
                return
        merged = np.concatenate([self.top, v])
        if merged.size > self.keep:
            merged = np.partition(merged, merged.size - self.keep)[merged.size - self.keep:]
        # Keep the smallest kept value at index 0 (the cut); the rest stay unordered.
        i = int(np.argmin(merged))
        merged[[0, i]] = merged[[i, 0]]
        self.top = merged

    def value(self) -> float:
        if self.n == 0 or self.top.size != self.keep:
            raise ValueError(f"_UpperTail got {self.top.size} of the {self.keep} largest of {self.n} values")
        lo_hi = np.sort(self.top)[:2]
        a = float(lo_hi[0])
        b = float(lo_hi[1]) if lo_hi.size > 1 else a
        t = self.pos - np.floor(self.pos)
        # numpy's _lerp: a + (b - a) t, or b - (b - a)(1 - t) for t >= 0.5 (same rounding as np.percentile)
        return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t


def delta_e_subsample(n_lights: int, height: int, width: int, view: int = 0) -> tuple[np.ndarray, ...]:
    """The (light, y, x) indices ``([S], [S], [S])`` of view ``view``'s samples that enter the Delta E 2000 mean.

    Every ``step``-th of the view's ``n = n_lights x height x width`` samples in (light, y, x) order, from offset
    ``view mod step``, with ``step`` the smallest integer ``>= ceil(n / DELTA_E_SAMPLES)`` that shares no factor
    with ``height x width``: so the texel index runs through every residue, every texel is sampled equally often
    (to within one), and a stride cannot lock onto one column of a periodic texture; the shifted offset samples
    other (light, texel) pairs in the next view.  ``step = 1`` (all samples) when ``n <= DELTA_E_SAMPLES``.
    """
    texels = height * width
    n = n_lights * texels
    step = -(-n // DELTA_E_SAMPLES)
    if step > 1:
        while np.gcd(step, texels) != 1:
            step += 1
    index = np.arange(view % step, n, step)
    sub_l, rest = np.divmod(index, texels)
    sub_y, sub_x = np.divmod(rest, width)
    return sub_l, sub_y, sub_x


def _ring_table(sum_abs: dict, count: dict) -> dict:
    return {f"{k:g}": float(sum_abs[k] / count[k]) for k in sorted(sum_abs)}


def _scored_view(btf, v: int, li: np.ndarray, all_lights: bool) -> np.ndarray:
    """View ``v`` of the data at the scored lights ``li``, ``[L', H, W, 3]`` float32, non-finite samples as 0
    (no copy where nothing changes)."""
    data = btf.reflectance_field(v)  # from a memmap: the pages of the views read before handed back
    if not all_lights:
        data = data[li]
    finite = np.isfinite(data)
    if not finite.all():
        data = np.where(finite, data, np.float32(0))
    return data


def _finite_prediction(y_pred, rgb_pred):
    """``(y_pred, rgb_pred, n_bad)``: a sample whose luminance or any colour channel is not finite predicts 0
    (counted in ``n_bad``, reported as ``nan_count``); unchanged arrays where every sample is finite."""
    rgb_finite = np.isfinite(rgb_pred)
    bad = ~np.isfinite(y_pred) | ~(rgb_finite[..., 0] & rgb_finite[..., 1] & rgb_finite[..., 2])
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        y_pred = np.where(bad, 0.0, y_pred)
        rgb_pred = np.where(bad[..., None], 0.0, rgb_pred)
    return y_pred, rgb_pred, n_bad


def score(btf, fit, lights=None) -> dict:
    """Errors of ``fit`` against ``btf`` at the measured (view, light) pairs, streamed view by view.

    The one scoring protocol of btfbench (``btfbench score``, every score of ``btfbench run``): every texel and
    view of the data at the scored lights; one view of data and one of prediction are in RAM at a time.

    Arguments:
        btf: the data, a :class:`btfbench.data.container.BTF` ``[V, L, H, W, 3]`` of linear RGB with the fit's
            texel size.
        fit: a :class:`btfbench.data.fit.Fit` of any registered model.
        lights: the scored lights: None or ``"all"``, ``"heldout"`` / ``"fitted"`` (from ``fit.record``), or
            an index array into ``btf``'s lights.

    Returns:
        A JSON-able dict: ``mean_abs_luminance_error`` (the paper's Table 1 metric), ``rmse``, ``psnr`` (peak
        :data:`PSNR_PEAK`; None for an exact fit), the tail errors over the same samples
        ``p99_abs_luminance_error``, ``max_abs_luminance_error`` and ``frac_abs_luminance_error_over_0.1``
        (luminance units, 1.0 = white), ``view_theta_error`` / ``light_theta_error`` (mean abs luminance error
        per theta ring, keys in degrees), ``delta_e2000`` (mean over views of the per-view mean, see
        :data:`DELTA_E_SAMPLES`), ``nan_count``, ``model``, ``label``, ``options``, ``memory_bytes``,
        ``memory_bytes_per_texel``, ``lights`` (label), ``n_lights_scored``, ``data_hash_match``.

    Raises:
        ValueError: the fit's texel size differs from the data's, or the light selection is invalid.
    """
    if (fit.height, fit.width) != (btf.height, btf.width):
        raise ValueError(f"fit is {fit.height}x{fit.width} texels, data is {btf.height}x{btf.width}")
    li, label = select_lights(fit, btf.n_lights, lights)
    model = model_of(fit)
    view_ring = _theta_groups(btf.view_sampling, np.arange(btf.n_views))
    light_ring = _theta_groups(btf.light_sampling, li)
    abs_sum = sq_sum = de_sum = 0.0
    count = 0
    nan_count = 0
    vr_sum, vr_cnt, lr_sum, lr_cnt = {}, {}, {}, {}
    tail = _UpperTail(btf.n_views * len(li) * btf.height * btf.width, TAIL_PERCENTILE)
    max_err = 0.0
    over = 0
    light_vecs = btf.lights[li]
    all_lights = np.array_equal(li, np.arange(btf.n_lights))
    rings = [(float(r), light_ring == r) for r in np.unique(light_ring)]
    # The loop skips copies that change nothing (all lights: no light gather; no non-finite value: no
    # replacement): the values, and every sum's order, are those of the plain formulas.
    for v, (y_pred, rgb_pred) in enumerate(iter_reconstruction(fit, btf.views, light_vecs)):
        data = _scored_view(btf, v, li, all_lights)
        y_data = luminance(data)
        y_pred, rgb_pred, n_bad = _finite_prediction(y_pred, rgb_pred)
        nan_count += n_bad
        err = np.abs(y_pred.astype(np.float64) - y_data)
        err_sum = float(err.sum())
        abs_sum += err_sum
        sq_sum += float((err * err).sum())
        count += err.size
        tail.add(err)
        max_err = max(max_err, float(err.max()))
        over += int(np.count_nonzero(err > TAIL_THRESHOLD))
        sub_index = delta_e_subsample(len(li), btf.height, btf.width, v)
        sub = data[sub_index]
        # Dispatched asynchronously: the next view's prediction overlaps this view's Delta E.
        de_sum = de_sum + delta_e2000_sum(sub, rgb_pred[sub_index]) / sub.shape[0]
        ring = float(view_ring[v])
        vr_sum[ring] = vr_sum.get(ring, 0.0) + err_sum
        vr_cnt[ring] = vr_cnt.get(ring, 0) + err.size
        per_light = err.reshape(err.shape[0], -1).sum(axis=1)
        for r, sel in rings:
            lr_sum[r] = lr_sum.get(r, 0.0) + float(per_light[sel].sum())
            lr_cnt[r] = lr_cnt.get(r, 0) + int(sel.sum()) * btf.height * btf.width
    rmse = float(np.sqrt(sq_sum / count))
    n_fit_lights = len(fit.record.get("fitted_lights", range(len(fit.light_sampling))))
    memory = int(model.memory_bytes(fit.height, fit.width, len(fit.view_sampling), n_fit_lights))
    fit_hash = fit.record.get("data_hash")
    return {
        "model": fit.model_id,
        "label": model.label,
        "options": fit.options,
        "data": btf.name,
        "lights": label,
        "n_lights_scored": int(len(li)),
        "mean_abs_luminance_error": abs_sum / count,
        "rmse": rmse,
        "psnr": None if rmse == 0 else float(20.0 * np.log10(PSNR_PEAK / rmse)),
        "psnr_peak": PSNR_PEAK,
        "p99_abs_luminance_error": tail.value(),
        "max_abs_luminance_error": max_err,
        "frac_abs_luminance_error_over_0.1": over / count,
        "view_theta_error": _ring_table(vr_sum, vr_cnt),
        "light_theta_error": _ring_table(lr_sum, lr_cnt),
        "delta_e2000": float(de_sum) / btf.n_views,
        "nan_count": nan_count,
        "memory_bytes": memory,
        "memory_bytes_per_texel": memory / (fit.height * fit.width),
        "data_hash_match": None if fit_hash is None else bool(fit_hash == btf.content_hash),
    }
