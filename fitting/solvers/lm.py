"""What the Levenberg-Marquardt backends share: the result, the preparation of a problem and its finalisation.

Every model that fits by non-linear least squares (``klobe``, Meseth et al. 2003 eq. 1; ``lafortune``) calls
:func:`btfbench.fitting.solvers.problem.least_squares` with a
:class:`~btfbench.fitting.solvers.problem.LeastSquares` problem and a solver object; the solver's backend module
(``batched``: :func:`btfbench.fitting.solvers.lanes.solve`, ``jaxopt``:
:func:`btfbench.fitting.solvers.jaxopt_lm.solve`, ``optimistix``:
:func:`btfbench.fitting.solvers.optimistix_lm.solve`) runs, around its own iterations, what is here:

* :func:`prepare`: ``x0`` as ``[B, P]`` floats, the bounds broadcast to it (``-inf`` / ``inf`` where absent), the
  Jacobian the solver asked for (the problem's analytic one, or ``None``: forward mode), the residual layout
  checked;
* :func:`solve_in_jit`: one jitted call of a backend's iterations from ``x0`` clipped into the bounds, then
  :func:`_finalise`;
* :func:`_finalise`: non-finite results never escape.  A problem whose parameters or loss end non-finite (NaN in
  its data, an overflow) gets ``x0`` back with ``fallback = True`` and ``converged = False``; its loss is the loss
  at ``x0`` when finite, else :data:`LOSS_NONFINITE`.  Each problem is independent, so one bad problem cannot
  poison another;
* :func:`finish`: the losses of a problem with padding rows (``LeastSquares.residual_rows``) as means over its
  real rows.

Box bounds: :mod:`btfbench.fitting.solvers.bounds` (MINUIT reparametrisation for jaxopt and optimistix; the
batched backend projects, or reparametrises too with ``BatchedLM(bounds="transform")``).

:func:`solve_batched` is the same solve called with the user-facing settings
(:class:`btfbench.fitting.options.LMOptions`, resolved) and the problem spelled out as arguments: it builds the
problem and :func:`btfbench.fitting.solvers.problem.solver_for` the solver, and calls ``least_squares``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.codegen import fast_compile_jit
from btfbench.fitting.options import LMOptions
from btfbench.fitting.solvers.problem import SOLVERS, LeastSquares, least_squares, solver_for

__all__ = ["LMResult", "solve_batched", "SOLVERS", "LOSS_NONFINITE", "make_jacobian", "Prepared", "prepare",
           "solve_in_jit", "finish"]

#: Loss reported for a problem whose loss is not finite even at ``x0`` (e.g. NaN data); flagged ``fallback``.
LOSS_NONFINITE = float(np.finfo(np.float32).max)


class LMResult(NamedTuple):
    """Result of a least-squares solve of ``B`` problems.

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


class Prepared(NamedTuple):
    """A problem ready for a backend (:func:`prepare`).

    residual, jacobian: the functions (``jacobian`` ``None``: forward mode); layout: 0 for one-problem
    functions, 1 for broadcasting ones, ``c >= 2`` for broadcasting ones with the normal equations accumulated over
    chunks of ``c`` residuals (only the batched backend reads it); x0 ``[B, P]`` float (not yet clipped), data,
    shared; lower, upper ``[B, P]``; rows: the real residual rows (``LeastSquares.residual_rows``) and n_rows the
    rows of ``data``, both ``None`` when every row is real."""

    residual: Callable
    jacobian: Callable | None
    layout: int
    x0: Any
    data: Any
    shared: Any
    lower: Any
    upper: Any
    rows: int | None
    n_rows: int | None

    def traced(self) -> bool:
        """Whether the inputs are tracers (the solve runs inside a caller's ``jit``)."""
        trees = (self.x0, self.data, self.shared, self.lower, self.upper)
        return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


def prepare(problem: LeastSquares, solver, x0) -> Prepared:
    """``problem`` and ``x0 [B, P]`` as a backend takes them (:class:`Prepared`): ``x0`` floating (float32 unless
    it is floating already), the bounds in its dtype broadcast to ``[B, P]``, the problem's Jacobian unless
    ``solver.jacobian == "forward"``.  ``ValueError`` for ``x0`` not ``[B, P]``, ``residual_chunk < 2``, or
    ``residual_rows`` without broadcasting functions and a chunk or outside ``1 .. M``."""
    x0 = jnp.asarray(x0)
    if x0.ndim != 2:
        raise ValueError(f"x0 must be [B, P], got shape {x0.shape}")
    dtype = x0.dtype if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.float32
    x0 = x0.astype(dtype)
    n_params = x0.shape[1]
    lower = jnp.full((n_params,), -jnp.inf, dtype) if problem.lower is None else jnp.asarray(problem.lower, dtype)
    upper = jnp.full((n_params,), jnp.inf, dtype) if problem.upper is None else jnp.asarray(problem.upper, dtype)
    lower = jnp.broadcast_to(lower, x0.shape)
    upper = jnp.broadcast_to(upper, x0.shape)
    jacobian = problem.jacobian if solver.jacobian == "analytic" else None
    chunk = problem.residual_chunk
    if chunk is not None and int(chunk) < 2:
        raise ValueError(f"residual_chunk must be >= 2 (or None), got {chunk!r}")
    layout = 0 if not problem.broadcasting else (int(chunk) if chunk else 1)
    rows, n_rows = problem.residual_rows, None
    if rows is not None:
        if layout < 2:
            raise ValueError("residual_rows needs broadcasting functions and a residual_chunk")
        n_rows = int(jax.tree.leaves(problem.data)[0].shape[1])
        if not 1 <= int(rows) <= n_rows:
            raise ValueError(f"residual_rows must lie in 1..{n_rows} (the rows of data), got {rows!r}")
        rows = int(rows)
    return Prepared(problem.residual, jacobian, layout, x0, problem.data, problem.shared, lower, upper, rows,
                    n_rows)


