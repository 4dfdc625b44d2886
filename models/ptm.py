"""``ptm``: Polynomial Texture Maps (Malzbender, Gelb, Wolters 2001), one polynomial per view and texel.

Per reflectance field RF_v and texel, with ``(u, v) = (lx, ly)`` the light direction projected onto the
tangent plane (tangent frame, z = normal, light pointing away from the surface), the paper's biquadratic
(``order = 2``, the default):

    L(u, v) = a0 u^2 + a1 v^2 + a2 u v + a3 u + a4 v + a5

``params["coeffs"]`` ``[V, H, W, 6]`` = (a0..a5), the pinned layout also produced by the ``.ptm`` loader
(:mod:`btfbench.data.io.ptm`).  ``order`` (1 .. 4) is the size knob: every monomial ``u^i v^j`` with
``i + j <= order``, ``(order + 1)(order + 2) / 2`` coefficients, highest degree first; within a degree ``d``
the pure powers ``u^d, v^d``, then ``u^(d-1) v, ..., u v^(d-1)`` (:func:`ptm_basis`), so order 2 is the
layout above and every order ends with ``(u, v, 1)``.  The fit is linear least squares: the design matrix depends only on the field's light
set, so one pseudo-inverse (SVD, minimum-norm for rank-deficient light sets, e.g. all lights on one line) is
shared by every texel of the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from btfbench.models.base import Model
from btfbench.models.ptm_spec import SPEC, ptm_exponents, ptm_terms, term_count
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec

__all__ = ["PTM", "ptm_basis", "ptm_exponents", "RCOND"]

#: Relative singular-value cut-off of the pseudo-inverse (numpy's default for float64 would keep noise).
RCOND = 1e-10


def ptm_basis(lights, order: int = 2):
    """Polynomial basis ``[..., (order + 1)(order + 2) / 2]`` of light vectors ``[..., 3]`` (numpy or jax); order
    2: (u^2, v^2, uv, u, v, 1)."""
    xp = jnp if isinstance(lights, jnp.ndarray) else np
    return xp.stack(ptm_terms(lights[..., 0], lights[..., 1], order), axis=-1)


@register
@dataclass(frozen=True)
class PTM(Model):
    """Polynomial texture map per view (a polynomial of degree ``order`` in the projected light direction)."""

    spec: ClassVar[ModelSpec] = SPEC
    order: int = 2

    def __post_init__(self):
        SPEC.check({"order": self.order})

    @property
    def label(self) -> str:
        """``ptm`` for the paper's biquadratic, ``ptm(order=N)`` otherwise."""
        return "ptm" if int(self.order) == 2 else f"ptm(order={int(self.order)})"

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"coeffs": (term_count(self.order),)}

    def gpu_defines(self, n_lights: int) -> dict:
        return {"PTM_ORDER": int(self.order)}

    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` at ``light [..., 3]``: ``coeffs . ptm_basis(light, order)`` (``view`` unused)."""
        light = jnp.asarray(light, dtype=jnp.float32)
        return ptm_basis(light, self.order) @ jnp.asarray(params["coeffs"], dtype=jnp.float32)

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Coefficients ~ N(0, 0.2), constant term + 0.5; smooth: a fixed gently peaked polynomial (the order-2
        terms; higher ones small, lower orders keep their own terms) plus ``0.1 base`` and a small
        view-dependent term.  (GPU layout: the default, ``coeffs`` in order.)"""
        views = np.asarray(views, np.float64)
        v_n, h, w, n = len(views), height, width, term_count(self.order)
        if smooth_base is not None:
            peaked = {(2, 0): -0.2, (0, 2): -0.2, (1, 1): 0.05, (1, 0): 0.1, (0, 1): 0.05, (0, 0): 0.5}
            a = np.array([peaked.get(e, 0.02) for e in ptm_exponents(self.order)])
            wiggle = views[:, None, None, :] * 0.0 + smooth_base[None, :, :, None]
            p = a + 0.1 * wiggle[..., :1] + 0.05 * views[:, None, None, :1]
            return {"coeffs": np.broadcast_to(p, (v_n, h, w, n)).astype(np.float32).copy()}
        p = rng.normal(0.0, 0.2, (v_n, h, w, n)).astype(np.float32)
        p[..., -1] += 0.5
        return {"coeffs": p}

    def fit_chunk(self, lum, views, lights, options):
        """Least squares per texel, one pseudo-inverse for the light set: ``coeffs = pinv(A) @ lum[v]``.

        ``lum`` ``[V, L, N]``; returns ``coeffs`` ``[V, N, P]`` (``P`` = :func:`term_count` of the order) and stats
        ``[V, N]`` (loss = mean squared residual).  The light set is the same in every view here, so the
        pseudo-inverse is computed once.
        """
        lum = np.asarray(lum, dtype=np.float64)
        n_views, _, n = lum.shape
        design = ptm_basis(np.asarray(lights, dtype=np.float64), self.order)  # [L, P]
        pinv = np.linalg.pinv(design, rcond=RCOND)  # [P, L]; SVD: minimum-norm when rank-deficient
        coeffs = np.einsum("pl,vln->vnp", pinv, lum)
        resid = np.einsum("lp,vnp->vln", design, coeffs) - lum
        loss = np.mean(resid * resid, axis=1)
        finite = np.isfinite(coeffs).all(axis=-1)
        stats = {"converged": finite, "iterations": np.ones((n_views, n), np.int32), "loss": loss,
                 "fallback": ~finite}
        return {"coeffs": coeffs.astype(np.float32)}, stats
