"""Box bounds for the LM backends that have none, and the stopping test they share.

Box bounds ``lower <= x <= upper`` (``-inf``/``inf`` for free coordinates): jaxopt and optimistix have none, so
their backends reparametrise (MINUIT's transforms: ``x = lo + (hi - lo) (1 + sin z) / 2`` for two-sided bounds,
``x = lo - 1 + sqrt(z^2 + 1)`` / ``x = hi + 1 - sqrt(z^2 + 1)`` for one-sided ones, chain rule applied to the
Jacobian); the batched backend (:mod:`btfbench.fitting.solvers.batched_lm`) projects (clips) and fixes
coordinates whose bound is active.

:func:`_step_converged` is the Madsen-Nielsen stopping test used by the jaxopt and the batched backends.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__: list[str] = []


def _to_x(z, lo, hi):
    """Bounded ``x`` from unbounded ``z`` (MINUIT transforms), elementwise; returns ``(x, dx/dz)``."""
    has_lo, has_hi = jnp.isfinite(lo), jnp.isfinite(hi)
    lo_f = jnp.where(has_lo, lo, 0.0)
    hi_f = jnp.where(has_hi, hi, 0.0)
    half = 0.5 * (hi_f - lo_f)
    x_two = lo_f + half * (1.0 + jnp.sin(z))
    d_two = half * jnp.cos(z)
    root = jnp.sqrt(z * z + 1.0)
    x_lo = lo_f - 1.0 + root
    x_hi = hi_f + 1.0 - root
    d_one = z / root
    x = jnp.where(has_lo & has_hi, x_two, jnp.where(has_lo, x_lo, jnp.where(has_hi, x_hi, z)))
    dxdz = jnp.where(has_lo & has_hi, d_two, jnp.where(has_lo, d_one, jnp.where(has_hi, -d_one, 1.0)))
    return x, dxdz


def _to_z(x, lo, hi):
    """Inverse of :func:`_to_x` (``x`` already inside the bounds)."""
    has_lo, has_hi = jnp.isfinite(lo), jnp.isfinite(hi)
    lo_f = jnp.where(has_lo, lo, 0.0)
    hi_f = jnp.where(has_hi, hi, 0.0)
    span = jnp.where(has_lo & has_hi, hi_f - lo_f, 1.0)
    z_two = jnp.arcsin(jnp.clip(2.0 * (x - lo_f) / span - 1.0, -1.0, 1.0))
    z_lo = jnp.sqrt(jnp.maximum(jnp.square(x - lo_f + 1.0) - 1.0, 0.0))
    z_hi = jnp.sqrt(jnp.maximum(jnp.square(hi_f - x + 1.0) - 1.0, 0.0))
    return jnp.where(has_lo & has_hi, z_two, jnp.where(has_lo, z_lo, jnp.where(has_hi, z_hi, x)))


def _z_problem(residual_fn, jacobian_fn, lo, hi):
    """Residual and (analytic or None) Jacobian in the unbounded ``z`` coordinates."""

    def residual_z(z, data_i, shared):
        return residual_fn(_to_x(z, lo, hi)[0], data_i, shared)

    if jacobian_fn is None:
        return residual_z, None

    def jacobian_z(z, data_i, shared):
        x, dxdz = _to_x(z, lo, hi)
        return jacobian_fn(x, data_i, shared) * dxdz[None, :]

    return residual_z, jacobian_z


def _step_converged(delta, x, grad, tol, axis=-1):
    """Madsen-Nielsen stopping test: ``||delta||_2 <= tol (||x||_2 + tol)`` or ``||grad||_inf <= tol``, norms
    over the parameter ``axis``."""
    small_step = jnp.linalg.norm(delta, axis=axis) <= tol * (jnp.linalg.norm(x, axis=axis) + tol)
    small_grad = jnp.max(jnp.abs(grad), axis=axis) <= tol
    return small_step | small_grad
