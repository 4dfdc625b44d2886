"""``klobe``: the paper's non-linear reflectance-field model (Meseth, Mueller, Klein 2003, eq. 1).

Per view v (reflectance field RF_v) and texel x, luminance at light l (tangent frame, z = normal, l pointing
away from the surface)::

    RF_v(x, l) ~ sum_{i=1..k} max(a_i lx + b_i ly + c_i lz, 0) ** n_i

Pinned layout: ``params["lobes"]`` ``[V, H, W, k, 4]`` = (a, b, c, n) per lobe.  Evaluation is overflow-safe:
``exp(n log(dot))`` with the exponent clipped to :data:`MAX_LOG` and 0 where ``dot <= 0``.

Fitting (per field and texel, by Levenberg-Marquardt through :func:`btfbench.fitting.solvers.lm.solve_batched`)
uses a better conditioned internal parametrisation per lobe, ``(p, q, g, n)``:

    lobe(l) = exp(g + n log(u . l)),   u = (p, q, 1) / sqrt(1 + p^2 + q^2)

i.e. peak value ``s = exp(g)`` along the unit axis ``u`` (smooth at the normal, any axis in the open upper
hemisphere), on the field normalised by its maximum.  The pinned form is ``(a, b, c) = u * (s * scale) ** (1/n)``.
Bounds: ``|p|, |q| <= 20`` (axis up to 87 deg from the normal), ``g`` in [-30, 4], ``n`` in [:data:`N_MIN`,
:data:`N_MAX`].  The Jacobian is analytic (:func:`lobe_jacobian`).

Initialisation and the "more lobes never fit worse" guarantee (:func:`fit_fields`), staged:

1. one lobe, from two candidates fitted side by side, the better kept: the broad lobe on the axis of the field's
   low-pass (linear) part, and the lobe on the strongest high-pass principal direction (see
   :mod:`btfbench.fitting.init` for the exact filter), exponent from the peak width, scale from the peak value;
2. stage j = 2..k starts from the stage j-1 solution plus a lobe on the strongest high-pass peak of the residual
   (scale = residual peak value, exponent from its width), and LM refines all lobes jointly; if the result is
   worse than stage j-1 (LM is monotone from its start, but the start can be worse), stage j-1 plus a null lobe
   (peak value ``e^-30`` of the field maximum) is kept.

So the loss of k+1 lobes is never above the loss of k lobes on the same field (up to the null lobe, < 1e-12
relative).  Dark fields (max <= :data:`btfbench.data.chunks.DARK_LUMINANCE`) get null lobes ``(0, 0, 0, 1)`` and
loss 0; fields with non-finite samples get null lobes with ``fallback = True`` and loss
:data:`btfbench.fitting.solvers.lm.LOSS_NONFINITE`; neither disturbs the others.

LM settings arrive resolved (:func:`btfbench.fitting.driver.resolved_fit_options` fills ``"auto"`` / ``None``
from :data:`LM_DEFAULTS`); the model never resolves them itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.data.chunks import DARK_LUMINANCE
from btfbench.fitting import init as pinit
from btfbench.fitting.solvers.lm import LOSS_NONFINITE, solve_batched
from btfbench.fitting.options import LMOptions

from btfbench.models.base import Model
from btfbench.models.lobes import MAX_LOG
from btfbench.models.registry import register

__all__ = ["KLobe", "klobe_luminance", "lobe_residual", "lobe_jacobian", "fit_fields", "internal_to_pinned",
           "initial_theta", "bounds",
           "N_MIN", "N_MAX", "MAX_LOG"]

N_MIN = 0.25
N_MAX = 256.0
G_MIN, G_MAX = -30.0, 4.0
PQ_MAX = 20.0
_DOT_MIN = 1e-6
_NULL_LOBE = (0.0, 0.0, G_MIN, 1.0)
#: klobe's LM preferences (``KLobe.lm_defaults``): the batched backend (benchmarks/bench_fit.py: several times
#: vmapped jaxopt's rate at the same loss), a relative tolerance of 1e-4 and an initial damping of 1e-4 (the
#: principal-direction start is close: less damping means fewer iterations).  On the benchmark's fields tol 1e-4
#: instead of 1e-6 cut the mean iterations from 21.6 to 11.4 for a 0.1 % higher median RMSE.
LM_DEFAULTS = {"solver": "batched", "tol": 1e-4, "damping": 1e-4}
#: Largest batch handed to one solve_batched call; smaller chunks are padded to a power of two, so only a few
#: shapes are ever compiled.
MAX_BATCH = 8192


def klobe_luminance(lobes, light):
    """Eq. 1 in the pinned form: ``lobes`` ``[..., k, 4]`` = (a, b, c, n), ``light`` ``[..., 3]`` -> ``[...]``.

    ``max(dot, 0) ** n`` computed as ``exp(n log dot)`` (exponent clipped to :data:`MAX_LOG`), 0 for ``dot <= 0``.
    """
    lobes = jnp.asarray(lobes, dtype=jnp.float32)
    light = jnp.asarray(light, dtype=jnp.float32)
    dot = jnp.sum(light[..., None, :] * lobes[..., :3], axis=-1)  # [..., k]
    positive = dot > 0
    logs = lobes[..., 3] * jnp.log(jnp.where(positive, dot, 1.0))
    return jnp.sum(jnp.where(positive, jnp.exp(jnp.minimum(logs, MAX_LOG)), 0.0), axis=-1)


@register
@dataclass(frozen=True)
class KLobe(Model):
    """Sum of ``lobes`` cosine-power lobes per reflectance field and texel (paper eq. 1)."""

    lobes: int = 2

    id: ClassVar[str] = "klobe"
    per_view: ClassVar[bool] = True
    lm_defaults: ClassVar[dict] = LM_DEFAULTS
    citation: ClassVar[str] = ("J. Meseth, G. Mueller, R. Klein, 'Preserving Realism in Real-Time Rendering of "
                               "Bidirectional Texture Functions', OpenSG Symposium 2003, eq. 1")

    def __post_init__(self):
        if not 1 <= int(self.lobes) <= 4:
            raise ValueError(f"klobe needs 1..4 lobes, got {self.lobes}")

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"lobes": (int(self.lobes), 4)}

    def evaluate(self, params: dict, light, view=None):
        """Luminance ``[...]`` at ``light`` ``[..., 3]`` from ``params["lobes"]`` ``[k, 4]`` (``view`` unused)."""
        return klobe_luminance(params["lobes"], light)

    def gpu_defines(self, n_lights: int) -> dict:
        """Hook ``models/klobe.glsl``: ``LOBES``; texels = the lobes' (a, b, c, n), one RGBA group per lobe."""
        return {"LOBES": int(self.lobes)}

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Lobes near the normal (``c`` ~ 0.8, exponents 1..20); smooth: lobe ``i`` on the mirror-ish axis of
        each view, scaled ``0.9 - 0.3 i``, exponent ``(4 + 8 i) (1 + base)``."""
        k = int(self.lobes)
        views = np.asarray(views, np.float64)
        v_n, h, w = len(views), height, width
        p = np.zeros((v_n, h, w, k, 4), np.float32)
        if smooth_base is not None:
            base = smooth_base
            for i in range(k):
                axis = np.array([-views[:, 0], -views[:, 1], views[:, 2] + 1.0]).T * (0.9 - 0.3 * i)
                p[:, :, :, i, :3] = axis[:, None, None, :] + 0.1 * (views[:, None, None, :] * 0.0
                                                                    + base[None, :, :, None])
                p[:, :, :, i, 3] = (4.0 + 8.0 * i) * (1 + base[None])
        else:
            p[..., :3] = rng.normal(0.0, 0.3, (v_n, h, w, k, 3))
            p[..., 2] += 0.8
            p[..., 3] = rng.uniform(1.0, 20.0, (v_n, h, w, k))
        return {"lobes": p}

    def fit_chunk(self, lum, views, lights, options):
        """Fit every field of ``N`` texels: ``lum`` ``[V, L, N]`` -> ``lobes`` ``[V, N, k, 4]``, stats ``[V, N]``."""
        lum = np.asarray(lum, dtype=np.float32)
        n_views, n_lights, n = lum.shape
        fields = lum.transpose(0, 2, 1).reshape(n_views * n, n_lights)
        lobes, stats = fit_fields(fields, lights, int(self.lobes), options.lm)
        params = {"lobes": lobes.reshape(n_views, n, int(self.lobes), 4)}
        return params, {k: v.reshape(n_views, n) for k, v in stats.items()}


# --- internal parametrisation: residual and analytic Jacobian ----------------------------------------------------


def _lobe_values(theta, lights):
    """Per-lobe values ``[L, k, *batch]`` and the pieces of their derivatives, ``theta`` ``[4k, *batch]`` =
    (p, q, g, n) x k; trailing batch dimensions broadcast (the batched LM passes ``[4k, B]``)."""
    t = theta.reshape((-1, 4) + theta.shape[1:])
    p, q, g, n = t[:, 0], t[:, 1], t[:, 2], t[:, 3]  # [k, *batch]
    expand = (slice(None), None) + (None,) * (theta.ndim - 1)
    lx, ly, lz = lights[:, 0][expand], lights[:, 1][expand], lights[:, 2][expand]  # [L, 1, 1...]
    inv_r = jax.lax.rsqrt(1.0 + p * p + q * q)
    dot = (lx * p + ly * q + lz) * inv_r  # [L, k, *batch]
    positive = dot > 0
    dot_c = jnp.maximum(dot, _DOT_MIN)
    log_dot = jnp.log(dot_c)
    value = jnp.where(positive, jnp.exp(jnp.clip(g + n * log_dot, -87.0, MAX_LOG)), 0.0)
    return value, dot, dot_c, log_dot, p, q, n, inv_r, lx, ly


def lobe_residual(theta, y, lights):
    """Residual ``[L, *batch]`` = model - data of normalised fields ``y`` ``[L, *batch]`` at ``lights``
    ``[L, 3]``, ``theta`` ``[4k, *batch]`` (one field: no batch dimensions)."""
    value = _lobe_values(theta, lights)[0]
    return jnp.sum(value, axis=1) - y


def lobe_jacobian(theta, y, lights):
    """Analytic ``d residual / d theta`` ``[L, 4k, *batch]`` of :func:`lobe_residual`.

    ``d/dg = f``, ``d/dn = f log(dot)``, ``d/dp = f n / dot * (lx - dot p / r) / r`` (same for q with ly), with
    ``r = sqrt(1 + p^2 + q^2)``.
    """
    value, dot, dot_c, log_dot, p, q, n, inv_r, lx, ly = _lobe_values(theta, lights)
    d_dot = value * n / dot_c
    d_p = d_dot * (lx - dot * p * inv_r) * inv_r
    d_q = d_dot * (ly - dot * q * inv_r) * inv_r
    g_col = value
    n_col = value * log_dot
    # Columns in parameter order (p, q, g, n) per lobe, stacked once (no reshape: XLA can slice it back).
    cols = [c[:, i] for i in range(value.shape[1]) for c in (d_p, d_q, g_col, n_col)]
    return jnp.stack(cols, axis=1)


def _axis_to_pq(direction):
    """``(p, q)`` ``[B, 2]`` of unit axes ``[B, 3]`` (z pushed to >= 1/PQ_MAX so the axis is representable)."""
    z = jnp.maximum(direction[:, 2], 1.0 / PQ_MAX)
    return jnp.clip(direction[:, :2] / z[:, None], -PQ_MAX, PQ_MAX)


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


def bounds(k: int):
    """Box bounds ``(lower [4k], upper [4k])`` of the internal parameters (module docstring)."""
    lower = np.tile(np.array([-PQ_MAX, -PQ_MAX, G_MIN, N_MIN], np.float32), k)
    upper = np.tile(np.array([PQ_MAX, PQ_MAX, G_MAX, N_MAX], np.float32), k)
    return jnp.asarray(lower), jnp.asarray(upper)


def _solve(theta0, fields, lights, options):
    k = theta0.shape[1] // 4
    lower, upper = bounds(k)
    return solve_batched(lobe_residual, theta0, fields, options, jacobian_fn=lobe_jacobian, lower=lower,
                         upper=upper, shared=lights, broadcasting=True)


def _model(theta, lights):
    return jax.vmap(lambda t: jnp.sum(_lobe_values(t, lights)[0], axis=-1))(theta)


def _fit_normalised(fields, lights, k, options, lowpass, init):
    """Staged (or, ``init="fixed"``, single) fit of normalised fields ``[B, L]``; internal theta ``[B, 4k]``."""
    b = fields.shape[0]
    if init == "fixed":
        # A data-independent guess: all lobes at the normal, exponents 1, 10, 20, 30, equal peaks.
        guess = np.concatenate([[0.0, 0.0, np.log(0.5 / k), 1.0 + 10.0 * i] for i in range(k)]).astype(np.float32)
        result = _solve(jnp.broadcast_to(jnp.asarray(guess), (b, 4 * k)), fields, lights, options)
        return result.params, result.loss, result.converged, result.iterations, result.fallback
    high = pinit.highpass(fields, lowpass)
    candidates = jnp.concatenate([_broad_lobe(fields, lights), _new_lobe(fields, lights, high)], axis=0)
    result = _solve(candidates, jnp.concatenate([fields, fields], axis=0), lights, options)
    first_better = result.loss[:b] <= result.loss[b:]
    theta = jnp.where(first_better[:, None], result.params[:b], result.params[b:])
    loss = jnp.where(first_better, result.loss[:b], result.loss[b:])
    converged = jnp.where(first_better, result.converged[:b], result.converged[b:])
    iterations = jnp.maximum(result.iterations[:b], result.iterations[b:])
    fallback = result.fallback[:b] & result.fallback[b:]
    for _ in range(2, k + 1):
        unexplained = fields - _model(theta, lights)
        lobe = _new_lobe(unexplained, lights, pinit.highpass(unexplained, lowpass))
        stage = _solve(jnp.concatenate([theta, lobe], axis=-1), fields, lights, options)
        null = jnp.broadcast_to(jnp.asarray(_NULL_LOBE, theta.dtype), (b, 4))
        keep_new = stage.loss <= loss
        theta = jnp.where(keep_new[:, None], stage.params, jnp.concatenate([theta, null], axis=-1))
        converged = jnp.where(keep_new, stage.converged, converged)
        loss = jnp.minimum(stage.loss, loss)
        iterations = iterations + stage.iterations
        fallback = fallback | stage.fallback
    return theta, loss, converged, iterations, fallback


def internal_to_pinned(theta, scale):
    """Pinned ``(a, b, c, n)`` ``[B, k, 4]`` from internal ``theta`` ``[B, 4k]`` of fields normalised by
    ``scale`` ``[B]``: ``(a, b, c) = u * exp((g + log scale) / n)`` (exponent clipped to :data:`MAX_LOG`)."""
    t = theta.reshape(theta.shape[0], -1, 4)
    p, q, g, n = t[..., 0], t[..., 1], t[..., 2], t[..., 3]
    axis = jnp.stack([p, q, jnp.ones_like(p)], axis=-1) * jax.lax.rsqrt(1.0 + p * p + q * q)[..., None]
    length = jnp.exp(jnp.minimum((g + jnp.log(scale)[:, None]) / n, MAX_LOG))
    return jnp.concatenate([axis * length[..., None], n[..., None]], axis=-1)


def fit_fields(fields, lights, k: int, options: LMOptions, init: str = "principal"):
    """Fit k lobes to reflectance fields ``fields`` ``[B, L]`` (luminance) at ``lights`` ``[L, 3]``.

    ``init``: ``"principal"`` (the staged principal-direction initialisation of the module docstring) or
    ``"fixed"`` (a data-independent guess, for comparison).  Returns ``(lobes [B, k, 4] float32 pinned
    (a, b, c, n), stats)`` with stats ``converged``, ``iterations``, ``loss`` (mean squared luminance residual of
    the pinned parameters), ``fallback`` -> ``[B]`` numpy arrays.

    ``options`` must be resolved LM settings (no ``"auto"`` / ``None``; the seam raises ``ValueError``
    otherwise): ``btfbench.fitting.driver.resolved_fit_options(KLobe(k), FitOptions(lm=...)).lm``, or
    ``LMOptions.resolved(**LM_DEFAULTS)`` for klobe's preferences.  Fields whose maximum is at most
    :data:`btfbench.data.chunks.DARK_LUMINANCE` are dark (null lobes, not fitted).
    """
    fields = np.asarray(fields, dtype=np.float32)
    lights = np.asarray(lights, dtype=np.float32)
    n_fields = fields.shape[0]
    lowpass = pinit.lowpass_matrix(lights)
    batch = min(MAX_BATCH, max(64, 1 << int(np.ceil(np.log2(max(n_fields, 1))))))
    out_lobes = np.empty((n_fields, k, 4), np.float32)
    out = {"converged": np.empty(n_fields, bool), "iterations": np.empty(n_fields, np.int32),
           "loss": np.empty(n_fields, np.float32), "fallback": np.empty(n_fields, bool)}
    for start in range(0, n_fields, batch):
        part = fields[start:start + batch]
        m = part.shape[0]
        if m < batch:
            part = np.concatenate([part, np.zeros((batch - m, part.shape[1]), np.float32)], axis=0)
        lobes, stats = _fit_batch(jnp.asarray(part), jnp.asarray(lights), k, options, jnp.asarray(lowpass), init)
        out_lobes[start:start + m] = np.asarray(lobes)[:m]
        for name, value in stats.items():
            out[name][start:start + m] = np.asarray(value)[:m]
    return out_lobes, out


def _fit_batch(fields, lights, k, options, lowpass, init):
    # Not jitted as a whole: each LM solve is, and staying outside jit lets the batched backend compact its
    # active set between rounds (it needs concrete convergence flags).
    bad = ~jnp.all(jnp.isfinite(fields), axis=-1)
    clean = jnp.where(bad[:, None], 0.0, fields)
    scale = jnp.max(clean, axis=-1)
    dark = scale <= DARK_LUMINANCE
    scale = jnp.where(dark, 1.0, scale)
    normalised = clean / scale[:, None]
    theta, _, converged, iterations, fallback = _fit_normalised(normalised, lights, k, options, lowpass, init)
    lobes = internal_to_pinned(theta, scale)
    null = dark | bad
    lobes = jnp.where(null[:, None, None], jnp.asarray([0.0, 0.0, 0.0, 1.0], lobes.dtype), lobes)
    lobes = jnp.where(jnp.isfinite(lobes), lobes, 0.0)
    residual = klobe_luminance(lobes[:, None], lights[None]) - clean
    loss = jnp.where(bad, LOSS_NONFINITE, jnp.mean(residual * residual, axis=-1))
    stats = {"converged": (converged | dark) & ~bad, "iterations": jnp.where(null, 0, iterations),
             "loss": loss, "fallback": (fallback & ~dark) | bad}
    return lobes, stats
