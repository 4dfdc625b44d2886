"""Lafortune fits on all 81 x 81 Bonn samples: the merged samples are an exact reduction, and a lobe that LM
drives to its bound ``rho_s = 0`` comes back with the reparametrised bounds (the seam's ``bounds="transform"``)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import btfbench.models.lafortune as lafortune_module
from btfbench.data.directions import ubo2003
from btfbench.fitting.driver import resolved_fit_options
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.fitting.solvers.lm import solve_batched
from btfbench.models.lafortune import (Lafortune, cosine_weights, direction_products, exponent_bound,
                                       lafortune_jacobian, lafortune_residual, lafortune_value, merge_equal_samples)


def _bonn():
    """``q [6561, 3]``, ``w [6561]`` and the exponent bound of the Bonn sampling (views = lights, 81 each)."""
    s = ubo2003().vectors
    return direction_products(s, s), cosine_weights(81, s), exponent_bound(s)


def _broad_two_lobe_truth(rng, n_texels):
    """``[N, 11]`` two broad lobes per texel (n in 0.3-1.5, |C| ~ 2-5) like the fits of the corduroy material:
    the case where a lobe started from the standard shapes was switched off by the projected bounds."""
    cols = [(0.1, 0.3), (0.05, 0.2), (2, 5), (-2, 0), (-1.5, 1), (0.5, 1.5),
            (0.1, 0.3), (2.5, 4), (-0.3, 0.3), (0, 0.5), (0.3, 0.8)]
    return np.stack([rng.uniform(lo, hi, n_texels) for lo, hi in cols], axis=1)


def _values(truth, q, w):
    """``[M, N]`` float64 cosine-weighted values of ``truth [N, 11]`` at ``q [M, 3]``, ``w [M]``."""
    shared = (jnp.asarray(q, jnp.float32), jnp.asarray(w, jnp.float32))
    return np.asarray(lafortune_value(jnp.asarray(truth.T, jnp.float32), shared), np.float64)


def test_merged_samples_have_the_same_sum_of_squares(rng):
    """Every parameter vector has the same sum of squared residuals on the merged rows as on all samples, with
    the direction products at the float32 values the LM evaluates the model at, and the Bonn sampling merges
    6561 samples into 1463 groups (plus the row of the constants; mirror images share their products)."""
    q, w, _ = _bonn()
    lum = rng.uniform(0.0, 1.0, (len(q), 3))
    lum_g, q_g, w_g = merge_equal_samples(lum, q, w)
    assert lum_g.shape == (1464, 3) and q_g.shape == (1464, 3) and w_g.shape == (1464,)
    q, q_g = (np.asarray(np.asarray(a, np.float32), np.float64) for a in (q, q_g))  # what the solver sees
    x = np.asarray([[0.1, 0.3, -1.0, -1.0, 1.0, 8.0, 0.05, 1.0, 1.0, 0.9, 2.0],
                    [0.2, 0.1, 3.0, -0.5, 0.5, 1.0, 0.2, 3.0, 0.1, 0.2, 0.6],
                    [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.5, -1.1, -1.0, 1.0, 30.0]])
    for texel, xi in enumerate(x):
        full = np.sum((w * _np_bracket(xi, q) - lum[:, texel]) ** 2)
        merged = np.sum((w_g * _np_bracket(xi, q_g) - lum_g[:, texel]) ** 2)
        np.testing.assert_allclose(merged, full, rtol=1e-10)


def _np_bracket(x, q):
    """The Lafortune bracket ``rho_d + sum rho_s max(C . q, 0)^n`` in float64 numpy, ``x [11]``, ``q [M, 3]``."""
    y = np.full(len(q), x[0])
    for i in range(2):
        rho_s, cx, cy, cz, n = x[1 + 5 * i: 6 + 5 * i]
        y = y + rho_s * np.clip(q @ np.array([cx, cy, cz]), 0.0, None) ** n
    return y


@pytest.mark.slow
def test_lobe_driven_to_its_bound_comes_back(rng, monkeypatch):
    """Noise-free broad two-lobe texels from the standard starts: with the reparametrised bounds (the model's
    default) most texels are fitted to rounding and every lobe keeps rho_s > 0; with projection, lobes end at
    rho_s = 0 and the loss is many times higher.

    Slow-marked (``pytest -m slow`` runs it in its own, short process): late in the full default suite, XLA's
    CPU compiler crashed (segmentation fault) compiling the projected-bounds solve here, twice, with a fresh
    and with a warm compile cache, while the same test passed run alone and with tests/gpu, tests/fitting and
    tests/models before it (jax/jaxlib 0.10.2)."""
    q, w, n_max = _bonn()
    truth = _broad_two_lobe_truth(rng, 8)
    lum = _values(truth, q, w)
    model = Lafortune(lobes=2)
    x0, _ = model.initial_guesses(lum, q, w, n_max)
    options = resolved_fit_options(model, FitOptions(lm=LMOptions(max_iter=50)))
    scale = np.mean(lum ** 2, axis=0)
    x, loss, _, _, fallback = model._solve_starts(x0, lum, q, w, n_max, options, 81)
    relative = loss / scale
    assert not fallback.any()
    assert np.median(relative) < 1e-8, relative
    assert relative.max() < 1e-2, relative
    assert x[:, [1, 6]].min() > 0.0, x[:, [1, 6]]
    monkeypatch.setattr(lafortune_module, "BOUNDS", "project")
    _, loss_projected, _, _, _ = model._solve_starts(x0, lum, q, w, n_max, options, 81)
    assert relative.mean() < 0.1 * (loss_projected / scale).mean(), (relative, loss_projected / scale)


# every=0 (the one-loop solve, 19 s) is slow: `pytest -m slow` and CI run it; every=1 stays in the default suite.
@pytest.mark.parametrize("every", [pytest.param(0, marks=pytest.mark.slow), 1])
def test_transformed_bounds_hold_and_lanes_match_one_loop(rng, every):
    """``bounds="transform"`` on the batched backend: results inside the bounds, and the refilled lanes (rounds
    refilled by the host, lanes refilled on the device) give the single while loop's result."""
    q, w, n_max = _bonn()
    truth = _broad_two_lobe_truth(rng, 6)
    lum_g, q_g, w_g = merge_equal_samples(_values(truth, q, w), q, w)
    model = Lafortune(lobes=2)
    x0, _ = model.initial_guesses(lum_g, q_g, w_g, n_max)
    lower, upper = model.bounds(n_max)
    shared = (jnp.asarray(q_g, jnp.float32), jnp.asarray(w_g, jnp.float32))
    results = []
    for compact, refill in ((every, "host"), (3, "host"), (3, "device")):
        options = LMOptions(solver="batched", max_iter=30, compact_every=compact, lanes=16, refill=refill).resolved(
            tol=1e-6, damping=1e-3, scaling="marquardt")
        res = solve_batched(lafortune_residual, jnp.asarray(x0[0]), jnp.asarray(lum_g.T, jnp.float32), options,
                            jacobian_fn=lafortune_jacobian, lower=lower, upper=upper, shared=shared,
                            broadcasting=True, residual_chunk=243, bounds="transform")
        params = np.asarray(res.params)
        assert np.all(params >= lower - 1e-6) and np.all(params <= upper + 1e-4)
        assert not np.asarray(res.fallback).any()
        results.append(res)
    for other in results[1:]:
        np.testing.assert_allclose(np.asarray(results[0].loss), np.asarray(other.loss), rtol=1e-4, atol=1e-10)
        np.testing.assert_array_equal(np.asarray(results[0].iterations), np.asarray(other.iterations))


def test_unknown_bounds_mode_is_refused():
    options = LMOptions(solver="batched").resolved()
    with pytest.raises(ValueError, match="bounds"):
        solve_batched(lafortune_residual, jnp.zeros((1, 6)), jnp.zeros((1, 4)), options, bounds="clip")
