"""Levenberg-Marquardt solves through ``solve_batched`` (``least_squares`` with resolved ``LMOptions``): backends
agree, batching changes nothing, bounds hold, bad problems stay isolated, the analytic Jacobian is really used by
jaxopt, unresolved settings are refused, backends are imported only when they run."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.fitting.solvers import batched_lm, bounds, jaxopt_lm, lm
from btfbench.fitting.solvers.lm import LOSS_NONFINITE, solve_batched
from btfbench.fitting.options import LMOptions

T = jnp.linspace(0.0, 2.0, 24, dtype=jnp.float32)


def decay_residual(x, y, t):
    """``x0 exp(-x1 t) + x2 - y`` (a well-posed 3-parameter problem)."""
    return x[0] * jnp.exp(-x[1] * t) + x[2] - y


def decay_jacobian(x, y, t):
    e = jnp.exp(-x[1] * t)
    return jnp.stack([e, -x[0] * t * e, jnp.ones_like(t)], axis=-1)


def _problems(rng, n):
    truth = np.stack([rng.uniform(1, 2, n), rng.uniform(0.5, 2, n), rng.uniform(0, 1, n)], axis=1)
    y = truth[:, :1] * np.exp(-truth[:, 1:2] * np.asarray(T)) + truth[:, 2:3]
    x0 = np.tile([1.0, 1.0, 0.0], (n, 1))
    return truth.astype(np.float32), y.astype(np.float32), x0.astype(np.float32)


def _solve(x0, y, **kw):
    """Solve with ``kw`` over the generic settings (``solve_batched`` takes resolved options only)."""
    options = LMOptions(**{"max_iter": 100, **kw}).resolved()
    return solve_batched(decay_residual, x0, y, options, jacobian_fn=decay_jacobian, shared=T)


@pytest.mark.parametrize("solver", lm.SOLVERS)
def test_recovers_known_parameters(rng, solver):
    truth, y, x0 = _problems(rng, 16)
    result = _solve(x0, y, solver=solver)
    np.testing.assert_allclose(np.asarray(result.params), truth, atol=2e-4)
    assert np.all(np.asarray(result.converged))
    assert np.all(np.asarray(result.loss) < 1e-8)
    assert not np.any(np.asarray(result.fallback))


def test_backends_agree(rng):
    _, y, x0 = _problems(rng, 8)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)  # a non-zero residual at the optimum
    ref = _solve(x0, y, solver="jaxopt")
    for solver in ("optimistix", "batched"):
        other = _solve(x0, y, solver=solver)
        np.testing.assert_allclose(np.asarray(other.params), np.asarray(ref.params), atol=1e-4, err_msg=solver)
        np.testing.assert_allclose(np.asarray(other.loss), np.asarray(ref.loss), rtol=1e-4, err_msg=solver)


def test_auto_means_jaxopt_here(rng):
    """``solver="auto"`` (the default) resolves to the reference backend for a model without a preference."""
    assert LMOptions().solver == "auto"
    assert LMOptions().resolved().solver == "jaxopt"
    _, y, x0 = _problems(rng, 4)
    auto, ref = _solve(x0, y), _solve(x0, y, solver="jaxopt")
    np.testing.assert_array_equal(np.asarray(auto.params), np.asarray(ref.params))
    np.testing.assert_array_equal(np.asarray(auto.iterations), np.asarray(ref.iterations))


@pytest.mark.parametrize("solver", ["jaxopt", "batched"])
def test_loop_equals_vmap(rng, solver):
    _, y, x0 = _problems(rng, 4)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    x0 = x0 + rng.normal(0, 0.2, x0.shape).astype(np.float32)
    batch = _solve(x0, y, solver=solver)
    # jaxopt's vmapped solve rounds differently at batch width 4 and 1 on some CPUs (7e-6 in the parameters on an
    # AMD EPYC host, within its stopping tolerance); the batched backend is elementwise across problems.
    atol = 3e-5 if solver == "jaxopt" else 1e-6
    for i in range(4):
        one = _solve(x0[i:i + 1], y[i:i + 1], solver=solver)
        np.testing.assert_allclose(np.asarray(one.params)[0], np.asarray(batch.params)[i], atol=atol, rtol=0)
        np.testing.assert_allclose(np.asarray(one.loss)[0], np.asarray(batch.loss)[i], atol=1e-6, rtol=0)


@pytest.mark.parametrize("lanes, every", [(16, 2), (32, 3), (1024, 2)])
def test_lanes_match_single_loop(rng, lanes, every):
    """Refilled lanes (fewer lanes than problems: refills, then the shrinking tail) carry each problem's own
    state and iteration count: the result is the one of a single while loop over the whole batch."""
    _, y, x0 = _problems(rng, 80)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    x0 = x0 + rng.normal(0, 0.3, x0.shape).astype(np.float32)
    plain = _solve(x0, y, solver="batched", compact_every=0, max_iter=30)
    laned = _solve(x0, y, solver="batched", compact_every=every, lanes=lanes, max_iter=30)
    assert np.ptp(np.asarray(plain.iterations)) > every  # problems finish in different rounds
    np.testing.assert_allclose(np.asarray(laned.params), np.asarray(plain.params), atol=1e-6, rtol=0)
    np.testing.assert_array_equal(np.asarray(laned.iterations), np.asarray(plain.iterations))
    np.testing.assert_array_equal(np.asarray(laned.converged), np.asarray(plain.converged))
    np.testing.assert_allclose(np.asarray(laned.loss), np.asarray(plain.loss), rtol=1e-5, atol=1e-9)
    assert np.asarray(plain.iterations).max() <= 30


def test_lanes_evaluate_starts_like_the_single_loop(rng):
    """The lanes evaluate each problem at its start in its first lane iteration (no initialisation of the whole
    batch): a start that is already stationary stops with 0 iterations and converged, a NaN problem with 0
    iterations and the fallback, the others as in the single while loop (which initialises all at once)."""
    truth, y, x0 = _problems(rng, 40)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    x0 = x0 + rng.normal(0, 0.3, x0.shape).astype(np.float32)
    exact = np.asarray(decay_residual(jnp.asarray(truth[3]), jnp.zeros(24), T))  # residual 0 at truth[3]
    y[3], x0[3] = exact, truth[3]
    y[11, 5] = np.nan
    plain = _solve(x0, y, solver="batched", compact_every=0, max_iter=30)
    laned = _solve(x0, y, solver="batched", compact_every=3, lanes=16, max_iter=30)
    for result in (plain, laned):
        iters, conv, fb = (np.asarray(result.iterations), np.asarray(result.converged), np.asarray(result.fallback))
        assert iters[3] == 0 and conv[3] and not fb[3]
        assert iters[11] == 0 and fb[11] and not conv[11]
        assert iters[~np.isin(np.arange(40), [3, 11])].min() > 0
    for name in ("iterations", "converged", "fallback"):
        np.testing.assert_array_equal(np.asarray(getattr(laned, name)), np.asarray(getattr(plain, name)), err_msg=name)
    np.testing.assert_allclose(np.asarray(laned.params), np.asarray(plain.params), atol=1e-6, rtol=0)
    np.testing.assert_allclose(np.asarray(laned.loss), np.asarray(plain.loss), rtol=1e-5, atol=1e-9)


def decay_residual_b(x, y, t):
    """:func:`decay_residual` broadcasting over a trailing batch dimension (``x [3, B]``, ``y [24, B]``)."""
    tt = t.reshape(t.shape + (1,) * (x.ndim - 1))
    return x[0] * jnp.exp(-x[1] * tt) + x[2] - y


def decay_jacobian_b(x, y, t):
    tt = t.reshape(t.shape + (1,) * (x.ndim - 1))
    e = jnp.exp(-x[1] * tt)
    return jnp.stack([e, -x[0] * tt * e, jnp.ones_like(e)], axis=1)


@pytest.mark.parametrize("every", [0, 2])
def test_broadcasting_functions_match_vmapped(rng, every):
    """``broadcasting=True`` (the batch-last functions called once on the batch) gives the vmapped result."""
    _, y, x0 = _problems(rng, 12)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    options = LMOptions(solver="batched", max_iter=100, compact_every=every, lanes=16).resolved()
    ref = solve_batched(decay_residual, x0, y, options, jacobian_fn=decay_jacobian, shared=T)
    bro = solve_batched(decay_residual_b, x0, y, options, jacobian_fn=decay_jacobian_b, shared=T,
                        broadcasting=True)
    # Same algorithm, different float32 rounding (one fused batch vs vmapped ops): on these noisy, flat minima
    # the stopping iteration may differ by one, so parameters agree to 5e-4 and losses to 1e-4 relative.
    np.testing.assert_allclose(np.asarray(bro.params), np.asarray(ref.params), atol=5e-4, rtol=0)
    np.testing.assert_allclose(np.asarray(bro.loss), np.asarray(ref.loss), rtol=1e-4)
    assert np.all(np.asarray(bro.converged))
    forward = dataclasses.replace(options, jacobian="forward")
    fwd_ref = solve_batched(decay_residual, x0, y, forward, shared=T)
    fwd = solve_batched(decay_residual_b, x0, y, forward, shared=T, broadcasting=True)
    np.testing.assert_allclose(np.asarray(fwd.params), np.asarray(fwd_ref.params), atol=5e-4, rtol=0)
    np.testing.assert_allclose(np.asarray(fwd.loss), np.asarray(ref.loss), rtol=1e-4)


@pytest.mark.parametrize("n", [1, 3, 8, 12, 13, 16, 17])
def test_linear_solve_batch_last(rng, n):
    """The unrolled Cholesky (n <= UNROLLED_MAX_PARAMS) and the LAPACK path (larger n, or LU) solve
    ``a [n, n, B] x = b [n, B]``; an indefinite matrix gives NaN (a rejected step), not an exception."""
    m = rng.normal(size=(5, n, n)).astype(np.float32)
    a = np.einsum("bij,bkj->bik", m, m) + n * np.eye(n, dtype=np.float32)
    b = rng.normal(size=(5, n)).astype(np.float32)
    want = np.linalg.solve(a.astype(np.float64), b.astype(np.float64)[..., None])[..., 0]
    a_t, b_t = jnp.asarray(np.moveaxis(a, 0, -1)), jnp.asarray(b.T)
    for method in ("cholesky", "lu"):
        got = np.asarray(batched_lm._linear_solve(a_t, b_t, method)).T
        np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-4, err_msg=method)
    indefinite = -jnp.broadcast_to(jnp.eye(n)[:, :, None], (n, n, 2))
    assert np.all(np.isnan(np.asarray(batched_lm._linear_solve(indefinite, jnp.ones((n, 2)), "cholesky"))))


def test_options_resolution():
    """``"auto"`` / ``None`` fields take the caller's preference, then the generic defaults; explicit fields stay."""
    from btfbench.fitting.options import GENERIC_LM

    generic = LMOptions().resolved()
    assert (generic.solver, generic.tol, generic.damping) == (GENERIC_LM["solver"], GENERIC_LM["tol"],
                                                              GENERIC_LM["damping"])
    pref = LMOptions().resolved(solver="batched", tol=1e-4)
    assert (pref.solver, pref.tol, pref.damping) == ("batched", 1e-4, GENERIC_LM["damping"])
    explicit = LMOptions(solver="jaxopt", tol=1e-8).resolved(solver="batched", tol=1e-4, damping=1e-2)
    assert (explicit.solver, explicit.tol, explicit.damping) == ("jaxopt", 1e-8, 1e-2)


