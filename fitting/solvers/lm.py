"""The one Levenberg-Marquardt seam: batched, jitted non-linear least squares for per-texel fits.

Every model that fits by non-linear least squares (``klobe``, Meseth et al. 2003 eq. 1; ``lafortune``) calls
:func:`solve_batched`.  One call fits ``B`` independent problems (texels, or texel x reflectance field) of the
same size::

    minimise_x  0.5 * sum_m residual_fn(x, data_i, shared)[m] ** 2      for each i in 0..B-1

Backends (``LMOptions.solver``), all behind the same call and result, one module each, imported only when that
backend runs:

* ``"jaxopt"`` -- :mod:`btfbench.fitting.solvers.jaxopt_lm`: ``jaxopt.LevenbergMarquardt`` vmapped over the
  batch (the reference implementation that the tests compare the others against).
* ``"optimistix"`` -- :mod:`btfbench.fitting.solvers.optimistix_lm`: ``optimistix.LevenbergMarquardt``
  (optional), for comparison.
* ``"batched"`` -- :mod:`btfbench.fitting.solvers.batched_lm`: a hand-written LM over the whole batch at once
  (batch-last layout, unrolled Cholesky); called outside ``jit`` with ``compact_every > 0`` it runs in refilled
  lanes (:mod:`btfbench.fitting.solvers.lanes`).

Box bounds: :mod:`btfbench.fitting.solvers.bounds` (MINUIT reparametrisation for jaxopt and optimistix; the
batched backend projects, or reparametrises too with ``bounds="transform"``).

The seam takes *resolved* settings only: ``solver="auto"``, ``tol=None`` or ``damping=None`` (the model's
preference) raise ``ValueError``.  LM settings are resolved in one place,
:func:`btfbench.fitting.driver.resolved_fit_options` (``LMOptions.resolved(**model.lm_defaults)``, then
:data:`btfbench.fitting.options.GENERIC_LM`); direct callers resolve with :meth:`LMOptions.resolved`.

Non-finite results never escape: a problem whose parameters or loss end non-finite (NaN in its data, an
overflow) gets ``x0`` back with ``fallback = True`` and ``converged = False``; its loss is the loss at ``x0`` when
finite, else :data:`LOSS_NONFINITE`.  Each problem is independent, so one bad problem cannot poison another.

Functions passed as ``residual_fn``/``jacobian_fn`` are static arguments of a jitted function: pass module-level
functions (not a fresh lambda per call) so compiled code is reused across chunks.
"""

from __future__ import annotations

import functools
import importlib
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.codegen import fast_compile_jit
from btfbench.fitting.options import LMOptions

__all__ = ["LMResult", "solve_batched", "SOLVERS", "LOSS_NONFINITE", "make_jacobian"]

#: Loss reported for a problem whose loss is not finite even at ``x0`` (e.g. NaN data); flagged ``fallback``.
LOSS_NONFINITE = float(np.finfo(np.float32).max)

SOLVERS = ("jaxopt", "optimistix", "batched")

#: The module of each backend (a ``solve(residual_fn, jacobian_fn, layout, options, x0, data, shared,
#: lower, upper) -> (x, iterations, converged)``, batch first, traced inside :func:`_solve_jit`; ``layout`` is
#: 0 for one-problem functions, 1 for broadcasting ones, ``c >= 2`` for broadcasting ones with normal equations
#: accumulated over chunks of ``c`` residuals; only the batched backend reads it).
_BACKENDS = {
    "jaxopt": "btfbench.fitting.solvers.jaxopt_lm",
    "optimistix": "btfbench.fitting.solvers.optimistix_lm",
    "batched": "btfbench.fitting.solvers.batched_lm",
}
#: The refilled-lanes scheduler of the batched backend (concrete inputs, ``compact_every > 0``).
_LANES = "btfbench.fitting.solvers.lanes"

