"""The ``"optimistix"`` LM backend: ``optimistix.LevenbergMarquardt`` vmapped over the batch, for comparison.

Run for a :class:`btfbench.fitting.solvers.problem.OptimistixLM` (:func:`solve`).  Optional (``pip install
optimistix``); the only module that imports optimistix (and lineax), and
:func:`btfbench.fitting.solvers.problem.least_squares` imports it only when this backend runs.  The analytic
Jacobian reaches it through a ``jax.custom_jvp`` wrapper of the residual (:func:`_with_jacobian`); bounds by the
MINUIT reparametrisation of :mod:`btfbench.fitting.solvers.bounds`.
"""

from __future__ import annotations

import jax
import lineax as lx
import optimistix as optx

from btfbench.fitting.solvers.lm import LMResult, finish, prepare, solve_in_jit
from btfbench.fitting.solvers.problem import OptimistixLM, LeastSquares
from btfbench.fitting.solvers.bounds import _to_x, _to_z, _z_problem

__all__ = ["solve"]


def _with_jacobian(residual_fn, jacobian_fn):
    """``residual_fn`` whose forward-mode derivative in ``x`` is ``jacobian_fn(x, ...) @ dx``.

    Tangents of ``data_i``/``shared`` are ignored: the solve never differentiates with respect to the data.
    """

    @jax.custom_jvp
    def residual(x, data_i, shared):
        return residual_fn(x, data_i, shared)

    @residual.defjvp
    def _jvp(primals, tangents):
        x, data_i, shared = primals
        return residual_fn(x, data_i, shared), jacobian_fn(x, data_i, shared) @ tangents[0]

    return residual


def _solve_one_optimistix(residual_fn, jacobian_fn, solver, x0, data_i, shared, lo, hi):
    residual_z, jacobian_z = _z_problem(residual_fn, jacobian_fn, lo, hi)
    if jacobian_z is not None:
        residual_z = _with_jacobian(residual_z, jacobian_z)
    linear = {"cholesky": lx.Cholesky(), "lu": lx.LU(), "qr": lx.QR()}.get(solver.linear_solver, lx.QR())
    if isinstance(linear, lx.Cholesky):
        # optimistix's damped step solves the stacked [J; sqrt(mu) I] system, which is not square: QR it is.
        linear = lx.QR()
    lm = optx.LevenbergMarquardt(rtol=solver.tol, atol=solver.tol, linear_solver=linear)
    z0 = _to_z(x0, lo, hi)
    sol = optx.least_squares(lambda z, args: residual_z(z, *args), lm, z0, args=(data_i, shared),
                             max_steps=solver.max_iter, throw=False)
    converged = sol.result == optx.RESULTS.successful
    return _to_x(sol.value, lo, hi)[0], sol.stats["num_steps"], converged


def _solve_all(residual_fn, jacobian_fn, broadcasting, solver, x0, data, shared, lower, upper):
    """``(x [B, P], iterations [B], converged [B])`` of ``B`` problems (batch first, ``x0`` inside the bounds),
    traced inside :func:`btfbench.fitting.solvers.lm.solve_in_jit`; ``broadcasting`` is unused (one-problem
    signature, vmapped)."""
    return jax.vmap(
        lambda x0_i, d_i, lo_i, hi_i: _solve_one_optimistix(residual_fn, jacobian_fn, solver, x0_i, d_i, shared,
                                                            lo_i, hi_i),
        in_axes=(0, 0, 0, 0),
    )(x0, data, lower, upper)


def solve(problem: LeastSquares, solver: OptimistixLM, x0) -> LMResult:
    """Solve ``problem`` from ``x0 [B, P]`` with ``solver`` (what
    :func:`btfbench.fitting.solvers.problem.least_squares` runs for a ``OptimistixLM``): the shared preparation and
    finalisation of :mod:`btfbench.fitting.solvers.lm` around one jitted vmap of the per-problem solve."""
    prepared = prepare(problem, solver, x0)
    return finish(prepared, solve_in_jit(_solve_all, prepared, solver))