@pytest.mark.parametrize("solver", lm.SOLVERS)
def test_bounds_are_respected(rng, solver):
    truth, y, x0 = _problems(rng, 6)
    lower = np.array([0.0, 0.0, -np.inf], np.float32)
    upper = np.array([np.inf, 0.4, np.inf], np.float32)  # every true decay rate is above 0.5
    result = solve_batched(decay_residual, x0, y, LMOptions(solver=solver, max_iter=100).resolved(),
                           jacobian_fn=decay_jacobian, lower=lower, upper=upper, shared=T)
    params = np.asarray(result.params)
    assert np.all(params[:, 1] <= 0.4 + 1e-6) and np.all(params[:, 1] >= 0.0)
    assert np.all(params[:, 0] >= 0.0)
    np.testing.assert_allclose(params[:, 1], 0.4, atol=1e-3)  # the bound is active at the solution


@pytest.mark.parametrize("solver", lm.SOLVERS)
def test_nan_problem_is_flagged_and_isolated(rng, solver):
    _, y, x0 = _problems(rng, 5)
    clean = _solve(x0, y, solver=solver)
    y_bad = y.copy()
    y_bad[2, 7] = np.nan
    bad = _solve(x0, y_bad, solver=solver)
    for name in ("params", "loss"):
        assert np.all(np.isfinite(np.asarray(getattr(bad, name))))
    fallback = np.asarray(bad.fallback)
    assert fallback.tolist() == [False, False, True, False, False]
    assert not bool(bad.converged[2])
    assert float(bad.loss[2]) == LOSS_NONFINITE
    np.testing.assert_array_equal(np.asarray(bad.params)[2], x0[2])
    keep = [0, 1, 3, 4]
    np.testing.assert_allclose(np.asarray(bad.params)[keep], np.asarray(clean.params)[keep], atol=1e-6, rtol=0)


