"""Least-squares problems and Levenberg-Marquardt solvers as values, and one driver call.

A :class:`LeastSquares` holds what defines ``B`` independent problems of one size (residual and Jacobian
functions, the per-problem data, the values shared by all, box bounds, the residual layout); a solver object
holds only its own settings and names the backend module that runs it:

* :class:`BatchedLM` -- the hand-written batch-last LM (:mod:`btfbench.fitting.solvers.batched_lm`) with its
  damping term, its way of keeping bounds and its refilled lanes; run by
  :func:`btfbench.fitting.solvers.lanes.solve`;
* :class:`JaxoptLM` -- ``jaxopt.LevenbergMarquardt`` vmapped over the problems, the reference the tests compare the
  others against (:func:`btfbench.fitting.solvers.jaxopt_lm.solve`);
* :class:`OptimistixLM` -- ``optimistix.LevenbergMarquardt``, for comparison
  (:func:`btfbench.fitting.solvers.optimistix_lm.solve`).

:func:`least_squares` solves a problem with a solver from ``x0``::

    result = least_squares(LeastSquares(residual, data, jacobian=jac, shared=lights), BatchedLM(tol=1e-4), x0)

Each backend module's ``solve(problem, solver, x0) -> LMResult`` runs the preparation and the finalisation they
share (:mod:`btfbench.fitting.solvers.lm`: bounds, the non-finite fallback, the residual rows, the result) around
its own iterations.  A backend module is imported only when its solver runs (jaxopt and optimistix stay unloaded
otherwise), so this module imports no jax.

The user-facing settings, :class:`btfbench.fitting.options.LMOptions` (config files, ``btfbench fit`` flags, fit
records), are turned into a solver once, at the edge, by :func:`solver_for`.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Union

from btfbench.fitting.options import LMOptions

__all__ = ["LeastSquares", "BatchedLM", "JaxoptLM", "OptimistixLM", "Solver", "least_squares", "solver_for",
           "SOLVERS"]

_UNRESOLVED = ("LM settings must be resolved by btfbench.fitting.driver.resolved_fit_options / "
               "LMOptions.resolved before solving")


@dataclass(frozen=True)
class LeastSquares:
    """``B`` independent problems ``minimise_x 0.5 * sum_m residual(x, data_i, shared)[m] ** 2``.

    residual(x ``[P]``, data_i, shared) -> r ``[M]`` (jax, pure); ``data_i`` is one problem's slice of ``data`` (a
    pytree whose leaves have leading dimension ``B``); ``shared`` is a pytree common to all problems (e.g. the
    light directions ``[M, 3]``), passed unbatched.  Pass module-level functions (not a fresh lambda per call):
    they are static arguments of jitted functions, so compiled code is reused across chunks.

    jacobian(x, data_i, shared) -> J ``[M, P]`` (``dr/dx``), analytic; ``None`` (or a solver with
    ``jacobian="forward"``) means ``jax.jacfwd`` of ``residual``.

    lower, upper: ``[P]`` or ``[B, P]`` box bounds (``None``: unbounded; ``-inf``/``inf`` per coordinate); ``x0``
    is clipped into them first.

    broadcasting: ``residual`` and ``jacobian`` also accept a trailing batch dimension -- ``x [P, B]`` and data
    leaves ``[..., B]`` give ``r [M, B]`` and ``J [M, P, B]`` (``shared`` stays unbatched).  The batched backend
    then calls them once on the whole batch in its batch-last layout (XLA vectorises across problems); otherwise it
    vmaps them over the last axis (same result, slower).  The other backends always use the one-problem signature.

    residual_chunk: with ``broadcasting``, the batched backend forms ``J^T J`` and ``J^T r`` over chunks of this
    many residuals (a loop, then the remainder) instead of all ``M`` at once, so that a chunk's Jacobian
    ``[c, P, B]`` stays in cache (``lafortune``: ``M = V x L = 6561``).  Every leaf of ``data`` must have the
    residual axis right after the batch axis (``[B, M, ...]``) and every leaf of ``shared`` first (``[M, ...]``).
    ``None``: one pass.  The other backends ignore it.

    residual_rows: with ``residual_chunk``, only the first ``residual_rows`` of the ``M`` residual rows are real;
    the rest are padding whose residual and Jacobian the caller guarantees to be exactly 0 (rows of weight 0).  The
    batched backend skips the full chunks after the last real row, with the row count a traced value, so one
    compiled program serves every row count padded to the same ``M``; the other backends sum the zero rows.  The
    loss is the mean over the real rows.  ``None``: all ``M`` are real.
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


