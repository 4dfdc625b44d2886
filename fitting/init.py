"""Principal-direction initialisation of lobe models (Meseth, Mueller, Klein 2003, section 4: "initialised
from principal directions found with a high-pass filter").

All functions work on a batch of reflectance fields ``y`` ``[B, L]`` sampled at unit light directions
``lights`` ``[L, 3]`` (tangent frame, z = normal, pointing away from the surface); jax, pure, no Python
branching on data, so they run inside ``jit``/``vmap`` and never raise for a bad field.

The filter, exactly:

* **Low-pass** (:func:`lowpass_matrix`): a normalised Gaussian neighbourhood average over the light hemisphere,
  ``low_j = sum_k W_jk y_k`` with ``W_jk ∝ exp(-angle(l_j, l_k)^2 / (2 sigma^2))``, ``sigma = 20 deg``
  (:data:`LOWPASS_SIGMA_DEG`; on the UBO2003 sampling, whose rings are 15 deg apart, that averages over the
  first ring of neighbours), rows summing to 1.
* **High-pass** (:func:`highpass`): ``high = y - low``: positive where the field has a peak narrower than the
  low-pass kernel (specular lobes, bright facets), near zero on smooth (diffuse) parts.
* **Principal directions** (:func:`principal_directions`): the ``k`` largest high-pass values, greedily, each
  chosen light suppressing all lights within :data:`SEPARATION_DEG` (25 deg) of it (non-maximum suppression by
  angle), so two lobes never start on the same peak.  Each direction is refined to the centroid of the light
  directions within :data:`REFINE_DEG` weighted by the positive high-pass squared (sub-sample accuracy).
* **Exponent from the peak width** (:func:`peak_exponent`): a lobe ``s cos(angle)^n`` has
  ``y_k / y_peak = cos(angle_k)^n``; ``n`` is the mean of ``log(y_k / y_peak) / log(cos angle_k)`` over the
  lights within :data:`WIDTH_DEG` (30 deg) of the peak with ``y_k > 0.02 y_peak``, clipped to ``[1, 100]``.
* **Scale from the peak value**: the field value at the peak (the model stores it as ``log s``).
* **Broad lobe** (:func:`cosine_direction`): the direction of the first-order (linear) least-squares fit
  ``y ~ c0 + c . l`` -- the axis of the field's smooth part, used for the broad (diffuse-like) lobe.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["LOWPASS_SIGMA_DEG", "SEPARATION_DEG", "REFINE_DEG", "WIDTH_DEG", "angles_deg", "lowpass_matrix",
           "highpass", "principal_directions", "peak_exponent", "cosine_direction"]

LOWPASS_SIGMA_DEG = 20.0
SEPARATION_DEG = 25.0
REFINE_DEG = 12.0
WIDTH_DEG = 30.0


def angles_deg(a, b) -> np.ndarray:
    """Angles in degrees between unit vectors ``a [..., 3]`` and ``b [..., 3]`` (numpy)."""
    return np.rad2deg(np.arccos(np.clip(np.sum(np.asarray(a) * np.asarray(b), axis=-1), -1.0, 1.0)))


def lowpass_matrix(lights, sigma_deg: float = LOWPASS_SIGMA_DEG) -> np.ndarray:
    """Row-normalised Gaussian neighbourhood-average matrix ``W`` ``[L, L]`` (float32) over the lights."""
    lights = np.asarray(lights, dtype=np.float64)
    ang = angles_deg(lights[:, None, :], lights[None, :, :])
    w = np.exp(-0.5 * (ang / sigma_deg) ** 2)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def highpass(y, lowpass):
    """High-pass ``y - y W^T`` of fields ``y`` ``[B, L]`` with the low-pass matrix ``W`` ``[L, L]``."""
    return y - y @ jnp.asarray(lowpass).T


def principal_directions(score, lights, k: int, separation_deg: float = SEPARATION_DEG,
                         refine_deg: float = REFINE_DEG):
    """``k`` separated peaks of ``score`` ``[B, L]`` (usually :func:`highpass` of the field).

    Returns ``(directions [B, k, 3] unit vectors, index [B, k] int, value [B, k] = score at the peak)``.
    Greedy non-maximum suppression by angle: after a light is chosen every light within ``separation_deg`` is
    excluded.  When fewer than ``k`` lights remain the last found peak is repeated (value ``-inf``).
    """
    lights = jnp.asarray(lights, dtype=jnp.float32)
    cos_sep = float(np.cos(np.deg2rad(separation_deg)))
    cos_ref = float(np.cos(np.deg2rad(refine_deg)))
    near = lights @ lights.T  # [L, L] cosines
    remaining = jnp.asarray(score, dtype=jnp.float32)
    dirs, idxs, vals = [], [], []
    positive = jnp.maximum(jnp.asarray(score, jnp.float32), 0.0)
    for _ in range(k):
        j = jnp.argmax(remaining, axis=-1)  # [B]
        vals.append(jnp.take_along_axis(remaining, j[:, None], axis=-1)[:, 0])
        idxs.append(j)
        close = near[j] >= cos_ref  # [B, L]
        weight = jnp.where(close, positive * positive, 0.0)
        centroid = weight @ lights + 1e-12 * lights[j]
        dirs.append(centroid / jnp.linalg.norm(centroid, axis=-1, keepdims=True))
        remaining = jnp.where(near[j] >= cos_sep, -jnp.inf, remaining)
    return jnp.stack(dirs, axis=1), jnp.stack(idxs, axis=1), jnp.stack(vals, axis=1)


def peak_exponent(y, lights, direction, peak_value, width_deg: float = WIDTH_DEG, n_min: float = 1.0,
                  n_max: float = 100.0):
    """Exponent ``n`` ``[B]`` of a ``cos^n`` lobe with axis ``direction`` ``[B, 3]`` and peak ``peak_value`` ``[B]``
    from the fall-off of ``y`` ``[B, L]`` around it (see the module docstring); ``n_min`` when undetermined."""
    lights = jnp.asarray(lights, dtype=jnp.float32)
    cos_a = direction @ lights.T  # [B, L]
    peak = jnp.maximum(peak_value, 1e-30)[:, None]
    ratio = y / peak
    use = (cos_a >= np.cos(np.deg2rad(width_deg))) & (cos_a < 0.9995) & (ratio > 0.02) & (ratio < 0.999)
    est = jnp.log(jnp.clip(ratio, 1e-6, 1.0)) / jnp.log(jnp.clip(cos_a, 1e-6, 0.9995))
    count = jnp.sum(use, axis=-1)
    n = jnp.sum(jnp.where(use, est, 0.0), axis=-1) / jnp.maximum(count, 1)
    return jnp.clip(jnp.where(count > 0, n, n_min), n_min, n_max)


def cosine_direction(y, lights, min_z: float = 0.2):
    """Axis ``[B, 3]`` of the linear fit ``y ~ c0 + c . l`` over the lights (the field's smooth, cosine-like
    part), pushed into the upper hemisphere (``z >= min_z`` after normalisation); the normal when ``c = 0``."""
    lights = jnp.asarray(lights, dtype=jnp.float32)
    design = jnp.concatenate([jnp.ones((lights.shape[0], 1), jnp.float32), lights], axis=1)  # [L, 4]
    pinv = jnp.linalg.pinv(design)  # [4, L]
    c = (y @ pinv.T)[:, 1:]
    c = c + jnp.asarray([0.0, 0.0, 1e-12], jnp.float32)
    c = c / jnp.linalg.norm(c, axis=-1, keepdims=True)
    z = jnp.maximum(c[:, 2], min_z)
    xy = c[:, :2] * jnp.sqrt((1.0 - z * z) / jnp.maximum(jnp.sum(c[:, :2] ** 2, axis=-1), 1e-24))[:, None]
    return jnp.concatenate([xy, z[:, None]], axis=-1)
