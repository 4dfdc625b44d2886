"""Problems and solvers as values (:mod:`btfbench.fitting.solvers.problem`): each solver holds only its own
settings and they reach its backend, ``solver_for`` turns resolved ``LMOptions`` into the solver they describe, and
``solve_batched`` is ``least_squares`` with every argument passed on."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from btfbench.fitting.options import LMOptions
from btfbench.fitting.solvers.lm import solve_batched
from btfbench.fitting.solvers.problem import BatchedLM, JaxoptLM, LeastSquares, OptimistixLM, least_squares, solver_for
from btfbench.models.klobe import LM_DEFAULTS, bounds, lobe_jacobian, lobe_residual

from tests.fitting.test_lm import T, _padded, _problems, _wdecay_b, _wdecay_jac_b, decay_jacobian, decay_residual

LANE_SETTINGS = {"lanes", "refill", "compact_every", "narrow_tail", "scaling", "bounds"}


def _klobe(rng, n=64, lights=30):
    lit = rng.normal(size=(lights, 3))
    lit[:, 2] = np.abs(lit[:, 2]) + 0.3
    lit = (lit / np.linalg.norm(lit, axis=1, keepdims=True)).astype(np.float32)
    axis = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    fields = (np.maximum(lit @ axis, 0)[None] ** rng.uniform(2, 20, (n, 1))).astype(np.float32)
    x0 = np.tile(np.array([0.0, 0.0, -0.5, 4.0], np.float32), (n, 1))
    lower, upper = bounds(1)
    shared = (lit, np.float32(0.0))
    return LeastSquares(lobe_residual, fields, jacobian=lobe_jacobian, shared=shared, lower=lower, upper=upper,
                        broadcasting=True), x0


def _same(a, b) -> bool:
    return all(np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f))) for f in a._fields)


def test_each_solver_holds_only_its_own_settings():
    batched = {f.name for f in dataclasses.fields(BatchedLM)}
    assert LANE_SETTINGS <= batched
    for cls in (JaxoptLM, OptimistixLM):
        assert not {f.name for f in dataclasses.fields(cls)} & LANE_SETTINGS
    assert "damping" not in {f.name for f in dataclasses.fields(OptimistixLM)}  # optimistix damps its own way


@pytest.mark.parametrize("name", ["batched", "jaxopt", "optimistix"])
def test_solver_for_keeps_every_setting_of_its_backend(name):
    options = LMOptions(solver=name, max_iter=17, tol=3e-5, damping=2e-3, jacobian="forward", linear_solver="lu",
                        scaling="marquardt", compact_every=3, lanes=32, narrow_tail=False, refill="host")
    solver = solver_for(options, bounds="transform")
    assert type(solver) is {"batched": BatchedLM, "jaxopt": JaxoptLM, "optimistix": OptimistixLM}[name]
    for field in dataclasses.fields(solver):
        want = "transform" if field.name == "bounds" else getattr(options, field.name)
        assert getattr(solver, field.name) == want, field.name


@pytest.mark.parametrize("options, message", [
    (LMOptions(), "must be resolved"), (LMOptions(solver="batched", damping=1e-3), "must be resolved"),
    (LMOptions(solver="nope", tol=1e-6, damping=1e-3), "unknown LM solver"),
    (LMOptions(solver="batched", tol=1e-6, damping=1e-3, scaling="auto"), "scaling"),
    (LMOptions(solver="batched", tol=1e-6, damping=1e-3, scaling="identity", refill="auto"), "refill"),
    (LMOptions(solver="jaxopt", tol=1e-6, damping=1e-3, jacobian="numeric"), "jacobian"),
])
def test_solver_for_refuses_unresolved_or_unknown_settings(options, message):
    with pytest.raises(ValueError, match=message):
        solver_for(options)


def test_solvers_and_calls_are_checked():
    with pytest.raises(ValueError, match="bounds"):
        BatchedLM(bounds="clip")
    with pytest.raises(ValueError, match="bounds"):
        solver_for(LMOptions(solver="jaxopt").resolved(), bounds="clip")
    problem = LeastSquares(decay_residual, np.zeros((2, 24), np.float32), shared=T)
    with pytest.raises(TypeError, match="solver"):
        least_squares(problem, LMOptions(solver="jaxopt").resolved(), np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[B, P\]"):
        least_squares(problem, JaxoptLM(), np.zeros(3, np.float32))


@pytest.mark.parametrize("solver", [BatchedLM(compact_every=0), BatchedLM(lanes=16), JaxoptLM(), OptimistixLM()],
                         ids=["batched-loop", "batched-lanes", "jaxopt", "optimistix"])
def test_iteration_cap_and_tolerance_reach_the_backend(rng, solver):
    """The solver's own ``max_iter`` caps every problem's iterations, and a tight tolerance fits the noise-free
    decays to their true parameters."""
    truth, y, x0 = _problems(rng, 12)
    problem = LeastSquares(decay_residual, y, jacobian=decay_jacobian, shared=T)
    capped = least_squares(problem, dataclasses.replace(solver, max_iter=2), x0)
    assert np.asarray(capped.iterations).max() <= 2 and not np.asarray(capped.converged).all()
    full = least_squares(problem, dataclasses.replace(solver, max_iter=100, tol=1e-8), x0)
    np.testing.assert_allclose(np.asarray(full.params), truth, atol=2e-4)
    assert np.asarray(full.converged).all()


def test_batched_settings_change_the_batched_fit(rng):
    """The damping term and the bounds mode are the batched backend's: each changes its iterations."""
    problem, x0 = _klobe(rng)
    base = BatchedLM(max_iter=30, tol=1e-4, damping=1e-4)
    plain = least_squares(problem, base, x0)
    for change in ({"scaling": "marquardt"}, {"bounds": "transform"}):
        other = least_squares(problem, dataclasses.replace(base, **change), x0)
        assert not np.array_equal(np.asarray(other.iterations), np.asarray(plain.iterations)), change
        assert np.asarray(other.converged).mean() > 0.9