def test_analytic_jacobian_is_used_by_jaxopt_and_agrees_with_forward(rng):
    calls = []

    def counting_jacobian(x, y, t):
        calls.append(1)  # runs at trace time only
        return decay_jacobian(x, y, t)

    _, y, x0 = _problems(rng, 3)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    analytic = solve_batched(decay_residual, x0, y, LMOptions(solver="jaxopt", jacobian="analytic").resolved(),
                             jacobian_fn=counting_jacobian, shared=T)
    assert calls, "jaxopt never called the analytic Jacobian"
    n_calls = len(calls)
    forward = solve_batched(decay_residual, x0, y, LMOptions(solver="jaxopt", jacobian="forward").resolved(),
                            jacobian_fn=counting_jacobian, shared=T)
    assert len(calls) == n_calls, "jacobian='forward' must not call the analytic Jacobian"
    np.testing.assert_allclose(np.asarray(analytic.params), np.asarray(forward.params), atol=1e-5)


def test_jaxopt_jac_fun_fix():
    """jaxopt 0.8.5 drops ``jac_fun`` when ``materialize_jac=True``; the backend's subclass keeps it."""
    solver = jaxopt_lm._JaxoptLM(residual_fun=decay_residual, jac_fun=decay_jacobian, materialize_jac=True,
                                 solver="cholesky")
    assert solver._jac_fun is decay_jacobian


