"""The ``"jaxopt"`` LM backend: ``jaxopt.LevenbergMarquardt`` vmapped over the batch.

The reference implementation that the tests compare the other backends against, run for a
:class:`btfbench.fitting.solvers.problem.JaxoptLM` (:func:`solve`): ``materialize_jac=True`` with the solver's
linear solver; bounds by the MINUIT reparametrisation of :mod:`btfbench.fitting.solvers.bounds`.  This is the only
library module that imports jaxopt (benchmarks/bench_fit.py also runs jaxopt with its own defaults, for
comparison); :func:`btfbench.fitting.solvers.problem.least_squares` imports it only when this backend runs.

jaxopt 0.8.5 has a bug: with ``materialize_jac=True`` and ``jac_fun=...`` its ``__post_init__`` never sets
``self._jac_fun`` (the assignment sits in the ``materialize_jac=False`` branch), so ``init_state`` raises
``AttributeError: _jac_fun``.  :class:`_JaxoptLM` subclasses the solver and sets the attribute after the
parent's ``__post_init__``; that is the smallest fix (no change to jaxopt's algorithm, no custom_jvp
indirection) and the test suite checks that the analytic function is really traced and agrees with
forward mode.
"""

from __future__ import annotations

import jax
import jaxopt

from btfbench.fitting.solvers.lm import LMResult, finish, prepare, solve_in_jit
from btfbench.fitting.solvers.problem import JaxoptLM, LeastSquares
from btfbench.fitting.solvers.bounds import _step_converged, _to_x, _to_z, _z_problem

__all__ = ["solve"]


class _JaxoptLM(jaxopt.LevenbergMarquardt):
    """``jaxopt.LevenbergMarquardt`` with the 0.8.5 ``materialize_jac=True, jac_fun=...`` bug fixed.

    Upstream ``__post_init__`` only stores ``jac_fun`` as ``_jac_fun`` when ``materialize_jac`` is False, so the
    materialised path raises ``AttributeError: _jac_fun``.  Setting it here makes jaxopt call the analytic
    Jacobian exactly where it would call its own ``jax.jacfwd``.
    """

    def __post_init__(self):
        super().__post_init__()
        if self.materialize_jac and self.jac_fun is not None:
            self._jac_fun = self.jac_fun


def _solve_one_jaxopt(residual_fn, jacobian_fn, solver, x0, data_i, shared, lo, hi):
    residual_z, jacobian_z = _z_problem(residual_fn, jacobian_fn, lo, hi)
    lm = _JaxoptLM(
        residual_fun=residual_z,
        maxiter=solver.max_iter,
        damping_parameter=solver.damping,
        stop_criterion="madsen-nielsen",
        tol=solver.tol,
        xtol=solver.tol,
        gtol=solver.tol,
        solver=solver.linear_solver,
        materialize_jac=True,
        jac_fun=jacobian_z,
        implicit_diff=False,
        jit=True,
        unroll=False,
    )
    z0 = _to_z(x0, lo, hi)
    z, state = lm.run(z0, data_i, shared)
    converged = _step_converged(state.delta, z, state.gradient, solver.tol)
    return _to_x(z, lo, hi)[0], state.iter_num, converged


def _solve_all(residual_fn, jacobian_fn, broadcasting, solver, x0, data, shared, lower, upper):
    """``(x [B, P], iterations [B], converged [B])`` of ``B`` problems (batch first, ``x0`` inside the bounds),
    traced inside :func:`btfbench.fitting.solvers.lm.solve_in_jit`; ``broadcasting`` is unused (one-problem
    signature, vmapped)."""
    return jax.vmap(
        lambda x0_i, d_i, lo_i, hi_i: _solve_one_jaxopt(residual_fn, jacobian_fn, solver, x0_i, d_i, shared, lo_i,
                                                        hi_i),
        in_axes=(0, 0, 0, 0),
    )(x0, data, lower, upper)


def solve(problem: LeastSquares, solver: JaxoptLM, x0) -> LMResult:
    """Solve ``problem`` from ``x0 [B, P]`` with ``solver`` (what
    :func:`btfbench.fitting.solvers.problem.least_squares` runs for a ``JaxoptLM``): the shared preparation and
    finalisation of :mod:`btfbench.fitting.solvers.lm` around one jitted vmap of the per-problem solve."""
    prepared = prepare(problem, solver, x0)
    return finish(prepared, solve_in_jit(_solve_all, prepared, solver))
