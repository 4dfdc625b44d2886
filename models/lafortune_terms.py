"""``lafortune``'s terms: the lobe sum, its residual and analytic Jacobian, the exponent bound, and the merged
sample rows the fit runs on (:mod:`btfbench.models.lafortune` holds the model and its fit).

Per texel ``x = (rho_d, rho_s,1, Cx,1, Cy,1, Cz,1, n_1, ...)`` (``1 + 5k`` floats) and the per-sample direction
products ``q = l * v`` (``[M, 3]``, tangent frame, z = normal, l and v pointing away from the surface)::

    value(q) = rho_d + sum_i rho_s,i * max(Cx,i qx + Cy,i qy + Cz,i qz, 0) ^ n_i

``max(s, 0)^n`` is 0 for ``s <= 0`` and ``exp(min(n log s, MAX_LOG))`` otherwise.  Residual and Jacobian are
weighted by the cosine weights of the samples and broadcast over a trailing batch axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.transfer import to_device
from btfbench.models.buckets import MIN_ROW_CHUNKS, RESIDUAL_CHUNK, row_bucket
from btfbench.models.lobes import MAX_LOG

__all__ = ["lafortune_value", "lafortune_residual", "lafortune_jacobian", "direction_products", "cosine_weights",
           "exponent_bound", "merge_equal_samples", "pad_rows", "coarse_rows", "N_MAX"]

#: Upper bound of the lobe exponents whatever the sampling (:func:`exponent_bound` is usually lower).
N_MAX = 512.0


def _expand(x, a):
    """``a [M, ...]`` with singleton axes appended so that it broadcasts against ``x [P, ...]``'s batch axes."""
    return a.reshape(a.shape + (1,) * (x.ndim - 1))


def _lobe_terms(x, q, i):
    """Lobe ``i`` of ``x [1 + 5k, *batch]`` at ``q [M, 3]``: ``(rho_s, n, s, positive, log s, s^n)``, the last
    four ``[M, *batch]``."""
    rho_s, cx, cy, cz, n = (x[1 + 5 * i + j] for j in range(5))
    s = _expand(x, q[:, 0]) * cx + _expand(x, q[:, 1]) * cy + _expand(x, q[:, 2]) * cz
    pos = s > 0
    log_s = jnp.log(jnp.where(pos, s, 1.0))
    pn = jnp.where(pos, jnp.exp(jnp.minimum(n * log_s, MAX_LOG)), 0.0)
    return rho_s, n, s, pos, log_s, pn


def _unpack(shared):
    """``shared`` is ``q [M, 3]`` or ``(q, w)`` with per-sample weights ``w [M]`` (the light cosines)."""
    if isinstance(shared, (tuple, list)):
        return shared[0], shared[1]
    return shared, None


def lafortune_value(x, shared):
    """``Y`` at the ``M`` direction pairs: ``x [1 + 5k]`` (rho_d, then (rho_s, Cx, Cy, Cz, n) per lobe) or
    ``[1 + 5k, B]`` (a trailing batch axis); ``shared`` = ``q [M, 3]`` (:func:`direction_products`) or
    ``(q, w)`` with the cosine weights ``w [M]`` (:func:`cosine_weights`) -> ``[M]`` / ``[M, B]``."""
    q, w = _unpack(shared)
    k = (x.shape[0] - 1) // 5
    y = x[0] + jnp.zeros(q.shape[:1] + x.shape[1:], x.dtype)
    for i in range(k):
        rho_s, _, _, _, _, pn = _lobe_terms(x, q, i)
        y = y + rho_s * pn
    return y if w is None else _expand(x, w) * y


def lafortune_residual(x, lum, shared):
    """Residual ``Y(x) - lum`` ``[M]`` (or ``[M, B]``) of one texel (of ``B`` texels): ``lum [M]`` / ``[M, B]``,
    ``shared`` as in :func:`lafortune_value` (the same for all texels)."""
    return lafortune_value(x, shared) - lum