def _check_choice(name: str, value, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be {' or '.join(map(repr, allowed))}, not {value!r}")


def _check_common(solver) -> None:
    """Settings every solver has: an iteration cap, a tolerance, the Jacobian and the linear solver."""
    name = type(solver).__name__
    if solver.tol is None or getattr(solver, "damping", 0.0) is None:
        raise ValueError(f"{_UNRESOLVED} (got {name} with tol={solver.tol!r}, "
                         f"damping={getattr(solver, 'damping', None)!r})")
    _check_choice(f"{name}.jacobian", solver.jacobian, ("analytic", "forward"))


@dataclass(frozen=True)
class BatchedLM:
    """The batched backend (:mod:`btfbench.fitting.solvers.batched_lm`, run by
    :func:`btfbench.fitting.solvers.lanes.solve`).

    max_iter, tol: iteration cap and convergence tolerance (the Madsen-Nielsen step and gradient tests, and
    MINPACK's ftol: a relative cost decrease <= tol).  damping: the initial damping relative to
    ``max(diag(J^T J))``.  scaling: the damping term, ``"identity"`` (``mu I``) or ``"marquardt"``
    (``mu diag(J^T J)``).  jacobian: ``"analytic"`` (the problem's) or ``"forward"`` (jax forward mode).
    linear_solver: ``"cholesky"`` (unrolled for small problems, LAPACK beyond) or ``"lu"``.  bounds: how
    ``lower <= x <= upper`` is kept, ``"project"`` (clip each step, hold a coordinate at its bound while its
    gradient points outward) or ``"transform"`` (LM in the MINUIT coordinates of
    :mod:`btfbench.fitting.solvers.bounds`, as jaxopt and optimistix: a coordinate can come back from its bound).
    compact_every, lanes, narrow_tail, refill: the refilled lanes (:mod:`btfbench.fitting.solvers.lanes`;
    :class:`btfbench.fitting.options.LMOptions` documents them); ``compact_every=0``, or a solve inside a caller's
    ``jit``, runs one while loop over the whole batch instead.
    """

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

    backend: ClassVar[str] = "btfbench.fitting.solvers.lanes"

    def __post_init__(self):
        _check_common(self)
        _check_choice("BatchedLM.scaling", self.scaling, ("identity", "marquardt"))
        _check_choice("BatchedLM.bounds", self.bounds, ("project", "transform"))
        _check_choice("BatchedLM.refill", self.refill, ("host", "device"))


@dataclass(frozen=True)
class JaxoptLM:
    """``jaxopt.LevenbergMarquardt`` vmapped over the problems (:mod:`btfbench.fitting.solvers.jaxopt_lm`): its
    ``maxiter``, ``tol`` (also ``xtol`` and ``gtol``), ``damping_parameter``, the Jacobian and its linear solver
    (``"cholesky"``, ``"cg"``, ``"lu"``); damping ``mu I``, bounds by the MINUIT reparametrisation."""

    max_iter: int = 50
    tol: float = 1e-6
    damping: float = 1e-3
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"

    backend: ClassVar[str] = "btfbench.fitting.solvers.jaxopt_lm"

    def __post_init__(self):
        _check_common(self)


@dataclass(frozen=True)
class OptimistixLM:
    """``optimistix.LevenbergMarquardt`` (:mod:`btfbench.fitting.solvers.optimistix_lm`): ``max_steps``,
    ``rtol = atol = tol``, the Jacobian and the linear solver (its damping is its own); bounds by the MINUIT
    reparametrisation."""

    max_iter: int = 50
    tol: float = 1e-6
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"

    backend: ClassVar[str] = "btfbench.fitting.solvers.optimistix_lm"

    def __post_init__(self):
        _check_common(self)


#: A solver object.
Solver = Union[BatchedLM, JaxoptLM, OptimistixLM]
#: ``LMOptions.solver`` names and the solver each describes.
_SOLVER_OF = {"jaxopt": JaxoptLM, "optimistix": OptimistixLM, "batched": BatchedLM}
#: The backend names ``LMOptions.solver`` takes once resolved.
SOLVERS = tuple(_SOLVER_OF)


def solver_for(options: LMOptions, bounds: str = "project") -> Solver:
    """The solver that resolved ``options`` describe: their fields that apply to its backend (the others are
    dropped); ``bounds``: the batched backend's way of keeping them (the others always reparametrise).

    ``ValueError`` for an unknown backend or unresolved settings (``solver="auto"``, ``tol=None``,
    ``damping=None``, ``scaling="auto"``, ``refill="auto"``: the model's preference, resolved by
    :func:`btfbench.fitting.driver.resolved_fit_options` or :meth:`LMOptions.resolved`)."""
    if options.solver != "auto" and options.solver not in _SOLVER_OF:
        raise ValueError(f"unknown LM solver {options.solver!r}; known: {SOLVERS}")
    if options.solver == "auto" or options.tol is None or options.damping is None:
        raise ValueError(f"{_UNRESOLVED} (got solver={options.solver!r}, tol={options.tol!r}, "
                         f"damping={options.damping!r})")
    _check_choice("bounds", bounds, ("project", "transform"))
    cls = _SOLVER_OF[options.solver]
    own = {f.name: getattr(options, f.name) for f in dataclasses.fields(cls) if f.name != "bounds"}
    return cls(**own, bounds=bounds) if cls is BatchedLM else cls(**own)


def least_squares(problem: LeastSquares, solver: Solver, x0):
    """Solve ``problem`` with ``solver`` from ``x0 [B, P]``: ``solve(problem, solver, x0)`` of the module the
    solver's class names (``backend``), so a new backend is a solver class and its module.

    Returns :class:`btfbench.fitting.solvers.lm.LMResult` (params ``[B, P]``, converged, iterations, loss: the
    mean squared residual, fallback).  Never raises for a bad problem: one whose parameters or loss end
    non-finite gets ``x0`` back with ``fallback = True`` (:mod:`btfbench.fitting.solvers.lm`), and each problem is
    independent of the others.  ``ValueError`` for a malformed call (``x0`` not ``[B, P]``, a bad layout)."""
    if not isinstance(problem, LeastSquares):
        raise TypeError(f"least_squares takes a LeastSquares problem, not {type(problem).__name__}")
    if not isinstance(getattr(type(solver), "backend", None), str):
        raise TypeError(f"least_squares takes a solver ({', '.join(c.__name__ for c in _SOLVER_OF.values())}, or "
                        f"a class naming its backend module), not {type(solver).__name__}")
    # The backend's module, imported when it first runs (keeps jaxopt and optimistix off the others' path).
    return importlib.import_module(solver.backend).solve(problem, solver, x0)