def test_reparametrisation_round_trip_and_derivative():
    lo = jnp.array([0.0, -jnp.inf, 1.0, -jnp.inf])
    hi = jnp.array([2.0, 3.0, jnp.inf, jnp.inf])
    x = jnp.array([0.5, -4.0, 7.0, 1.5])
    z = bounds._to_z(x, lo, hi)
    back, dxdz = bounds._to_x(z, lo, hi)
    np.testing.assert_allclose(np.asarray(back), np.asarray(x), atol=1e-5)
    numeric = jax.jacfwd(lambda z: bounds._to_x(z, lo, hi)[0])(z)
    np.testing.assert_allclose(np.asarray(jnp.diag(numeric)), np.asarray(dxdz), atol=1e-6)


def test_rejects_unknown_solver():
    with pytest.raises(ValueError, match="unknown LM solver"):
        solve_batched(decay_residual, np.zeros((1, 3), np.float32), np.zeros((1, 24), np.float32),
                      LMOptions(solver="nope"), shared=T)


@pytest.mark.parametrize("options", [LMOptions(), LMOptions(solver="auto", tol=1e-6, damping=1e-3),
                                     LMOptions(solver="jaxopt", damping=1e-3),
                                     LMOptions(solver="batched", tol=1e-6)],
                         ids=["default", "auto", "tol-none", "damping-none"])
def test_refuses_unresolved_settings(options):
    """Solving resolves nothing: ``"auto"`` / ``None`` settings are the driver's to resolve."""
    with pytest.raises(ValueError, match="LM settings must be resolved by btfbench.fitting.driver"):
        solve_batched(decay_residual, np.zeros((1, 3), np.float32), np.zeros((1, 24), np.float32), options,
                      shared=T)


_LAZY_IMPORTS = textwrap.dedent("""
    import json, sys
    import jax.numpy as jnp
    import numpy as np
    from btfbench.fitting.options import LMOptions
    from btfbench.fitting.solvers.lm import solve_batched

    def residual(x, y, t):
        return x[0] * t + x[1] - y

    t = jnp.linspace(0.0, 1.0, 6)
    y = np.stack([2.0 * np.asarray(t) + 1.0] * 4).astype(np.float32)
    x0 = np.zeros((4, 2), np.float32)
    names = ("jaxopt", "optimistix", "btfbench.fitting.solvers.jaxopt_lm", "btfbench.fitting.solvers.optimistix_lm")
    seen = {"import": [n for n in names if n in sys.modules]}
    for every in (0, 2):  # one while loop, then the refilled lanes
        r = solve_batched(residual, x0, y, LMOptions(solver="batched", compact_every=every).resolved(), shared=t)
        assert np.allclose(np.asarray(r.params), [2.0, 1.0], atol=1e-3), r.params
    seen["batched"] = [n for n in names if n in sys.modules]
    r = solve_batched(residual, x0, y, LMOptions(solver="jaxopt").resolved(), shared=t)
    assert np.allclose(np.asarray(r.params), [2.0, 1.0], atol=1e-3), r.params
    seen["jaxopt"] = [n for n in names if n in sys.modules]
    print(json.dumps(seen))
""")