_UNRESOLVED = ("LM settings must be resolved by btfbench.fitting.driver.resolved_fit_options / "
               "LMOptions.resolved before solving")


class LMResult(NamedTuple):
    """Result of :func:`solve_batched` for ``B`` problems.

    params ``[B, P]``; converged ``[B]`` bool; iterations ``[B]`` int32; loss ``[B]`` float (mean squared
    residual, ``mean_m r_m^2``, at ``params``); fallback ``[B]`` bool (non-finite result replaced by ``x0``).
    """

    params: jax.Array
    converged: jax.Array
    iterations: jax.Array
    loss: jax.Array
    fallback: jax.Array


def make_jacobian(residual_fn: Callable) -> Callable:
    """Forward-mode Jacobian ``J(x, data_i, shared) -> [M, P]`` of ``residual_fn`` with respect to ``x``."""
    return jax.jacfwd(residual_fn, argnums=0)


def _check_options(options: LMOptions) -> None:
    """Refuse unknown backends and unresolved settings (``"auto"`` / ``None``: the model's preference)."""
    if options.solver != "auto" and options.solver not in SOLVERS:
        raise ValueError(f"unknown LM solver {options.solver!r}; known: {SOLVERS}")
    if options.solver == "auto" or options.tol is None or options.damping is None:
        raise ValueError(f"{_UNRESOLVED} (got solver={options.solver!r}, tol={options.tol!r}, "
                         f"damping={options.damping!r})")
    if options.scaling not in ("identity", "marquardt"):
        raise ValueError(f"LMOptions.scaling must be 'identity' or 'marquardt' once resolved, not "
                         f"{options.scaling!r}")
    if options.jacobian not in ("analytic", "forward"):
        raise ValueError(f"LMOptions.jacobian must be 'analytic' or 'forward', not {options.jacobian!r}")
    if options.refill not in ("host", "device"):
        raise ValueError(f"LMOptions.refill must be 'host' or 'device' once resolved, not {options.refill!r}")


