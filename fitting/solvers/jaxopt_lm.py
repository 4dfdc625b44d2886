"""The ``"jaxopt"`` LM backend: ``jaxopt.LevenbergMarquardt`` vmapped over the batch.

The reference implementation that the tests compare the other backends against.  ``materialize_jac=True``
with the linear solver of ``LMOptions``; bounds by the MINUIT reparametrisation of
:mod:`btfbench.fitting.solvers.bounds`.  This is the only library module that imports jaxopt
(benchmarks/bench_fit.py also runs jaxopt with its own defaults, for comparison); the seam
(:mod:`btfbench.fitting.solvers.lm`) imports it only when this backend runs.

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


def _solve_one_jaxopt(residual_fn, jacobian_fn, options, x0, data_i, shared, lo, hi):
    residual_z, jacobian_z = _z_problem(residual_fn, jacobian_fn, lo, hi)
    solver = _JaxoptLM(
        residual_fun=residual_z,
        maxiter=options.max_iter,
        damping_parameter=options.damping,
        stop_criterion="madsen-nielsen",
        tol=options.tol,
        xtol=options.tol,
        gtol=options.tol,
        solver=options.linear_solver,
        materialize_jac=True,
        jac_fun=jacobian_z,
        implicit_diff=False,
        jit=True,
        unroll=False,
    )
    z0 = _to_z(x0, lo, hi)
    z, state = solver.run(z0, data_i, shared)
    converged = _step_converged(state.delta, z, state.gradient, options.tol)
    return _to_x(z, lo, hi)[0], state.iter_num, converged


def solve(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared, lower, upper):
    """``(x [B, P], iterations [B], converged [B])`` of ``B`` problems (batch first, ``x0`` inside the bounds),
    traced inside the seam's ``jit``; ``broadcasting`` is unused (one-problem signature, vmapped)."""
    return jax.vmap(
        lambda x0_i, d_i, lo_i, hi_i: _solve_one_jaxopt(residual_fn, jacobian_fn, options, x0_i, d_i, shared, lo_i,
                                                        hi_i),
        in_axes=(0, 0, 0, 0),
    )(x0, data, lower, upper)