def test_backends_are_imported_only_when_they_run():
    """Importing ``solve_batched`` and running the batched backend loads neither jaxopt nor optimistix; running
    ``solver="jaxopt"`` loads jaxopt (and still not optimistix).  A fresh interpreter, so nothing else loaded
    them first."""
    proc = subprocess.run([sys.executable, "-c", _LAZY_IMPORTS], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen["import"] == []
    assert "jaxopt" not in seen["batched"] and "optimistix" not in seen["batched"], seen
    assert "jaxopt" in seen["jaxopt"] and "optimistix" not in seen["jaxopt"], seen


def _wdecay_b(x, y, shared):
    """Batch-last decay residual with row weights ``w`` (``shared = (t, w)``, ``[M]`` each): rows of weight 0 and
    data 0 have residual and Jacobian exactly 0 (``residual_rows`` padding)."""
    t, w = (a.reshape(a.shape + (1,) * (x.ndim - 1)) for a in shared)  # [M, 1] batch last, [M] for one problem
    return w * (x[0] * jnp.exp(-x[1] * t) + x[2]) - y


def _wdecay_jac_b(x, y, shared):
    t, w = (a.reshape(a.shape + (1,) * (x.ndim - 1)) for a in shared)
    e = jnp.exp(-x[1] * t)
    return jnp.stack([w * e, -w * x[0] * t * e, w * jnp.ones_like(e)], axis=1)


def _padded(y, rows: int):
    """``(y [B, rows], (t, w))`` of the first ``rows`` samples, then zero rows up to 40 (10 chunks of 4)."""
    t = np.zeros(40, np.float32)
    w = np.zeros(40, np.float32)
    t[:rows], w[:rows] = np.asarray(T)[:rows], 1.0
    yp = np.zeros((y.shape[0], 40), np.float32)
    yp[:, :rows] = y[:, :rows]
    return yp, (jnp.asarray(t), jnp.asarray(w))


@pytest.mark.parametrize("solver,every", [("batched", 0), ("batched", 2), ("jaxopt", 0)])
def test_residual_rows_padding_equals_the_unpadded_solve(rng, solver, every):
    """Rows after ``residual_rows`` (weight 0, data 0) change nothing: the same parameters and loss (the mean over
    the real rows) as the solve of the real rows alone, on the one-loop, lanes and jaxopt paths."""
    _, y, x0 = _problems(rng, 12)
    y = y + rng.normal(0, 0.01, y.shape).astype(np.float32)
    options = LMOptions(solver=solver, max_iter=100, compact_every=every, lanes=16).resolved()
    kw = dict(jacobian_fn=_wdecay_jac_b, broadcasting=True, residual_chunk=4)
    plain = solve_batched(_wdecay_b, x0, y, options, shared=(T, jnp.ones_like(T)), **kw)
    yp, shared = _padded(y, 24)
    padded = solve_batched(_wdecay_b, x0, yp, options, shared=shared, residual_rows=24, **kw)
    np.testing.assert_allclose(np.asarray(padded.params), np.asarray(plain.params), atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(padded.loss), np.asarray(plain.loss), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(padded.converged), np.asarray(plain.converged))


def test_residual_rows_share_one_compiled_program(rng):
    """Another row count padded to the same shape compiles nothing (the count of real chunks is traced)."""
    from btfbench.fitting.compile_clock import compile_clock

    _, y, x0 = _problems(rng, 12)
    options = LMOptions(solver="batched", max_iter=100, compact_every=2, lanes=16).resolved()
    kw = dict(jacobian_fn=_wdecay_jac_b, broadcasting=True, residual_chunk=4)
    yp, shared = _padded(y, 24)
    solve_batched(_wdecay_b, x0, yp, options, shared=shared, residual_rows=24, **kw)
    yp, shared = _padded(y, 17)
    with compile_clock() as clock:
        res = solve_batched(_wdecay_b, x0, yp, options, shared=shared, residual_rows=17, **kw)
    assert clock.compiles == 0
    assert np.all(np.isfinite(np.asarray(res.loss)))


@pytest.mark.parametrize("kw", [dict(residual_rows=0), dict(residual_rows=41),
                                dict(residual_rows=24, residual_chunk=None)])
def test_residual_rows_refused_out_of_range_or_without_chunks(rng, kw):
    _, y, x0 = _problems(rng, 4)
    yp, shared = _padded(y, 24)
    options = LMOptions(solver="batched", max_iter=10).resolved()
    with pytest.raises(ValueError, match="residual_rows"):
        solve_batched(_wdecay_b, x0, yp, options, shared=shared, jacobian_fn=_wdecay_jac_b, broadcasting=True,
                      **{"residual_chunk": 4, **kw})
