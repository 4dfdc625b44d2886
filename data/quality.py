"""Photometric outlier images: captures whose light failed (misfire, occluded lamp, exposure error).

A real dome or gantry capture sometimes holds an image that is much darker than its light direction implies:
RealRTI's item7 ``image31.jpg`` has 0.32x the brightness its neighbours predict, item12 ``image10.jpg`` 0.30x.
Such an image is not reflectance data; a model fitted to it (or scored on it) measures the failure, not the
material.  The test used here is deliberately one-sided and coarse:

* per view ``v``, the mean luminance ``m[l]`` of each image over all texels is modelled as a smooth function of
  the light direction: a biquadratic in the light's tangent-plane coordinates ``(l_x, l_y)`` (the PTM basis of
  Malzbender et al. 2001, here on image means), fitted robustly (iteratively reweighted least squares with
  Tukey's biweight, scale from the median absolute deviation, 4.685 sigma tuning constant);
* an image is an outlier when it is darker than the fit by more than ``ratio`` (0.5: half the predicted light)
  **and** its robust z-score is below ``-z`` (6).

Only darkening is flagged.  Brighter-than-predicted images are what specular highlights produce (a coin or a
metal statue under a near-zenith light is 3-5x brighter than the smooth fit on RealRTI item9/item10), which is
reflectance the models should keep; self-shadowing dims a part of an image, rarely half of its mean.  On the
seven RTI captures in ``../shared/data`` the two images above are the only ones flagged; the other images'
lowest z-score is -3.8 (item2 at 16 px; -3.5 at 48 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from btfbench.data.colour import luminance

__all__ = ["Outliers", "photometric_outliers", "OUTLIER_RATIO", "OUTLIER_Z"]

#: An outlier image is darker than the smooth fit by at least this factor ...
OUTLIER_RATIO = 0.5
#: ... and its robust z-score (residual / (1.4826 MAD)) is below minus this.
OUTLIER_Z = 6.0
_TUKEY_C = 4.685
_IRLS_ITERATIONS = 30


@dataclass(frozen=True)
class Outliers:
    """Result of :func:`photometric_outliers`.

    ``mask``: ``[V, L]`` bool, True for an outlier image (view ``v`` lit from light ``l``).
    ``ratio``: ``[V, L]`` measured mean luminance / robust-fit prediction.
    ``z``: ``[V, L]`` robust z-score of the residual.
    """

    mask: np.ndarray
    ratio: np.ndarray
    z: np.ndarray

    def lights(self, view: int = 0) -> np.ndarray:
        """Indices ``[K]`` of the outlier lights of one view."""
        return np.flatnonzero(self.mask[view])


def _basis(vectors: np.ndarray) -> np.ndarray:
    """Biquadratic basis ``[L, 6]`` in the tangent-plane coordinates of unit light vectors ``[L, 3]``."""
    u, w = vectors[:, 0], vectors[:, 1]
    return np.stack([u * u, w * w, u * w, u, w, np.ones_like(u)], axis=-1)


def _robust_fit(basis: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, float]:
    """Tukey-biweight IRLS of ``values [L] ~ basis [L, 6] @ c``; returns (prediction ``[L]``, robust scale)."""
    weights = np.ones_like(values)
    prediction, scale = np.zeros_like(values), 0.0
    for _ in range(_IRLS_ITERATIONS):
        root = np.sqrt(weights)
        coef = np.linalg.lstsq(basis * root[:, None], values * root, rcond=None)[0]
        prediction = basis @ coef
        residual = values - prediction
        scale = 1.4826 * float(np.median(np.abs(residual)))
        if scale <= 1e-12 * max(1.0, float(np.abs(values).max())):
            break
        u = residual / (_TUKEY_C * scale)
        weights = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
    return prediction, scale


def photometric_outliers(btf, ratio: float = OUTLIER_RATIO, z: float = OUTLIER_Z) -> Outliers:
    """Flag images much darker than their light direction predicts (see the module docstring).

    ``btf``: a :class:`btfbench.data.container.BTF` with ``data [V, L, H, W, 3]``; lights in the tangent frame
    (z = normal).  Needs at least 12 lights per view (twice the six basis functions) to flag anything; with
    fewer, or with a degenerate fit, nothing is flagged.  Non-finite samples are ignored in the image means.
    """
    n_views, n_lights = btf.n_views, btf.n_lights
    mask = np.zeros((n_views, n_lights), dtype=bool)
    ratios = np.ones((n_views, n_lights))
    scores = np.zeros((n_views, n_lights))
    if n_lights < 12:
        return Outliers(mask, ratios, scores)
    basis = _basis(np.asarray(btf.light_sampling.vectors, dtype=np.float64))
    for v in range(n_views):
        lum = luminance(btf.reflectance_field(v)).reshape(n_lights, -1).astype(np.float64)  # [L, H*W]
        means = np.array([row[np.isfinite(row)].mean() if np.isfinite(row).any() else np.nan for row in lum])
        finite = np.isfinite(means)
        if finite.sum() < 12:
            continue
        prediction, scale = _robust_fit(basis[finite], means[finite])
        if scale <= 0.0:
            continue
        r = np.ones(n_lights)
        zs = np.zeros(n_lights)
        with np.errstate(divide="ignore", invalid="ignore"):
            r[finite] = np.where(prediction > 0, means[finite] / prediction, 1.0)
        zs[finite] = (means[finite] - prediction) / scale
        ratios[v], scores[v] = r, zs
        mask[v] = finite & (r < ratio) & (zs < -z)
    return Outliers(mask, ratios, scores)
