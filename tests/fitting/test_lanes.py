"""The refilled lanes of the batched LM (``btfbench.fitting.solvers.lanes``): rounds whose lanes are gathered and
written back by small jits of their own give bit for bit the result of rounds that gather and scatter the
batch-first state of all problems inside their one jit (the scheduler before the rounds were made independent of
the batch size), the tail runs at two widths, and a solve of another batch size reuses the compiled rounds."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.fitting.codegen import fast_compile_jit
from btfbench.fitting.options import LMOptions
from btfbench.fitting.solvers import lanes
from btfbench.fitting.solvers.batched_lm import _lm_iterate, fresh_state_host
from btfbench.fitting.solvers.lm import solve_batched
from btfbench.fitting.solvers.problem import BatchedLM, LeastSquares, least_squares, solver_for
from btfbench.models.klobe import LM_DEFAULTS, bounds, lobe_jacobian, lobe_residual

T = jnp.linspace(0.0, 2.0, 24, dtype=jnp.float32)


def decay_residual(x, y, t):
    """``x0 exp(-x1 t) + x2 - y``, one problem."""
    return x[0] * jnp.exp(-x[1] * t) + x[2] - y


def _decay(rng, n):
    """``n`` noisy decay problems ``(x0 [n, 3], y [n, 24])`` from perturbed starts, bounded by ``[0, 5]``."""
    truth = np.stack([rng.uniform(1, 2, n), rng.uniform(0.5, 2, n), rng.uniform(0, 1, n)], axis=1)
    y = truth[:, :1] * np.exp(-truth[:, 1:2] * np.asarray(T)) + truth[:, 2:3] + rng.normal(0, 0.01, (n, 24))
    x0 = np.tile([1.0, 1.0, 0.0], (n, 1)) + rng.normal(0, 0.3, (n, 3))
    return x0.astype(np.float32), y.astype(np.float32)


def _klobe(rng, n, k=2, n_lights=40):
    """``n`` two-lobe klobe problems on normalised fields: ``(x0 [n, 4k], fields [n, L], shared, lower, upper)``."""
    lights = rng.normal(size=(n_lights, 3))
    lights[:, 2] = np.abs(lights[:, 2]) + 0.3
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    shared = (jnp.asarray(lights, jnp.float32), jnp.asarray(0.0, jnp.float32))
    truth = np.tile(np.array([0.0, 0.0, -0.5, 4.0], np.float32), (n, k)) + rng.normal(0, 0.2, (n, 4 * k))
    fields = np.asarray(lobe_residual(jnp.asarray(truth.T, jnp.float32), jnp.zeros((n_lights, n)), shared)).T
    fields = fields + rng.normal(0, 0.01, fields.shape)
    x0 = np.tile(np.array([0.0, 0.0, -1.0, 2.0], np.float32), (n, k)) + rng.normal(0, 0.1, (n, 4 * k))
    lower, upper = bounds(k, 10.0, 100.0)
    return x0.astype(np.float32), fields.astype(np.float32), shared, lower, upper


@fast_compile_jit(static_argnums=(0, 1, 2, 3, 4), donate_argnums=(5,))  # compiled like the lanes' rounds
def _round_in_jit(residual_fn, jacobian_fn, broadcasting, options, transform, full, index, data, shared, lower,
                  upper):
    """The reference round: gather problems ``index`` of the batch-first ``full`` state of all problems into
    batch-last lanes, iterate, scatter them back, all in one jit (compiled per batch size)."""
    def to_lanes(a):
        return jnp.moveaxis(a[index], 0, -1)

    state = _lm_iterate(residual_fn, jacobian_fn, broadcasting, options, jax.tree.map(to_lanes, full),
                        options.compact_every, jax.tree.map(to_lanes, data), shared, to_lanes(lower),
                        to_lanes(upper), transform)
    full = jax.tree.map(lambda f, part: f.at[index].set(jnp.moveaxis(part, -1, 0)), full, state)
    return full, state.done


def _reference(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared, lower, upper, transform):
    """:func:`lanes._solve_lm_compacted` with the rounds of :func:`_round_in_jit` (same schedule)."""
    statics = (residual_fn, jacobian_fn, broadcasting, options, transform)
    x0 = np.clip(np.asarray(x0), np.asarray(lower), np.asarray(upper))
    state = {"full": jax.tree.map(jnp.asarray, fresh_state_host(x0))}

    def run_round(index):
        state["full"], done = _round_in_jit(*statics, state["full"], jnp.asarray(index), data, shared, lower,
                                            upper)
        return done

    lanes._refill(np.zeros(x0.shape[0], bool), min(x0.shape[0], max(int(options.lanes), lanes.MIN_LANES)),
                  run_round, bool(options.narrow_tail))
    full = jax.tree.map(np.asarray, state["full"])
    x = np.asarray(lanes._to_x_jit(full.x, lower, upper)) if transform else full.x
    return lanes._finish(lanes._residual_count(residual_fn, x0, data, shared), x0, x, full.iters, full.converged,
                         np.asarray(lower), np.asarray(upper), full.cost, full.cost0)


def _assert_identical(a, b):
    for name in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)


@pytest.mark.parametrize("transform", [False, True])
@pytest.mark.parametrize("n_lanes, every", [(16, 2), (256, 3)])
def test_rounds_equal_rounds_inside_one_jit_vmapped(rng, n_lanes, every, transform):
    """One-problem (vmapped) functions, projected and transformed bounds, refills (and with 256 lanes the tail at
    64): bit for bit the reference."""
    x0, y = _decay(rng, 300)
    options = BatchedLM(max_iter=40, compact_every=every, lanes=n_lanes)
    lower = jnp.broadcast_to(jnp.zeros(3, jnp.float32), x0.shape)
    upper = jnp.broadcast_to(jnp.full(3, 5.0, jnp.float32), x0.shape)
    args = (decay_residual, None, 0, options, jnp.asarray(x0), jnp.asarray(y), T, lower, upper, transform)
    result = lanes._solve_lm_compacted(*args)
    assert np.ptp(np.asarray(result.iterations)) > every  # problems finish in different rounds
    _assert_identical(result, _reference(*args))


@pytest.mark.slow  # 11-15 s: `pytest -m slow` and CI; the vmapped cases above check the same rounds by default
def test_rounds_equal_rounds_inside_one_jit_klobe(rng):
    """klobe's broadcasting residual and Jacobian (k = 2, P = 8), refills and the shrinking tail: bit for bit the
    reference, and the same result through the seam with ``refill="host"``."""
    x0, fields, shared, lower, upper = _klobe(rng, 600)
    options = solver_for(LMOptions(max_iter=50, compact_every=4, lanes=256).resolved(**LM_DEFAULTS))
    lower_b, upper_b = jnp.broadcast_to(lower, x0.shape), jnp.broadcast_to(upper, x0.shape)
    args = (lobe_residual, lobe_jacobian, 1, options, jnp.asarray(x0), jnp.asarray(fields), shared, lower_b,
            upper_b, False)
    result = lanes._solve_lm_compacted(*args)
    assert np.ptp(np.asarray(result.iterations)) > 4
    _assert_identical(result, _reference(*args))
    problem = LeastSquares(lobe_residual, fields, jacobian=lobe_jacobian, shared=shared, lower=lower, upper=upper,
                           broadcasting=True)
    _assert_identical(result, least_squares(problem, dataclasses.replace(options, refill="host"), x0))


def test_tail_widths():
    """The tail runs at the full width and at a quarter of it when that has at least 64 lanes: two compiled widths
    at most (klobe's 1024 and 256, Lafortune's 64)."""
    assert [lanes._bucket(n, 1024) for n in (1024, 257, 256, 10)] == [1024, 1024, 256, 256]
    assert [lanes._bucket(n, 64) for n in (64, 10)] == [64, 64]
    assert lanes._bucket(10, 256) == 64
    assert [lanes._bucket(n, 1024, narrow_tail=False) for n in (1024, 10)] == [1024, 1024]


def test_without_narrow_tail_one_width_runs_and_no_program_is_added(rng, monkeypatch):
    """``narrow_tail=False`` keeps the tail at the full width (one compiled width instead of two), gives bit for
    bit the reference on the same schedule, and shares the programs of ``narrow_tail=True`` (the flag is host
    scheduling only, not part of any program's key)."""
    x0, y = _decay(rng, 700)
    lower = jnp.broadcast_to(jnp.zeros(3, jnp.float32), x0.shape)
    upper = jnp.broadcast_to(jnp.full(3, 5.0, jnp.float32), x0.shape)
    base = BatchedLM(max_iter=40, compact_every=2, lanes=256)
    widths = []
    real = lanes._lm_lanes

    def recording(*args):
        widths.append(args[5].x.shape[0])  # the lanes' batch-first state
        return real(*args)

    monkeypatch.setattr(lanes, "_lm_lanes", recording)
    results = {}
    for narrow in (True, False):
        options = dataclasses.replace(base, narrow_tail=narrow)
        args = (decay_residual, None, 0, options, jnp.asarray(x0), jnp.asarray(y), T, lower, upper, False)
        widths.clear()
        results[narrow] = lanes._solve_lm_compacted(*args)
        assert sorted(set(widths)) == ([64, 256] if narrow else [256])
        if narrow:
            compiled = real._cache_size()
        assert real._cache_size() == compiled
        _assert_identical(results[narrow], _reference(*args))
    # The widths change only the last bits (which can move where a problem stops: compare the costs).
    # Measured: 4 of 700 problems stopped at another iteration, parameters within 1.1e-5, losses within 2e-10.
    same = np.asarray(results[True].iterations) == np.asarray(results[False].iterations)
    assert same.mean() >= 0.98
    np.testing.assert_allclose(np.asarray(results[True].params), np.asarray(results[False].params), atol=1e-4)
    np.testing.assert_allclose(np.asarray(results[True].loss), np.asarray(results[False].loss), rtol=1e-3, atol=1e-8)


def test_rounds_compile_once_per_lane_width_whatever_the_batch(rng):
    """A second solve of another batch size (same parameters and data shape per problem) compiles no round: the
    rounds are compiled per lane width, not per batch size."""
    options = BatchedLM(max_iter=40, compact_every=2, lanes=64, refill="host")
    for n in (200, 300):
        x0, y = _decay(rng, n)
        least_squares(LeastSquares(decay_residual, y, shared=T), options, x0)
        if n == 200:
            compiled = lanes._lm_lanes._cache_size()
    assert lanes._lm_lanes._cache_size() == compiled


def test_rounds_take_tol_max_iter_and_compact_every_as_traced_values(rng):
    """Solves that differ only in ``tol``, ``max_iter`` and ``compact_every`` (Lafortune's coarse and full stages,
    its small and large calls) run one compiled round, and each gives bit for bit the reference, whose rounds
    have the three compiled in as constants."""
    x0, y = _decay(rng, 300)
    lower = jnp.broadcast_to(jnp.zeros(3, jnp.float32), x0.shape)
    upper = jnp.broadcast_to(jnp.full(3, 5.0, jnp.float32), x0.shape)
    base = BatchedLM(max_iter=40, compact_every=2, lanes=64)
    runs = []
    for i, (max_iter, tol, every) in enumerate([(40, 1e-6, 2), (7, 1e-3, 3), (25, 1e-4, 1), (40, 1e-6, 5)]):
        options = dataclasses.replace(base, max_iter=max_iter, tol=tol, compact_every=every)
        args = (decay_residual, None, 0, options, jnp.asarray(x0), jnp.asarray(y), T, lower, upper, True)
        result = lanes._solve_lm_compacted(*args)
        if i == 0:
            compiled = lanes._lm_lanes._cache_size()
        assert lanes._lm_lanes._cache_size() == compiled
        assert int(np.max(np.asarray(result.iterations))) <= max_iter
        runs.append((args, result))
    for args, result in runs:  # the reference compiles its own rounds per tol, so it runs after the counts
        _assert_identical(result, _reference(*args))
    results = [result for _, result in runs]
    # The values do reach the solve: the cap and the tolerance change the result; the rounds' length does not
    # (each problem's iterations are its own, whichever lanes it shares a round with).
    assert int(np.max(np.asarray(results[1].iterations))) == 7
    assert not np.array_equal(np.asarray(results[0].params), np.asarray(results[2].params))
    _assert_identical(results[0], results[3])


# --- lanes refilled on the device (BatchedLM.refill = "device") -------------------------------------------------


def _decay_args(rng, n, options, transform, stationary=()):
    """Decay problems as ``_solve_lm_*`` takes them; the problems ``stationary`` get data equal to the model at
    their start (zero residual: done at their first evaluation, 0 iterations)."""
    x0, y = _decay(rng, n)
    x0 = np.clip(x0, 0.0, 5.0)
    for i in stationary:
        y[i] = np.asarray(decay_residual(jnp.asarray(x0[i]), jnp.zeros(24, jnp.float32), T))
    lower = jnp.broadcast_to(jnp.zeros(3, jnp.float32), x0.shape)
    upper = jnp.broadcast_to(jnp.full(3, 5.0, jnp.float32), x0.shape)
    return (decay_residual, None, 0, options, jnp.asarray(x0), jnp.asarray(y), T, lower, upper, transform)


def _assert_close(device, host, same_iterations=0.98, params=True):
    """Each problem solved as in the host's rounds: the same iterations for almost all problems (the last bits of
    other fusions can move where one stops), and where they are the same, losses to round-off (and parameters,
    unless ``params=False``: in klobe's flat directions round-off moves them further); the mean loss within 1e-4
    relative."""
    same = np.asarray(device.iterations) == np.asarray(host.iterations)
    assert same.mean() >= same_iterations, same.mean()
    if params:
        np.testing.assert_allclose(np.asarray(device.params)[same], np.asarray(host.params)[same], atol=1e-4)
    np.testing.assert_allclose(np.asarray(device.loss)[same], np.asarray(host.loss)[same], rtol=1e-3, atol=1e-8)
    assert np.mean(np.asarray(device.converged) == np.asarray(host.converged)) >= same_iterations
    np.testing.assert_allclose(np.mean(np.asarray(device.loss)), np.mean(np.asarray(host.loss)), rtol=1e-4)


@pytest.mark.parametrize("transform", [False, True])
@pytest.mark.parametrize("n, n_lanes, tail", [(40, 64, []), (300, 16, []), (700, 256, [64])])
def test_device_refill_solves_every_problem_as_the_host_rounds(rng, monkeypatch, n, n_lanes, tail, transform):
    """Every problem is solved once, as the host's rounds solve it: fewer problems than lanes (one width, no
    refill), 300 problems on 16 lanes (refilled many times; 16 / 4 is below TAIL_MIN_LANES, so the loop runs to
    the end) and 700 on 256 (refills, then the last 64 or fewer on the host at 64 lanes); problems stationary at
    their start (in the first lanes, a refilled lane and the last problem) finish at their first evaluation,
    with 0 iterations (projected bounds)."""
    stationary = (0, 1, n // 2, n - 1)
    host_options = BatchedLM(max_iter=40, compact_every=2, lanes=n_lanes)
    device_options = dataclasses.replace(host_options, refill="device")
    host = lanes._solve_lm_compacted(*_decay_args(np.random.default_rng(5), n, host_options, transform, stationary))
    widths = []
    real = lanes._lm_lanes
    monkeypatch.setattr(lanes, "_lm_lanes", lambda *a: widths.append(a[5].x.shape[0]) or real(*a))
    args = _decay_args(np.random.default_rng(5), n, device_options, transform, stationary)
    device = lanes._solve_lm_device(*args)
    assert widths == tail
    iterations = np.asarray(device.iterations)
    # With the transform they start at x(z(x0)), x0 to round-off, where the residual is no longer exactly 0.
    assert np.all(iterations[list(stationary)] <= (1 if transform else 0))
    np.testing.assert_allclose(np.asarray(device.params)[list(stationary)], np.asarray(args[4])[list(stationary)],
                               rtol=1e-5 if transform else 0, atol=1e-7 if transform else 0)
    others = np.setdiff1d(np.arange(n), stationary)
    assert iterations[others].min() >= 1 and iterations.max() <= 40
    assert np.ptp(iterations[others]) > 2  # problems finish at different iterations: lanes are refilled
    _assert_close(device, host)


def test_device_refill_through_the_seam_and_for_klobe(rng, monkeypatch):
    """``refill="device"`` (the default) reaches the device loop through ``solve_batched``; on klobe's
    broadcasting residual and Jacobian (k = 2, P = 8; refills and the narrow tail) it solves each problem as the
    host's rounds do."""
    assert LMOptions().resolved(**LM_DEFAULTS).refill == "device"
    assert LMOptions().resolved().refill == "device"
    assert LMOptions(refill="host").resolved(**LM_DEFAULTS).refill == "host"
    x0, fields, shared, lower, upper = _klobe(rng, 1500)
    options = LMOptions(max_iter=50, lanes=256).resolved(**LM_DEFAULTS)
    calls = []
    real = lanes._solve_lm_device
    monkeypatch.setattr(lanes, "_solve_lm_device", lambda *a, **kw: calls.append(a[4].shape) or real(*a, **kw))
    device = solve_batched(lobe_residual, x0, fields, options, jacobian_fn=lobe_jacobian, lower=lower, upper=upper,
                           shared=shared, broadcasting=True)
    assert calls == [(1500, 8)]
    host = solve_batched(lobe_residual, x0, fields, dataclasses.replace(options, refill="host"),
                         jacobian_fn=lobe_jacobian, lower=lower, upper=upper, shared=shared, broadcasting=True)
    assert len(calls) == 1
    assert np.ptp(np.asarray(device.iterations)) > 4
    # Measured: 2 of 1500 problems stopped at another iteration; 17 moved a parameter by more than 1e-4 (at most
    # 0.16, along flat directions), their losses within 6.3e-4 relative, their models within 2.7e-4 of the field
    # maximum.
    _assert_close(device, host, same_iterations=0.99, params=False)

    def model(result):
        return np.asarray(lobe_residual(jnp.asarray(np.asarray(result.params).T), jnp.zeros(fields.T.shape), shared)).T

    np.testing.assert_allclose(model(device) / fields.max(axis=1, keepdims=True),
                               model(host) / fields.max(axis=1, keepdims=True), rtol=0, atol=2e-3)


def test_device_refill_compiles_once_per_batch_size_with_traced_limits(rng):
    """The device loop is compiled per batch size (it holds every problem): a second solve of the same size with
    another tolerance and iteration cap compiles nothing (both traced; the cap reaches the solve), a third of
    another size compiles once more."""
    base = BatchedLM(max_iter=40, lanes=16, refill="device")
    runs = []
    for n, max_iter, tol in ((200, 40, 1e-6), (200, 6, 1e-3), (300, 40, 1e-6)):
        options = dataclasses.replace(base, max_iter=max_iter, tol=tol)
        x0, y = _decay(np.random.default_rng(1), n)
        runs.append(least_squares(LeastSquares(decay_residual, y, shared=T), options, x0))
        if len(runs) == 1:
            compiled = lanes._device_lanes._cache_size()
        if len(runs) == 2:
            assert lanes._device_lanes._cache_size() == compiled
    assert lanes._device_lanes._cache_size() == compiled + 1
    assert int(np.max(np.asarray(runs[1].iterations))) == 6
    assert int(np.max(np.asarray(runs[0].iterations))) > 6


@pytest.mark.parametrize("transform", [False, True])
def test_device_refill_pads_to_a_compiled_batch_bit_for_bit(rng, monkeypatch, transform):
    """A solve of fewer problems runs the loop compiled for a larger batch (up to SHARE_BATCH_FACTOR times
    theirs), its problems padded: no new loop is compiled, and each problem's result is the one of the solve
    compiled for its own count, bit for bit (refills, a narrow tail on the host, stationary problems); with
    the sharing off (factor 1) the smaller count compiles a loop of its own."""
    options = dataclasses.replace(BatchedLM(max_iter=40, lanes=256), refill="device")
    small = _decay_args(np.random.default_rng(3), 700, options, transform, stationary=(0, 350))
    monkeypatch.setattr(lanes, "_BATCH_ROWS", {})
    monkeypatch.setattr(lanes, "SHARE_BATCH_FACTOR", 1)
    own = lanes._solve_lm_device(*small)
    compiled = lanes._device_lanes._cache_size()
    monkeypatch.setattr(lanes, "SHARE_BATCH_FACTOR", 4)
    lanes._solve_lm_device(*_decay_args(np.random.default_rng(4), 2000, options, transform))
    assert lanes._device_lanes._cache_size() == compiled + 1
    rows = []
    real = lanes._device_lanes
    monkeypatch.setattr(lanes, "_device_lanes", lambda *a: rows.append(a[7].shape[0]) or real(*a))
    padded = lanes._solve_lm_device(*small)
    assert rows == [2000] and real._cache_size() == compiled + 1
    for name in ("params", "iterations", "converged", "loss", "fallback"):
        np.testing.assert_array_equal(np.asarray(getattr(padded, name)), np.asarray(getattr(own, name)), err_msg=name)
    assert np.asarray(padded.params).shape == (700, 3)
    iterations = np.asarray(padded.iterations)
    assert np.delete(iterations, [0, 350]).min() >= 1 and np.ptp(iterations) > 2  # every problem solved, the last too
    # More than SHARE_BATCH_FACTOR times fewer: its own batch.
    lanes._solve_lm_device(*_decay_args(np.random.default_rng(5), 400, options, transform))
    assert rows[-1] == 400


def test_refill_must_be_resolved():
    """An unresolved or unknown ``refill`` is refused with ValueError naming it, by the solver and by
    ``solve_batched``'s ``LMOptions``, before any solve."""
    x0, y = _decay(np.random.default_rng(0), 8)
    for bad in ("auto", "gpu"):
        with pytest.raises(ValueError, match="refill"):
            BatchedLM(refill=bad)
        options = dataclasses.replace(LMOptions(solver="batched").resolved(), refill=bad)
        with pytest.raises(ValueError, match="refill"):
            solve_batched(decay_residual, x0, y, options, shared=T)


def test_residual_count_is_traced_once_per_function_and_shapes(rng, monkeypatch):
    """The lanes' residual count: the residual's length, traced once per residual function and shapes (it had been
    traced in every solve), and traced every time for a leaf that cannot be hashed."""
    x0, y = _decay(rng, 8)
    traces = []

    def counted(x, y, t):
        traces.append(1)
        return decay_residual(x, y, t)

    assert lanes._residual_count(counted, x0, jnp.asarray(y), T) == 24
    assert lanes._residual_count(counted, x0 + 1.0, jnp.asarray(y) * 2.0, T + 1.0) == 24  # other values
    assert len(traces) == 1
    assert lanes._residual_count(counted, x0[:4], jnp.asarray(y)[:4, :12], T[:12]) == 12  # other shapes
    assert len(traces) == 2

    class Unhashable:
        __hash__ = None

    def with_flag(x, y, shared):
        traces.append(1)
        return decay_residual(x, y, shared[0])

    for _ in range(2):
        assert lanes._residual_count(with_flag, x0, jnp.asarray(y), (T, Unhashable())) == 24
    assert len(traces) == 4