def finish(prepared: Prepared, result: LMResult) -> LMResult:
    """``result`` with the losses of a problem with padding rows rescaled from means over all rows (the zero
    padding included) to means over its real rows (``prepared.rows``); unchanged without padding."""
    if prepared.rows is None or prepared.rows == prepared.n_rows:
        return result
    return result._replace(loss=_rescale_loss(result.loss, jnp.asarray(prepared.n_rows / prepared.rows,
                                                                       jnp.float32)))


def solve_in_jit(backend_solve: Callable, prepared: Prepared, solver, transform: bool = False, row_chunks=None,
                 fast: bool = False) -> LMResult:
    """One jitted solve: ``backend_solve(residual, jacobian, layout, solver, x0, data, shared, lower, upper,
    [transform=True], [row_chunks=...]) -> (x [B, P], iterations [B], converged [B])`` from ``x0`` clipped into
    the bounds, then :func:`_finalise`.  ``fast``: compiled with
    :func:`btfbench.fitting.codegen.fast_compile_options` (not inside a caller's ``jit``, which takes no
    compiler options)."""
    solve_jit = _solve_jit_fast if fast else _solve_jit
    p = prepared
    return solve_jit(backend_solve, p.residual, p.jacobian, p.layout, solver, transform, p.x0, p.data, p.shared,
                     p.lower, p.upper, row_chunks)


@jax.jit
def _rescale_loss(loss, factor):
    """``loss * factor``, except :data:`LOSS_NONFINITE` (kept as it is)."""
    return jnp.where(loss == LOSS_NONFINITE, loss, loss * factor.astype(loss.dtype))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5))
def _solve_jit(backend_solve, residual_fn, jacobian_fn, layout, solver, transform, x0, data, shared, lower,
               upper, row_chunks=None) -> LMResult:
    """:func:`solve_in_jit`'s jitted body; ``transform`` (the batched backend only) selects its reparametrised
    bounds, ``row_chunks`` (the batched backend only) its residual chunks."""
    x0 = jnp.clip(x0, lower, upper)
    extra = {"transform": True} if transform else {}
    if row_chunks is not None:
        extra["row_chunks"] = row_chunks
    x, iterations, converged = backend_solve(residual_fn, jacobian_fn, layout, solver, x0, data, shared,
                                             lower, upper, **extra)
    return _finalise(residual_fn, x0, x, iterations, converged, data, shared, lower, upper)


#: :func:`_solve_jit` compiled with :func:`btfbench.fitting.codegen.fast_compile_options` (the batched backend's one
#: while loop, compiled like its lanes so that the two give the same fits up to their schedules).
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


def solve_batched(residual_fn: Callable, x0, data, options: LMOptions, jacobian_fn: Callable | None = None,
                  lower=None, upper=None, shared=None, broadcasting: bool = False,
                  residual_chunk: int | None = None, bounds: str = "project",
                  residual_rows: int | None = None) -> LMResult:
    """:func:`btfbench.fitting.solvers.problem.least_squares` with the user-facing settings: the problem
    ``LeastSquares(residual_fn, data, jacobian_fn, shared, lower, upper, broadcasting, residual_chunk,
    residual_rows)`` (its fields documented there) solved from ``x0 [B, P]`` by ``solver_for(options, bounds)``.

    options: :class:`btfbench.fitting.options.LMOptions`, resolved (no ``"auto"`` / ``None``; else
    ``ValueError``): LM settings are resolved in one place, :func:`btfbench.fitting.driver.resolved_fit_options`;
    direct callers resolve with :meth:`LMOptions.resolved`.  bounds: the batched backend's ``"project"`` or
    ``"transform"`` (:class:`btfbench.fitting.solvers.problem.BatchedLM`).  Returns :class:`LMResult`."""
    problem = LeastSquares(residual_fn, data, jacobian=jacobian_fn, shared=shared, lower=lower, upper=upper,
                           broadcasting=broadcasting, residual_chunk=residual_chunk, residual_rows=residual_rows)
    return least_squares(problem, solver_for(options, bounds), x0)