@pytest.mark.parametrize("prefs, bounds_mode", [(LM_DEFAULTS, "project"), (LM_DEFAULTS, "transform"),
                                                ({"solver": "jaxopt"}, "project")])
def test_solve_batched_is_least_squares_with_every_argument(rng, prefs, bounds_mode):
    """``solve_batched`` (the LMOptions form) passes the problem's layout, bounds and the bounds mode on: the result
    of ``least_squares`` with the same problem and ``solver_for(options, bounds)``, bit for bit."""
    problem, x0 = _klobe(rng)
    options = LMOptions(max_iter=30).resolved(**prefs)
    got = solve_batched(problem.residual, x0, problem.data, options, jacobian_fn=problem.jacobian,
                        lower=problem.lower, upper=problem.upper, shared=problem.shared, broadcasting=True,
                        bounds=bounds_mode)
    assert _same(got, least_squares(problem, solver_for(options, bounds_mode), x0))
    assert np.asarray(got.converged).mean() > 0.9


def test_solve_batched_passes_the_residual_rows(rng):
    _, y, x0 = _problems(rng, 12)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    yp, shared = _padded(y, 17)
    options = LMOptions(solver="batched", max_iter=100, compact_every=2, lanes=16).resolved()
    got = solve_batched(_wdecay_b, x0, yp, options, shared=shared, jacobian_fn=_wdecay_jac_b, broadcasting=True,
                        residual_chunk=4, residual_rows=17)
    problem = LeastSquares(_wdecay_b, yp, jacobian=_wdecay_jac_b, shared=shared, broadcasting=True,
                           residual_chunk=4, residual_rows=17)
    assert _same(got, least_squares(problem, solver_for(options), x0))
    all_rows = least_squares(dataclasses.replace(problem, residual_rows=None), solver_for(options), x0)
    # The loss is the mean over the 17 real rows, not over all 40.
    np.testing.assert_allclose(np.asarray(got.loss), np.asarray(all_rows.loss) * 40 / 17, rtol=1e-5)


def test_batched_solve_inside_a_callers_jit(rng):
    """Inside a caller's ``jit`` the batched backend runs its one while loop (no lanes, no compiler options of its
    own): the fit of the concrete one-loop solve up to float round-off."""
    problem, x0 = _klobe(rng, n=16)
    solver = BatchedLM(max_iter=30, tol=1e-4, damping=1e-4)
    traced = jax.jit(lambda start: least_squares(problem, solver, start))(x0)
    loop = least_squares(problem, dataclasses.replace(solver, compact_every=0), x0)
    np.testing.assert_allclose(np.asarray(traced.loss), np.asarray(loop.loss), rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(np.asarray(traced.params), np.asarray(loop.params), atol=1e-3)
    assert np.asarray(traced.converged).mean() > 0.9
