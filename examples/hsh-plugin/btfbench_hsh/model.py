"""``hsh``: hemispherical harmonics per view and texel (Gautron, Krivanek, Pattanaik, Bouatouch, EGSR 2004).

Per reflectance field RF_v and texel, the luminance at light ``l = (x, y, z)`` (tangent frame, z = normal,
pointing away from the surface) is ``sum_i c_i H_i(l)`` over the first ``order**2`` shifted associated Legendre
functions on the hemisphere.  With ``z = cos(theta)`` the ``cos(m phi)`` / ``sin(m phi)`` factors are written in
``x, y`` so that no division by ``sin(theta)`` remains:

    s = sqrt(z / (1 + z)),  t = z / (1 + z)
    H0 = 1/sqrt(2 pi)                    H1 = sqrt(6/pi) y s           H2 = sqrt(3/(2 pi)) (2z - 1)
    H3 = sqrt(6/pi) x s                  H4 = sqrt(30/pi) 2 x y t      H5 = sqrt(30/pi) y (2z - 1) s
    H6 = sqrt(5/(2 pi)) (6z^2 - 6z + 1)  H7 = sqrt(30/pi) x (2z - 1) s  H8 = sqrt(30/pi) (x^2 - y^2) t

``params["coeffs"]`` ``[V, H, W, order**2]``.  The fit is linear least squares with one pseudo-inverse per light
set, as for PTM.  The model's facts (id, citation, options, hook) are its spec's (:data:`btfbench_hsh.SPEC`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from btfbench.models.base import Model
from btfbench.models.spec import ModelSpec

from btfbench_hsh import SPEC

__all__ = ["HSH", "hsh_basis"]

#: Relative singular-value cut-off of the pseudo-inverse.
RCOND = 1e-10


def hsh_basis(lights, order: int):
    """The first ``order**2`` (4 or 9) HSH functions ``[..., order**2]`` of light vectors ``[..., 3]`` (numpy or jax);
    lights below the horizon are clamped to it (z >= 0)."""
    xp = jnp if isinstance(lights, jnp.ndarray) else np
    x, y, z = lights[..., 0], lights[..., 1], xp.clip(lights[..., 2], 0.0, 1.0)
    t = z / (1.0 + z)
    s = xp.sqrt(t)
    c1 = 2.0 * z - 1.0
    funcs = [xp.full_like(z, 1.0 / np.sqrt(2 * np.pi)), np.sqrt(6 / np.pi) * y * s,
             np.sqrt(3 / (2 * np.pi)) * c1, np.sqrt(6 / np.pi) * x * s]
    if order == 3:
        k = np.sqrt(30 / np.pi)
        funcs += [k * 2.0 * x * y * t, k * y * c1 * s, np.sqrt(5 / (2 * np.pi)) * (6 * z * z - 6 * z + 1),
                  k * x * c1 * s, k * (x * x - y * y) * t]
    return xp.stack(funcs, axis=-1)


@dataclass(frozen=True)
class HSH(Model):
    """Hemispherical harmonics of order 2 (4 coefficients) or 3 (9) per view and texel."""

    order: int = 3

    spec: ClassVar[ModelSpec] = SPEC
    #: The GLSL hook the shared shader includes for this model (shipped as package data).
    glsl_hook: ClassVar[Path] = SPEC.shader

    def __post_init__(self):
        if self.order not in (2, 3):
            raise ValueError(f"hsh order must be 2 or 3, got {self.order}")

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"coeffs": (self.order ** 2,)}

    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` at ``light [..., 3]`` (``view`` unused): ``coeffs . H(light)``."""
        light = jnp.asarray(light, dtype=jnp.float32)
        return hsh_basis(light, self.order) @ jnp.asarray(params["coeffs"], dtype=jnp.float32)

    def fit_chunk(self, lum, views, lights, options):
        """``coeffs = pinv(H(lights)) @ lum[v]`` for ``lum [V, L, N]``; returns ``coeffs [V, N, order**2]``, stats."""
        lum = np.asarray(lum, dtype=np.float64)
        n_views, _, n = lum.shape
        design = hsh_basis(np.asarray(lights, dtype=np.float64), self.order)  # [L, K]
        pinv = np.linalg.pinv(design, rcond=RCOND)
        coeffs = np.einsum("kl,vln->vnk", pinv, lum)
        resid = np.einsum("lk,vnk->vln", design, coeffs) - lum
        finite = np.isfinite(coeffs).all(axis=-1)
        stats = {"converged": finite, "iterations": np.ones((n_views, n), np.int32),
                 "loss": np.mean(resid * resid, axis=1), "fallback": ~finite}
        return {"coeffs": coeffs.astype(np.float32)}, stats
