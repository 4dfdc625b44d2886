"""Least-squares problems and Levenberg-Marquardt solvers as values, and one driver call.

A :class:`LeastSquares` holds what defines ``B`` independent problems of one size (residual and Jacobian
functions, the per-problem data, the values shared by all, box bounds, the residual layout); a solver object
holds only its own settings: :class:`BatchedLM` (the hand-written batch-last LM with its refilled lanes),
:class:`JaxoptLM`, :class:`OptimistixLM`.  :func:`least_squares` solves a problem with a solver from ``x0``::

    result = least_squares(LeastSquares(residual, data, jacobian=jac, shared=lights), BatchedLM(tol=1e-4), x0)

It runs the seam :func:`btfbench.fitting.solvers.lm.solve_batched` (the same backends and the same results bit
for bit), which stays the call of the models that pass :class:`btfbench.fitting.options.LMOptions`;
:func:`solver_for` turns resolved ``LMOptions`` into the solver they describe.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

from btfbench.fitting.options import LMOptions
from btfbench.fitting.solvers.lm import LMResult, _check_options, solve_batched

__all__ = ["LeastSquares", "BatchedLM", "JaxoptLM", "OptimistixLM", "least_squares", "solver_for"]


@dataclass(frozen=True)
class LeastSquares:
    """``B`` independent problems ``minimise_x 0.5 * sum_m residual(x, data_i, shared)[m] ** 2``.

    ``residual(x [P], data_i, shared) -> [M]`` and ``jacobian(x, data_i, shared) -> [M, P]`` (``None``: forward
    mode), module-level jax functions; ``data``: a pytree of leaves ``[B, ...]``; ``shared``: a pytree common to
    all problems; ``lower`` / ``upper``: ``[P]`` or ``[B, P]`` bounds (``None``: unbounded); ``broadcasting``,
    ``residual_chunk``, ``residual_rows``: the residual layout, as :func:`btfbench.fitting.solvers.lm.solve_batched`
    documents them.
    """

    residual: Callable
    data: Any
    jacobian: Callable | None = None
    shared: Any = None
    lower: Any = None
    upper: Any = None
    broadcasting: bool = False
    residual_chunk: int | None = None
    residual_rows: int | None = None


@dataclass(frozen=True)
class BatchedLM:
    """The batched backend (:mod:`btfbench.fitting.solvers.batched_lm`): LM settings, the damping term
    (``scaling``), how bounds are kept (``bounds``: ``"project"`` or ``"transform"``) and its refilled lanes
    (``compact_every``, ``lanes``, ``narrow_tail``, ``refill``; :mod:`btfbench.fitting.solvers.lanes`)."""

    max_iter: int = 50
    tol: float = 1e-6
    damping: float = 1e-3
    scaling: str = "identity"
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"
    bounds: str = "project"
    compact_every: int = 4
    lanes: int = 256
    narrow_tail: bool = True
    refill: str = "device"

    def lm_options(self) -> LMOptions:
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "bounds"}
        return LMOptions(solver="batched", **fields)


@dataclass(frozen=True)
class JaxoptLM:
    """``jaxopt.LevenbergMarquardt`` vmapped over the problems (:mod:`btfbench.fitting.solvers.jaxopt_lm`)."""

    max_iter: int = 50
    tol: float = 1e-6
    damping: float = 1e-3
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"

    def lm_options(self) -> LMOptions:
        return LMOptions(solver="jaxopt", scaling="identity", refill="device",
                         **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class OptimistixLM:
    """``optimistix.LevenbergMarquardt`` (:mod:`btfbench.fitting.solvers.optimistix_lm`; its damping is its own)."""

    max_iter: int = 50
    tol: float = 1e-6
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"

    def lm_options(self) -> LMOptions:
        return LMOptions(solver="optimistix", damping=1e-3, scaling="identity", refill="device",
                         **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


_SOLVERS = {"batched": BatchedLM, "jaxopt": JaxoptLM, "optimistix": OptimistixLM}


def solver_for(options: LMOptions, bounds: str = "project"):
    """The solver that resolved ``options`` describe (their fields that apply to its backend); ``bounds``: the
    batched backend's way of keeping them."""
    _check_options(options)  # resolved settings only, as the seam takes them
    cls = _SOLVERS[options.solver]
    own = {f.name: getattr(options, f.name) for f in dataclasses.fields(cls) if f.name != "bounds"}
    return cls(**own, bounds=bounds) if cls is BatchedLM else cls(**own)


def least_squares(problem: LeastSquares, solver, x0) -> LMResult:
    """Solve ``problem`` with ``solver`` from ``x0 [B, P]``: :class:`btfbench.fitting.solvers.lm.LMResult`."""
    return solve_batched(problem.residual, x0, problem.data, solver.lm_options(), jacobian_fn=problem.jacobian,
                         lower=problem.lower, upper=problem.upper, shared=problem.shared,
                         broadcasting=problem.broadcasting, residual_chunk=problem.residual_chunk,
                         bounds=getattr(solver, "bounds", "project"), residual_rows=problem.residual_rows)