def solve_batched(residual_fn: Callable, x0, data, options: LMOptions, jacobian_fn: Callable | None = None,
                  lower=None, upper=None, shared=None, broadcasting: bool = False,
                  residual_chunk: int | None = None, bounds: str = "project",
                  residual_rows: int | None = None) -> LMResult:
    """Solve ``B`` independent non-linear least-squares problems by Levenberg-Marquardt.

    residual_fn(x ``[P]``, data_i, shared) -> r ``[M]`` (jax, pure); ``data_i`` is one problem's slice of
    ``data`` (a pytree whose leaves have leading dimension ``B``); ``shared`` is a pytree common to all problems
    (e.g. the light directions ``[M, 3]``), passed unbatched.
    jacobian_fn(x, data_i, shared) -> J ``[M, P]`` (``dr/dx``), analytic; used when ``options.jacobian ==
    "analytic"``; ``None`` (or ``options.jacobian == "forward"``) means ``jax.jacfwd`` of ``residual_fn``.
    x0 ``[B, P]`` initial guesses (clipped into the bounds first).
    lower, upper: ``[P]`` or ``[B, P]`` box bounds (``None``: unbounded; use ``-inf``/``inf`` per coordinate).
    options: :class:`btfbench.fitting.options.LMOptions` (solver backend, Jacobian, linear solver, max_iter, tol,
    damping), resolved (no ``"auto"`` / ``None``: see the module docstring; else ``ValueError``).
    broadcasting: ``residual_fn`` and ``jacobian_fn`` also accept a trailing batch dimension -- ``x`` ``[P, B]``
    and data leaves ``[..., B]`` give ``r`` ``[M, B]`` and ``J`` ``[M, P, B]`` (``shared`` stays unbatched).
    The batched backend then calls them once on the whole batch in its batch-last layout (XLA vectorises
    across problems); otherwise it vmaps them over the last axis (same result, slower).  The other backends
    always use the one-problem signature.
    residual_chunk: with ``broadcasting``, the batched backend forms ``J^T J`` and ``J^T r`` over chunks of this
    many residuals (a ``lax.scan``, then the remainder) instead of all ``M`` at once, so that a chunk's Jacobian
    ``[c, P, B]`` stays in cache: faster per iteration than one pass for problems with many residuals
    (``lafortune``: ``M = V x L = 6561``).  It requires every leaf of
    ``data`` to have the residual axis right after the batch axis (``[B, M, ...]``) and every leaf of ``shared``
    to have it first (``[M, ...]``), so that rows of data and shared can be sliced together.  ``None``: one pass.
    The other backends ignore it.
    bounds: how the batched backend keeps ``lower <= x <= upper``: ``"project"`` (clip each step and hold a
    coordinate at its bound while its gradient points outward) or ``"transform"`` (LM in the MINUIT coordinates
    of :mod:`btfbench.fitting.solvers.bounds`, as jaxopt and optimistix always do here: a coordinate can come
    back from its bound).  The other backends ignore it.
    residual_rows: with ``residual_chunk``, only the first ``residual_rows`` of the ``M`` residual rows are
    real; the rest are padding whose residual and Jacobian the caller guarantees to be exactly 0 (e.g. rows of
    weight 0).  The batched backend then skips the full chunks after the last real row, with the row count a
    traced value, so one compiled program serves every row count padded to the same ``M`` (Lafortune pads its
    merged rows to a bucket: light and view subsets reuse the full set's programs).  The other backends sum
    the zero rows.  The loss is the mean over the ``residual_rows`` real rows.  ``None``: all ``M`` are real.

    Returns :class:`LMResult`.  Never raises for a bad problem (see the module docstring for the fallback).
    """
    _check_options(options)
    if bounds not in ("project", "transform"):
        raise ValueError(f"bounds must be 'project' or 'transform', not {bounds!r}")
    transform = bounds == "transform" and options.solver == "batched"
    x0 = jnp.asarray(x0)
    if x0.ndim != 2:
        raise ValueError(f"x0 must be [B, P], got shape {x0.shape}")
    dtype = x0.dtype if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.float32
    x0 = x0.astype(dtype)
    n_params = x0.shape[1]
    lower = jnp.full((n_params,), -jnp.inf, dtype) if lower is None else jnp.asarray(lower, dtype)
    upper = jnp.full((n_params,), jnp.inf, dtype) if upper is None else jnp.asarray(upper, dtype)
    lower = jnp.broadcast_to(lower, x0.shape)
    upper = jnp.broadcast_to(upper, x0.shape)
    use_analytic = options.jacobian == "analytic" and jacobian_fn is not None
    jac = jacobian_fn if use_analytic else None
    # The batched backend's static layout: 0 = vmapped one-problem functions, 1 = broadcasting, c >= 2 =
    # broadcasting with normal equations accumulated over chunks of c residuals.
    if residual_chunk is not None and int(residual_chunk) < 2:
        raise ValueError(f"residual_chunk must be >= 2 (or None), got {residual_chunk!r}")
    layout = 0 if not broadcasting else (int(residual_chunk) if residual_chunk else 1)
    row_chunks, n_res = None, None
    if residual_rows is not None:
        if layout < 2:
            raise ValueError("residual_rows needs broadcasting functions and a residual_chunk")
        n_res = int(jax.tree.leaves(data)[0].shape[1])
        if not 1 <= int(residual_rows) <= n_res:
            raise ValueError(f"residual_rows must lie in 1..{n_res} (the rows of data), got {residual_rows!r}")
        if options.solver == "batched":
            row_chunks = jnp.asarray(-(-int(residual_rows) // layout), jnp.int32)
    if options.solver == "batched" and options.compact_every > 0 and not _traced(x0, data, shared, lower, upper):
        lanes = importlib.import_module(_LANES)
        solve_lanes = lanes._solve_lm_device if options.refill == "device" else lanes._solve_lm_compacted
        result = solve_lanes(residual_fn, jac, layout, options, x0, data, shared, lower, upper, transform,
                             row_chunks)
    else:
        backend = importlib.import_module(_BACKENDS[options.solver])
        # The batched backend's one while loop is compiled like its lanes (btfbench.fitting.codegen), so that the
        # two give the same fits up to their schedules; jaxopt and optimistix keep XLA's defaults.
        solve_jit = _solve_jit_fast if options.solver == "batched" else _solve_jit
        result = solve_jit(backend.solve, residual_fn, jac, layout, options, transform, x0, data, shared, lower,
                           upper, row_chunks)
    if n_res is None or int(residual_rows) == n_res:
        return result
    # The losses are means over all n_res rows, the zero padding included: rescaled to the real rows.
    return result._replace(loss=_rescale_loss(result.loss, jnp.asarray(n_res / int(residual_rows), jnp.float32)))


@jax.jit
def _rescale_loss(loss, factor):
    """``loss * factor``, except :data:`LOSS_NONFINITE` (kept as it is)."""
    return jnp.where(loss == LOSS_NONFINITE, loss, loss * factor.astype(loss.dtype))


def _traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5))
def _solve_jit(backend_solve, residual_fn, jacobian_fn, broadcasting, options, transform, x0, data, shared, lower,
               upper, row_chunks=None) -> LMResult:
    """One jitted solve by ``backend_solve`` (a backend module's ``solve``) plus :func:`_finalise`;
    ``transform`` (the batched backend only) selects its reparametrised bounds, ``row_chunks`` (the batched backend
    only) its residual chunks."""
    x0 = jnp.clip(x0, lower, upper)
    extra = {"transform": True} if transform else {}
    if row_chunks is not None:
        extra["row_chunks"] = row_chunks
    x, iterations, converged = backend_solve(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared,
                                             lower, upper, **extra)
    return _finalise(residual_fn, x0, x, iterations, converged, data, shared, lower, upper)


