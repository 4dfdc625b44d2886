"""Measurements behind the paper's section 4.1 (BTF asymmetry) and the beyond-the-paper studies.

All functions take a :class:`btfbench.data.container.BTF` (``[V, L, H, W, 3]``, linear RGB, tangent frame z = normal)
and return plain numbers or small arrays, so that tables, figures and the report are built from them.
"""

from __future__ import annotations

import numpy as np

from btfbench.data.colour import luminance

__all__ = [
    "energy_series",
    "ring_discontinuity",
    "biquadratic_slice_error",
    "pareto_front",
]


def energy_series(btf, y: int, x: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Figure 3 series for texel ``(y, x)``.

    ``E_l[j] = sum_v Y(v, l_j)`` (energy of light field LF_l at the texel) and ``E_v[i] = sum_l Y(v_i, l)``
    (energy of reflectance field RF_v).  Both ``[81]`` for Bonn data; identical for a reciprocal BRDF
    with ``M_l = M_v``.
    """
    y_texel = luminance(btf.texel_brdf(y, x))  # [V, L]
    return y_texel.sum(axis=0), y_texel.sum(axis=1)


def ring_discontinuity(series: np.ndarray, sampling) -> float:
    """Mean absolute difference between azimuthal neighbours on each ring, relative to the series mean.

    A measure of how discontinuous an energy series is over the hemisphere (higher = more jumps).
    """
    series = np.asarray(series, dtype=np.float64)
    if not sampling.is_ring:
        raise ValueError("ring_discontinuity needs a ring sampling")
    diffs = []
    for start, n in zip(sampling.ring_starts, sampling.ring_counts):
        if n < 2:
            continue
        ring = series[start:start + n]
        diffs.append(np.abs(np.diff(np.concatenate([ring, ring[:1]]))))
    return float(np.mean(np.concatenate(diffs)) / max(np.mean(np.abs(series)), 1e-12))


def _biquadratic_design(dirs: np.ndarray) -> np.ndarray:
    u, v = dirs[:, 0], dirs[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


def biquadratic_slice_error(btf, by: str) -> float:
    """Mean absolute luminance error of a biquadratic (PTM-form) fit per 4D slice.

    ``by="reflectance_field"``: for every view, fit each texel's luminance over the lights with
    ``a0 u^2 + a1 v^2 + a2 uv + a3 u + a4 v + a5`` in the light's tangent components (the paper's choice).
    ``by="light_field"``: for every light, the same polynomial in the view's tangent components.
    Least squares through one pseudo-inverse per slice; the paper's section 4.1 argument is that the
    first is lower on depth-varying materials because light changes are smoother than view changes.
    """
    if by == "reflectance_field":
        basis = np.linalg.pinv(_biquadratic_design(btf.lights))  # [6, L]
        total, count = 0.0, 0
        for v in range(btf.n_views):
            y = luminance(btf.reflectance_field(v)).reshape(btf.n_lights, -1)  # [L, N]
            coeffs = basis @ y
            total += float(np.abs(_biquadratic_design(btf.lights) @ coeffs - y).sum())
            count += y.size
        return total / count
    if by == "light_field":
        design = _biquadratic_design(btf.views)
        basis = np.linalg.pinv(design)  # [6, V]
        total, count = 0.0, 0
        for light in range(btf.n_lights):
            y = luminance(btf.light_field(light)).reshape(btf.n_views, -1)  # [V, N]
            total += float(np.abs(design @ (basis @ y) - y).sum())
            count += y.size
        return total / count
    raise ValueError(f"by must be 'reflectance_field' or 'light_field', got {by!r}")


def pareto_front(cost: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Boolean mask of points not dominated in (cost, error), both minimised."""
    cost = np.asarray(cost, dtype=float)
    error = np.asarray(error, dtype=float)
    keep = np.ones(len(cost), dtype=bool)
    for i in range(len(cost)):
        dominated = (cost <= cost[i]) & (error <= error[i]) & ((cost < cost[i]) | (error < error[i]))
        keep[i] = not dominated.any()
    return keep
