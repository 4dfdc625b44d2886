"""Reflectance data held as a linear low-rank form, so that linear statistics come from the factors.

A :class:`LinearFactors` describes a ``[V, L, H, W, 3]`` array of linear RGB as

    value[v, l, y, x, ch] = sum_j direction[v * L + l, j] * mix[j, ch] * texel[y * W + x, j]

with ``direction [V * L, K]`` (one row per view and light), ``texel [H * W, K]`` (one row per texel, row-major)
and ``mix [K, 3]``.  A UBO2014 file is such a form exactly when its decode is linear in the factor values: a DFMF
file with colour model RGB, YUV, YCoCg (``mix`` holds the colour matrix) or PCA (an extra constant column holds
the mean), an FMF file without dynamic-range reduction; the light cosine (when the file does not include it)
is folded into ``direction``.  The logarithmic colour models and the FMF dynamic-range reduction apply ``exp``
to the factor product, so those files have no such form
(:meth:`btfbench.data.io.ubo2014.UBO2014Array.linear_factors` returns None) and are read as decoded values.

Anything linear in the values is then a small computation on the factors: the luminance of a view is
``(direction_v * (mix @ w_Y)) @ texel^T``, its texel mean and covariance come from the ``K x K`` Gram matrix of
``texel``, and a view decodes as one matrix product :meth:`LinearFactors.view_matrix`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["LinearFactors", "linear_factors"]


@dataclass
class LinearFactors:
    """The factors of a linear low-rank ``[V, L, H, W, 3]`` array (module docstring).

    ``direction(rows)``: rows ``[r]`` (int, ``v * L + l``) -> ``[r, K]``; ``texel(cols)``: texel indices
    ``[c]`` (``y * W + x``; None: all) -> ``[c, K]``; both in ``dtype`` (float32, or float64 for files with
    double factors).  ``mix`` ``[K, 3]`` float64.
    """

    shape: tuple
    mix: np.ndarray
    direction: Callable[[np.ndarray], np.ndarray]
    texel: Callable[[np.ndarray | None], np.ndarray]
    dtype: np.dtype

    @property
    def rank(self) -> int:
        return int(self.mix.shape[0])

    def rows(self, view: int, lights=None) -> np.ndarray:
        """Direction rows ``[L']`` of ``view`` and ``lights`` (indices; None: all)."""
        n_l = self.shape[1]
        lights = np.arange(n_l) if lights is None else np.asarray(lights, dtype=np.int64)
        return int(view) * n_l + lights

    def view_matrix(self, view: int, lights=None, dtype=None) -> np.ndarray:
        """``C [K, L' * 3]`` with ``value[view, lights, y, x, :].reshape(H * W, L' * 3) = texel @ C``: the matrix
        that decodes one view texel-major, light and channel inner (the ``raw`` model's layout)."""
        d = np.asarray(self.direction(self.rows(view, lights)), dtype=np.float64)  # [L', K]
        c = d.T[:, :, None] * self.mix[:, None, :]  # [K, L', 3]
        return c.reshape(self.rank, -1).astype(dtype or self.dtype)


def linear_factors(btf) -> LinearFactors | None:
    """The :class:`LinearFactors` of ``btf``'s data when it has an exact linear low-rank form, else None."""
    get = getattr(btf.data, "linear_factors", None)
    return get() if callable(get) else None