#: :func:`_solve_jit` compiled with :func:`btfbench.fitting.codegen.fast_compile_options` (the batched backend).
_solve_jit_fast = fast_compile_jit(_solve_jit.__wrapped__, static_argnums=(0, 1, 2, 3, 4, 5))


def _mean_sq(residual_fn, x, data, shared):
    r = jax.vmap(residual_fn, in_axes=(0, 0, None))(x, data, shared)
    return jnp.mean(jnp.square(r), axis=-1)


def _finalise(residual_fn, x0, x, iterations, converged, data, shared, lower, upper, loss=None,
              loss0=None, xp=jnp) -> LMResult:
    """Replace non-finite problems by their (finite) initial guess; ``loss`` / ``loss0`` (mean squared residual
    at ``x`` / ``x0``) are recomputed unless given (the batched LM has them from its state).  ``xp``: ``jnp``, or
    ``numpy`` for concrete arrays with ``loss`` and ``loss0`` given (the refilled lanes finalise on the host:
    clip and select are exact in either)."""
    x = xp.clip(x, lower, upper)
    if loss is None:
        loss = _mean_sq(residual_fn, x, data, shared)
    bad = ~(xp.all(xp.isfinite(x), axis=-1) & xp.isfinite(loss))
    x = xp.where(bad[:, None], x0, x)
    if loss0 is None:
        loss0 = _mean_sq(residual_fn, x0, data, shared)
    loss = xp.where(bad, loss0, loss)
    # x0 itself may be non-finite if the caller's initialisation saw NaN data: zero it rather than leak it.
    x = xp.where(xp.isfinite(x), x, 0.0)
    loss = xp.where(xp.isfinite(loss), loss, LOSS_NONFINITE)
    return LMResult(params=x, converged=converged & ~bad, iterations=iterations.astype(xp.int32),
                    loss=loss, fallback=bad)
