"""Problems and solvers as values (:mod:`btfbench.fitting.solvers.problem`): each solver holds only its own
settings, and ``least_squares(problem, solver, x0)`` gives the seam's result bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from btfbench.fitting.options import LMOptions
from btfbench.fitting.solvers.lm import solve_batched
from btfbench.fitting.solvers.problem import BatchedLM, JaxoptLM, LeastSquares, OptimistixLM, least_squares, solver_for
from btfbench.models.klobe import LM_DEFAULTS, bounds, lobe_jacobian, lobe_residual


def _problem(rng, n=64, lights=30):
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


@pytest.mark.parametrize("prefs", [LM_DEFAULTS, {"solver": "jaxopt"}])
def test_least_squares_is_the_seam_bit_for_bit(rng, prefs):
    problem, x0 = _problem(rng)
    options = LMOptions(max_iter=30).resolved(**prefs)
    solver = solver_for(options)
    assert type(solver) is {"batched": BatchedLM, "jaxopt": JaxoptLM}[options.solver]
    got = least_squares(problem, solver, x0)
    want = solve_batched(problem.residual, x0, problem.data, options, jacobian_fn=problem.jacobian,
                         lower=problem.lower, upper=problem.upper, shared=problem.shared, broadcasting=True)
    for name in got._fields:
        np.testing.assert_array_equal(np.asarray(getattr(got, name)), np.asarray(getattr(want, name)), err_msg=name)
    assert np.asarray(got.converged).mean() > 0.9


def test_each_solver_holds_only_its_own_settings():
    batched = {f.name for f in dataclasses.fields(BatchedLM)}
    assert {"lanes", "refill", "compact_every", "narrow_tail", "scaling", "bounds"} <= batched
    for cls in (JaxoptLM, OptimistixLM):
        own = {f.name for f in dataclasses.fields(cls)}
        assert not own & {"lanes", "refill", "compact_every", "narrow_tail", "scaling", "bounds"}
    options = LMOptions().resolved(**LM_DEFAULTS)
    assert solver_for(options).lm_options() == options          # nothing lost on the way
    assert solver_for(options, bounds="transform").bounds == "transform"
    with pytest.raises(ValueError, match="resolved"):
        solver_for(LMOptions())