def lafortune_jacobian(x, lum, shared):
    """Analytic Jacobian ``[M, 1 + 5k]`` (or ``[M, 1 + 5k, B]``) of :func:`lafortune_residual`.

    With ``c = w`` (the cosine weight, 1 without): d/d rho_d = c;  d/d rho_s = c p^n;
    d/dC = c rho_s n p^(n-1) q;  d/dn = c rho_s p^n log p   (p = s > 0, else 0).
    """
    q, w = _unpack(shared)
    k = (x.shape[0] - 1) // 5
    weight = jnp.ones(q.shape[:1], x.dtype) if w is None else w
    c = _expand(x, weight)
    cols = [jnp.broadcast_to(c, q.shape[:1] + x.shape[1:])]
    for i in range(k):
        rho_s, n, s, pos, log_s, pn = _lobe_terms(x, q, i)
        # n p^(n-1) = n p^n / p: formed from the capped p^n, zero where the lobe is clamped.
        dpow = c * rho_s * jnp.where(pos, n * pn / jnp.where(pos, s, 1.0), 0.0)
        cols += [c * pn, dpow * _expand(x, q[:, 0]), dpow * _expand(x, q[:, 1]), dpow * _expand(x, q[:, 2]),
                 c * rho_s * pn * log_s]
    return jnp.stack(cols, axis=1)


def direction_products(views, lights) -> np.ndarray:
    """``q [V * L, 3] = (lx vx, ly vy, lz vz)`` for every (view, light) pair, view-major like ``lum [V, L]``."""
    v = np.asarray(views, np.float64)[:, None, :]
    lt = np.asarray(lights, np.float64)[None, :, :]
    return (v * lt).reshape(-1, 3)


def cosine_weights(n_views: int, lights) -> np.ndarray:
    """``w [V * L] = max(lz, 0)`` for every (view, light) pair, view-major like :func:`direction_products`."""
    lz = np.maximum(np.asarray(lights, np.float64)[:, 2], 0.0)
    return np.tile(lz, int(n_views))


def exponent_bound(lights) -> float:
    """Largest lobe exponent the light sampling ``lights [L, 3]`` resolves (at most :data:`N_MAX`).

    A lobe ``cos(a)^n`` falls to half its peak at ``a = acos(2^(-1/n))``; its full width at half maximum is
    allowed down to the mean angle ``d`` between a light and its nearest neighbour, so ``n <= ln(1/2) /
    ln(cos(d / 2))`` (80 for the 15-degree Bonn sampling).  Fewer than two lights: :data:`N_MAX`.
    """
    dirs = np.asarray(lights, np.float64).reshape(-1, 3)
    if len(dirs) < 2:
        return N_MAX
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    cos = np.clip(dirs @ dirs.T, -1.0, 1.0)
    np.fill_diagonal(cos, -1.0)
    spacing = float(np.mean(np.arccos(cos.max(axis=1))))
    if spacing <= 0:
        return N_MAX
    return float(min(N_MAX, np.log(0.5) / np.log(np.cos(spacing / 2))))


def _clamped_pow(s, n):
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(s > 0, np.exp(np.minimum(n * np.log(np.where(s > 0, s, 1.0)), MAX_LOG)), 0.0)


