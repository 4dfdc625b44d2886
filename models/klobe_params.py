"""``klobe``'s internal parametrisation: residual, analytic Jacobian, bounds and the pinned form.

The model (:mod:`btfbench.models.klobe`, paper eq. 1) stores per field and texel ``lobes [k, 4]`` = (a, b, c, n)
and evaluates ``sum_i max(a_i lx + b_i ly + c_i lz, 0) ** n_i`` (:func:`klobe_luminance`; light ``l`` a unit
vector in the tangent frame, z = normal, pointing away from the surface), overflow-safe: ``exp(n log(dot))``
with the exponent clipped to :data:`MAX_LOG` and 0 where ``dot <= 0``.

The Levenberg-Marquardt fit (:mod:`btfbench.models.klobe_fit`) works in a better conditioned parametrisation
per lobe, ``(p, q, h, n)``::

    lobe(l) = exp(g + n log(u . l)),   u = (p, q, 1) / sqrt(1 + p^2 + q^2),   g = h + n kappa

i.e. peak value ``s = exp(g)`` along the unit axis ``u`` (smooth at the normal, any axis in the open upper
hemisphere), on the field normalised by its maximum over the fitted lights, and ``h`` the log of the lobe's
value ``s cos(d / 2)^n`` half a light spacing ``d`` off its axis (``kappa = -log cos(d / 2)``,
:func:`peak_kappa`; ``kappa = 0``: ``h = g``).  The pinned form is ``(a, b, c) = u * (s * scale) ** (1/n)``
(:func:`internal_to_pinned`).  The Jacobian is analytic (:func:`lobe_jacobian`).

Bounds (:func:`bounds`), so that a lobe cannot blow up between the fitted lights:

* ``|p|, |q| <= 20`` (an axis up to 87 deg from the normal);
* **peak**: ``h`` in [-30, log(peak_max)]: a lobe's value half the mean light spacing off its axis is at most
  ``peak_max`` (default :data:`PEAK_MAX` = 1.1) times the field's largest fitted sample
  (``peak_reference="half_spacing"``; ``"axis"`` bounds the peak itself).  Lights lie about ``d / 2`` from a
  lobe's axis, so the lobe cannot rise far above what the samples around it show: a broad lobe 1.11x the
  brightest sample (n = 1, Bonn sampling), a lobe at the exponent bound 2.2x (``cos(d / 2)^n = 1/2`` there);
* **exponent**: ``n`` in [:data:`N_MIN`, :func:`lobe_exponent_bound`]: at most
  :func:`btfbench.models.lafortune_terms.exponent_bound` of the fitted lights (the largest exponent whose full width
  at half maximum is at least the mean nearest-neighbour light spacing; 84 for the Bonn sampling), never above
  :data:`N_MAX`.  A klobe lobe is ``s cos(angle)^n``, the lobe shape that bound is derived for.

:data:`LEGACY_BOUNDS` (``peak_max = exp(4)`` on the axis, ``exponent_max = 256``) gives the wider bounds.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.transfer import to_device
from btfbench.models.klobe_spec import N_MIN, PEAK_MAX, PEAK_REFERENCES
from btfbench.models.lafortune_terms import exponent_bound
from btfbench.models.lobes import MAX_LOG

__all__ = ["klobe_luminance", "lobe_residual", "lobe_jacobian", "internal_to_pinned", "bounds", "lobes_used",
           "lobe_exponent_bound", "peak_kappa", "N_MIN", "N_MAX", "G_MIN", "MAX_LOG", "PQ_MAX", "PEAK_MAX",
           "LEGACY_BOUNDS", "NULL_PEAK"]

#: Largest lobe exponent whatever the light sampling (:func:`lobe_exponent_bound` is usually lower).
N_MAX = 256.0
#: Lower bound of the third internal parameter (``h``, or ``g``: log value on the normalised field); a null
#: lobe sits there.  The upper bound is ``log(peak_max)``.
G_MIN = -30.0
#: The wider bounds (a peak up to e^4 ~ 55x the field maximum on the axis, exponents up to 256): pass them as
#: ``KLobe(..., **LEGACY_BOUNDS)`` to measure against.
LEGACY_BOUNDS = {"peak_max": float(np.exp(4.0)), "exponent_max": 256.0, "peak_reference": "axis"}
PQ_MAX = 20.0
#: A lobe whose peak is below this fraction of the field's largest lobe peak counts as unused
#: (:func:`lobes_used`); null lobes have e^-30.
NULL_PEAK = 1e-6
_DOT_MIN = 1e-6
_NULL_LOBE = (0.0, 0.0, G_MIN, 1.0)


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


def _unpack(shared):
    """``shared`` is ``lights [L, 3]`` (``kappa = 0``: the third parameter is ``g``) or ``(lights, kappa)``."""
    if isinstance(shared, (tuple, list)):
        return shared[0], shared[1]
    return shared, 0.0


def _lobe_values(theta, shared):
    """Per-lobe values ``[L, k, *batch]`` and the pieces of their derivatives, ``theta`` ``[4k, *batch]`` =
    (p, q, h, n) x k with ``g = h + n kappa`` (``shared`` = ``lights`` or ``(lights, kappa)``, see
    :func:`lobe_residual`); trailing batch dimensions broadcast (the batched LM passes ``[4k, B]``).  The
    returned ``log_dot`` is ``log(dot) + kappa``."""
    lights, kappa = _unpack(shared)
    t = theta.reshape((-1, 4) + theta.shape[1:])
    p, q, h, n = t[:, 0], t[:, 1], t[:, 2], t[:, 3]  # [k, *batch]
    expand = (slice(None), None) + (None,) * (theta.ndim - 1)
    lx, ly, lz = lights[:, 0][expand], lights[:, 1][expand], lights[:, 2][expand]  # [L, 1, 1...]
    inv_r = jax.lax.rsqrt(1.0 + p * p + q * q)
    dot = (lx * p + ly * q + lz) * inv_r  # [L, k, *batch]
    positive = dot > 0
    dot_c = jnp.maximum(dot, _DOT_MIN)
    log_dot = jnp.log(dot_c) + kappa
    value = jnp.where(positive, jnp.exp(jnp.clip(h + n * log_dot, -87.0, MAX_LOG)), 0.0)
    return value, dot, dot_c, log_dot, p, q, n, inv_r, lx, ly


def lobe_residual(theta, y, shared):
    """Residual ``[L, *batch]`` = model - data of normalised fields ``y`` ``[L, *batch]``, ``theta``
    ``[4k, *batch]`` (one field: no batch dimensions).

    ``shared``: the lights ``[L, 3]`` (theta = (p, q, g, n) per lobe), or ``(lights, kappa)``: theta = (p, q, h, n)
    with ``h = g - n kappa`` the log of the lobe's value at the angle ``acos(exp(-kappa))`` off its axis (the
    parametrisation of the half-spacing peak bound, module docstring)."""
    value = _lobe_values(theta, shared)[0]
    return jnp.sum(value, axis=1) - y


def lobe_jacobian(theta, y, shared):
    """Analytic ``d residual / d theta`` ``[L, 4k, *batch]`` of :func:`lobe_residual`.

    ``d/dh = f``, ``d/dn = f (log(dot) + kappa)``, ``d/dp = f n / dot * (lx - dot p / r) / r`` (same for q with
    ly), with ``r = sqrt(1 + p^2 + q^2)`` (``kappa = 0``: h = g).
    """
    value, dot, dot_c, log_dot, p, q, n, inv_r, lx, ly = _lobe_values(theta, shared)
    d_dot = value * n / dot_c
    d_p = d_dot * (lx - dot * p * inv_r) * inv_r
    d_q = d_dot * (ly - dot * q * inv_r) * inv_r
    g_col = value
    n_col = value * log_dot
    # Columns in parameter order (p, q, h, n) per lobe, stacked once (no reshape: XLA can slice it back).
    cols = [c[:, i] for i in range(value.shape[1]) for c in (d_p, d_q, g_col, n_col)]
    return jnp.stack(cols, axis=1)


def _axis_to_pq(direction):
    """``(p, q)`` ``[B, 2]`` of unit axes ``[B, 3]`` (z pushed to >= 1/PQ_MAX so the axis is representable)."""
    z = jnp.maximum(direction[:, 2], 1.0 / PQ_MAX)
    return jnp.clip(direction[:, :2] / z[:, None], -PQ_MAX, PQ_MAX)


def lobe_exponent_bound(lights) -> float:
    """Largest klobe exponent the light sampling ``lights [L, 3]`` (the fitted lights) resolves:
    :func:`btfbench.models.lafortune.exponent_bound` (FWHM of ``cos(angle)^n`` >= the mean nearest-neighbour
    light spacing; a klobe lobe has exactly that shape), within ``[N_MIN, N_MAX]``."""
    return float(min(N_MAX, max(N_MIN, exponent_bound(lights))))


class _Limits(NamedTuple):
    """What bounds a fit: ``peak_max`` and ``n_max`` of :func:`bounds`, ``kappa`` of :func:`lobe_residual`."""

    peak_max: float
    n_max: float
    kappa: float


def peak_kappa(lights, peak_reference: str = "half_spacing") -> float:
    """``kappa = -log cos(d / 2)`` of the mean nearest-neighbour spacing ``d`` of ``lights [L, 3]``
    (``"half_spacing"``; from :func:`btfbench.models.lafortune.exponent_bound`, whose ``n`` has
    ``cos(d / 2)^n = 1/2``: ``kappa = ln 2 / n``), or 0 (``"axis"``: the bound is on the peak itself)."""
    if peak_reference not in PEAK_REFERENCES:
        raise ValueError(f"peak_reference must be one of {PEAK_REFERENCES}, got {peak_reference!r}")
    return float(np.log(2.0) / exponent_bound(lights)) if peak_reference == "half_spacing" else 0.0


def bounds(k: int, peak_max: float = PEAK_MAX, n_max: float = N_MAX):
    """Box bounds ``(lower [4k], upper [4k])`` of the internal parameters ``(p, q, h, n)`` per lobe:
    ``|p|, |q| <= PQ_MAX``, ``G_MIN <= h <= log(peak_max)``, ``N_MIN <= n <= n_max`` (module docstring; ``h``
    is ``g`` when ``kappa = 0``)."""
    g_max = float(np.log(peak_max))
    lower = np.tile(np.array([-PQ_MAX, -PQ_MAX, G_MIN, N_MIN], np.float32), k)
    upper = np.tile(np.array([PQ_MAX, PQ_MAX, g_max, n_max], np.float32), k)
    return to_device(lower), to_device(upper)


def _model(theta, lights, kappa=0.0):
    """Normalised model ``[B, L]`` of internal ``theta [B, 4k]`` at ``lights [L, 3]``."""
    shared = (lights, jnp.asarray(kappa, jnp.float32))
    return jax.vmap(lambda t: jnp.sum(_lobe_values(t, shared)[0], axis=-1))(theta)


def _pad_null(theta, k: int):
    """``theta [B, 4j]`` with ``k - j`` null lobes appended -> ``[B, 4k]``."""
    missing = k - theta.shape[1] // 4
    if missing <= 0:
        return theta
    null = jnp.broadcast_to(jnp.tile(jnp.asarray(_NULL_LOBE, theta.dtype), missing), (theta.shape[0], 4 * missing))
    return jnp.concatenate([theta, null], axis=-1)


def _null_where(theta, null):
    """``theta [B, 4j]`` with the rows ``null [B]`` (dark fields, padded rows) replaced by null lobes: on an
    all-zero field that start is stationary, so the LM is done with it before its first step."""
    nulls = jnp.tile(jnp.asarray(_NULL_LOBE, theta.dtype), theta.shape[1] // 4)
    return jnp.where(null[:, None], nulls, theta)


def _inside(lobe, kappa, h_cap):
    """New-lobe starts ``[B, 4j]`` given as ``(p, q, g, n)`` -> internal ``(p, q, h, n)``, ``h = g - n kappa``
    at most ``h_cap`` = ``log(START_PEAK * peak_max)`` (see :data:`START_PEAK`)."""
    t = lobe.reshape(lobe.shape[0], -1, 4)
    h = jnp.minimum(t[..., 2] - t[..., 3] * kappa, h_cap)
    return t.at[..., 2].set(h).reshape(lobe.shape)


def internal_to_pinned(theta, scale, kappa: float = 0.0):
    """Pinned ``(a, b, c, n)`` ``[B, k, 4]`` from internal ``theta`` ``[B, 4k]`` = ``(p, q, h, n)`` per lobe of
    fields normalised by ``scale`` ``[B]``: ``(a, b, c) = u * exp((g + log scale) / n)`` with ``g = h + n kappa``
    (exponent clipped to :data:`MAX_LOG`; ``kappa = 0``: the third parameter is ``g``)."""
    t = theta.reshape(theta.shape[0], -1, 4)
    p, q, n = t[..., 0], t[..., 1], t[..., 3]
    g = t[..., 2] + n * kappa
    axis = jnp.stack([p, q, jnp.ones_like(p)], axis=-1) * jax.lax.rsqrt(1.0 + p * p + q * q)[..., None]
    length = jnp.exp(jnp.minimum((g + jnp.log(scale)[:, None]) / n, MAX_LOG))
    return jnp.concatenate([axis * length[..., None], n[..., None]], axis=-1)


def lobes_used(lobes) -> np.ndarray:
    """Lobes in use per field: pinned ``lobes [..., k, 4]`` -> ``[...]`` int, counting the lobes whose peak
    ``|(a, b, c)|^n`` is at least :data:`NULL_PEAK` x the field's largest lobe peak (0 for a dark field's
    all-zero lobes).  Null lobes (a stage that did not improve, a k not chosen by ``select="cv"``) have e^-30."""
    lobes = np.asarray(lobes, np.float64)
    length = np.linalg.norm(lobes[..., :3], axis=-1)
    with np.errstate(divide="ignore"):
        log_peak = lobes[..., 3] * np.log(length)  # -inf for a zero lobe
    top = np.max(log_peak, axis=-1, keepdims=True)
    used = np.isfinite(log_peak) & (log_peak >= top + np.log(NULL_PEAK))
    return used.sum(axis=-1).astype(np.int64)