def merge_equal_samples(lum_m, q, weights):
    """Samples with the same direction product merged into one row, an exact reduction of the least squares.

    The model depends on a sample only through ``q = l * v`` (elementwise, so ``q(v, l) = q(l, v)``) and its
    weight ``w``: the samples ``m`` of a group ``g`` of equal ``q`` contribute ``sum_m (w_m f - y_m)^2 =
    (W f - Y)^2 + c`` with ``W = sqrt(sum w_m^2)``, ``Y = sum w_m y_m / W`` and ``c = sum y_m^2 - Y^2``, which does
    not depend on the parameters.  ``q`` is grouped by its float32 value, the value the LM evaluates the model
    at, so the merge is exact in the solver's arithmetic: on the Bonn sampling (views and lights the same 81
    directions) the 6561 samples become 1528 groups for the synthetic materials' float32 directions and 1463 for
    the float64 ones of ``btfbench.data.directions.ubo2003()``, since ``(v, l)``, ``(l, v)`` and their mirror
    images in the tangent plane have the same product (grouped by float64 values, the mirror images differed in
    the last bits: 3105 groups, twice the rows to solve).  The constants of all groups go into one more row (``q = 0``, ``W = 0``, ``Y =
    -sqrt(sum c)``: residual ``sqrt(sum c)``, Jacobian 0), so that the LM's cost -- and its relative tests -- are
    those of all samples.

    ``lum_m [M, N]``, ``q [M, 3]``, ``weights [M]`` -> ``(lum [G + 1, N], q [G + 1, 3], W [G + 1])``: the sum of
    squared residuals over the ``G + 1`` rows equals the one over the ``M`` samples.
    """
    lum_m = np.asarray(lum_m, np.float64)
    w = np.asarray(weights, np.float64)
    _, first, group = np.unique(np.asarray(q, np.float32), axis=0, return_index=True, return_inverse=True)
    group = group.reshape(-1)
    order = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[order], np.arange(len(first)))
    weight = np.sqrt(np.add.reduceat(w[order] ** 2, starts))  # [G]
    wy = np.add.reduceat(w[order, None] * lum_m[order], starts, axis=0)  # [G, N]
    lum_g = wy / np.where(weight > 0, weight, 1.0)[:, None]
    const = np.maximum(np.einsum("mn,mn->n", lum_m, lum_m) - np.einsum("gn,gn->n", lum_g, lum_g), 0.0)
    return (np.concatenate([lum_g, -np.sqrt(const)[None]]), np.concatenate([np.asarray(q, np.float64)[first],
            np.zeros((1, 3))]), np.concatenate([weight, [0.0]]))


def pad_rows(lum_g, q_g, w_g, min_chunks: int = MIN_ROW_CHUNKS, chunk: int = RESIDUAL_CHUNK):
    """Merged rows (:func:`merge_equal_samples`: ``lum [G, N]``, ``q [G, 3]``, ``w [G]``) padded to
    :func:`row_bucket` with rows of weight 0 and value 0 (residual and Jacobian exactly 0):
    ``(lum_t [N, R] float32 (texel-major), q [R, 3], w [R])``."""
    extra = row_bucket(len(q_g), min_chunks, chunk) - len(q_g)
    lum_t = np.zeros((lum_g.shape[1], len(q_g) + extra), np.float32)
    lum_t[:, :len(q_g)] = np.asarray(lum_g, np.float64).T
    return (lum_t, np.concatenate([np.asarray(q_g, np.float64), np.zeros((extra, 3))]),
            np.concatenate([np.asarray(w_g, np.float64), np.zeros(extra)]))


def coarse_rows(n_views: int, n_lights: int, stride: int = 4) -> np.ndarray:
    """Indices ``[~V L / stride]`` of the view-major samples ``m = v L + l`` with ``(v + l) % stride == 0``: a
    diagonal pattern in which every view and every light keeps about ``1 / stride`` of its samples."""
    v, l = np.divmod(np.arange(int(n_views) * int(n_lights)), int(n_lights))
    return np.flatnonzero((v + l) % int(stride) == 0)


@jax.jit
def _losses_jit(x, lum, q, w):
    r = lafortune_value(x.T, (q, w)) - lum.T  # [M, B]
    return jnp.mean(r * r, axis=0)


def _losses(x_all, lum_t, q, w, block: int = 512) -> np.ndarray:
    """Mean squared residual ``[S, N]`` of every candidate ``x_all [S, N, P]`` on all samples of ``lum_t [N, M]``
    (non-finite -> inf), in blocks of ``block`` problems (one compiled shape per block size)."""
    s_count, n, n_params = x_all.shape
    x = x_all.reshape(-1, n_params)
    out = np.empty(len(x))
    qj, wj = to_device(q, jnp.float32), to_device(w, jnp.float32)
    size = min(block, len(x))
    for b0 in range(0, len(x), size):
        b1 = min(len(x), b0 + size)
        idx = np.arange(b0, b1) % n  # candidate row -> texel
        pad = size - (b1 - b0)
        xb = np.pad(x[b0:b1], ((0, pad), (0, 0)), mode="edge")
        db = np.pad(lum_t[idx], ((0, pad), (0, 0)), mode="edge")
        out[b0:b1] = np.asarray(_losses_jit(to_device(xb, jnp.float32), to_device(db), qj, wj))[: b1 - b0]
    return np.where(np.isfinite(out), out, np.inf).reshape(s_count, n)
