"""Lafortune lobes (McAllister et al. 2002) times the light's cosine: analytic Jacobian, recovery of known lobes
from data written with an independent formula, the exponent bound, legacy fits, robustness."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.fit import Fit
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.evaluation import reconstruct
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import get_model, model_of
from btfbench.models.lafortune import (coarse_rows, cosine_weights, direction_products, exponent_bound,
                                       lafortune_jacobian, lafortune_residual, lafortune_value)

VIEWS = [0, 3, 8, 14, 22, 31, 45, 60, 75]  # 9 views over all rings: enough to pin down 2 lobes, fast


def _independent_btf_values(truth, views, lights, cosine=True):
    """``[V, L, N]`` BTF luminance of Lafortune BRDFs, written here without ``btfbench.models.lafortune``.

    ``truth [N, 11]`` = (rho_d, then rho_s, Cx, Cy, Cz, n for 2 lobes); directions in the tangent frame (z =
    normal).  Y = (rho_d + sum_i rho_s,i * max(Cx lx vx + Cy ly vy + Cz lz vz, 0)^n_i) * max(lz, 0).
    """
    v = np.asarray(views, np.float64)
    lt = np.asarray(lights, np.float64)
    out = np.zeros((len(v), len(lt), len(truth)))
    for t, p in enumerate(np.asarray(truth, np.float64)):
        brdf = np.full((len(v), len(lt)), p[0])
        for i in range(2):
            rho_s, cx, cy, cz, n = p[1 + 5 * i: 6 + 5 * i]
            dot = cx * np.outer(v[:, 0], lt[:, 0]) + cy * np.outer(v[:, 1], lt[:, 1]) + cz * np.outer(v[:, 2], lt[:, 2])
            brdf += rho_s * np.clip(dot, 0.0, None) ** n
        out[:, :, t] = brdf * (np.maximum(lt[:, 2], 0.0)[None, :] if cosine else 1.0)
    return out


def _truth(rng, n_texels):
    rows = []
    for _ in range(n_texels):
        rows.append([rng.uniform(0.02, 0.1),
                     rng.uniform(0.2, 0.6), -rng.uniform(0.8, 1.1), -rng.uniform(0.8, 1.1), rng.uniform(0.9, 1.1),
                     rng.uniform(5, 20),
                     rng.uniform(0.05, 0.2), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(0.6, 0.9),
                     rng.uniform(1, 4)])
    return np.asarray(rows)


def _known_btf(rng, n_texels=4, views=VIEWS, cosine=True):
    """Grey BTF (one row of ``n_texels``) from random forward + retro lobes, by the independent formula."""
    s = ubo2003()
    vs = s.__class__(name=f"ubo2003[{len(views)}]", theta=s.theta[views], phi=s.phi[views])
    truth = _truth(rng, n_texels)
    lum = _independent_btf_values(truth, vs.vectors, s.vectors, cosine)
    data = np.repeat(lum.reshape(len(views), 81, 1, n_texels)[..., None], 3, axis=-1)
    return BTF(data.astype(np.float32), vs, s, name="known-lafortune"), truth


def _check_recovered(fit, btf, truth):
    y = reconstruct(fit, btf)
    np.testing.assert_allclose(y, btf.luminance(), atol=1e-4)
    # The exponents are identifiable (rho_s and |C| trade off through rho_s |C|^n); match lobes by exponent.
    got_n = np.sort(fit.params["lobes"][0, :, :, 4], axis=-1)
    want_n = np.sort(truth[:, [5, 10]], axis=-1)
    np.testing.assert_allclose(got_n, want_n, rtol=1e-2)
    np.testing.assert_allclose(fit.params["rho_d"][0, :, 0], truth[:, 0], atol=1e-3)


def test_model_values_match_the_independent_formula(rng):
    s = ubo2003()
    truth = _truth(rng, 3)
    want = _independent_btf_values(truth, s.vectors, s.vectors)  # [V, L, N]
    model = get_model("lafortune", lobes=2)
    for t, p in enumerate(truth):
        params = {"rho_d": p[:1], "lobes": p[1:].reshape(2, 5)}
        got = model.evaluate(params, s.vectors[None, :, :], s.vectors[:, None, :])
        np.testing.assert_allclose(np.asarray(got), want[:, :, t], rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("weighted", [False, True])
def test_analytic_jacobian_matches_forward_mode(rng, weighted):
    q = jnp.asarray(rng.uniform(-1, 1, (60, 3)), jnp.float32)
    shared = (q, jnp.asarray(rng.uniform(0, 1, 60), jnp.float32)) if weighted else q
    lum = jnp.asarray(rng.uniform(0, 1, 60), jnp.float32)
    x = jnp.asarray([0.1, 0.5, -0.8, -0.7, 0.9, 5.0, 0.3, 0.6, 0.5, 0.7, 2.5], jnp.float32)
    analytic = lafortune_jacobian(x, lum, shared)
    forward = jax.jacfwd(lafortune_residual)(x, lum, shared)
    np.testing.assert_allclose(analytic, forward, rtol=1e-4, atol=1e-5)


def test_broadcasting_equals_one_problem_calls(rng):
    """The batch-last form the batched LM calls (x ``[P, B]``) equals B one-problem calls."""
    q = jnp.asarray(rng.uniform(-1, 1, (50, 3)), jnp.float32)
    shared = (q, jnp.asarray(rng.uniform(0, 1, 50), jnp.float32))
    xs = jnp.asarray(_truth(rng, 5).T, jnp.float32)  # [P, B]
    lum = jnp.asarray(rng.uniform(0, 1, (50, 5)), jnp.float32)
    r = lafortune_residual(xs, lum, shared)
    j = lafortune_jacobian(xs, lum, shared)
    for b in range(5):
        np.testing.assert_allclose(r[:, b], lafortune_residual(xs[:, b], lum[:, b], shared), rtol=1e-6)
        np.testing.assert_allclose(j[:, :, b], lafortune_jacobian(xs[:, b], lum[:, b], shared), rtol=1e-6)


def test_jacobian_finite_at_clamp_and_huge_exponent():
    q = jnp.asarray([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [-1.0, 0.0, 0.0]], jnp.float32)
    x = jnp.asarray([0.0, 1.0, 30.0, 30.0, 30.0, 500.0], jnp.float32)
    assert np.all(np.isfinite(lafortune_jacobian(x, jnp.zeros(3), q)))
    assert np.all(np.isfinite(lafortune_value(x, q)))


@pytest.mark.parametrize("solver", ["jaxopt", "batched"])
def test_recovers_known_cosine_weighted_lobes(rng, solver):
    btf, truth = _known_btf(rng)
    fit = fit_btf(get_model("lafortune", lobes=2), btf, FitOptions(lm=LMOptions(solver=solver, max_iter=100)))
    _check_recovered(fit, btf, truth)
    assert fit.stats["converged"].mean() >= 0.75


@pytest.mark.slow  # 22 s: `pytest -m slow` and CI; test_lafortune_buckets.py runs this path by default
def test_recovers_through_the_coarse_path(rng):
    """27 views x 81 lights = 2187 samples per texel: the coarse (quarter of the samples) then full LM path."""
    btf, truth = _known_btf(rng, n_texels=3, views=list(range(0, 81, 3)))
    assert btf.n_views * btf.n_lights >= 2048
    fit = fit_btf(get_model("lafortune", lobes=2), btf, FitOptions(lm=LMOptions(max_iter=100)))
    _check_recovered(fit, btf, truth)


@pytest.mark.slow  # 12 s: the legacy cosine-free option; run by `pytest -m slow` and in CI
def test_without_cosine_option_fits_cosine_free_data(rng):
    """``cosine=False`` is the bracket alone: it recovers data written without the cosine, and the default
    model (with the cosine) does not fit that data to the same error."""
    btf, truth = _known_btf(rng, n_texels=2, cosine=False)
    opts = FitOptions(lm=LMOptions(max_iter=100))
    plain = fit_btf(get_model("lafortune", lobes=2, cosine=False), btf, opts)
    _check_recovered(plain, btf, truth)
    weighted = fit_btf(get_model("lafortune", lobes=2), btf, opts)
    assert weighted.stats["loss"].mean() > 100 * plain.stats["loss"].mean() + 1e-9


def test_fits_without_the_option_load_as_cosine_free():
    """A fit written before the ``cosine`` option existed evaluated the bracket alone."""
    params = {"rho_d": np.zeros((1, 1, 1), np.float32), "lobes": np.zeros((1, 1, 2, 5), np.float32)}
    old = Fit("lafortune", {"lobes": 2, "starts": 2, "nested": True}, params, None, ubo2003(), ubo2003(), False)
    assert model_of(old).cosine is False
    new = Fit("lafortune", {"lobes": 2, "cosine": True}, params, None, ubo2003(), ubo2003(), False)
    assert model_of(new).cosine is True


def test_exponent_bound_follows_the_light_spacing():
    bonn = exponent_bound(ubo2003().vectors)
    assert 70 < bonn < 90, bonn  # 15-degree spacing: FWHM >= 15 deg -> n <= ~80
    sparse = exponent_bound(ubo2003().vectors[::4])
    assert sparse < 0.7 * bonn, (sparse, bonn)


def test_fitted_exponents_stay_within_the_bound(rng):
    """Sparse lights: no lobe narrower than the light spacing, however LM would like to place one."""
    btf, _ = _known_btf(rng, n_texels=3)
    lights = list(range(0, 81, 4))
    sub = btf.subset(lights=lights)
    fit = fit_btf(get_model("lafortune", lobes=2), sub)
    bound = exponent_bound(sub.lights)
    assert fit.params["lobes"][..., 4].max() <= bound * (1 + 1e-6), (fit.params["lobes"][..., 4].max(), bound)


def test_coarse_rows_keep_a_quarter_of_every_view_and_light():
    rows = coarse_rows(81, 81)
    view, light = np.divmod(rows, 81)
    assert np.all(np.bincount(view, minlength=81) >= 20) and np.all(np.bincount(light, minlength=81) >= 20)
    assert abs(len(rows) - 81 * 81 / 4) <= 81
    one_view = coarse_rows(1, 60)
    np.testing.assert_array_equal(one_view, np.arange(0, 60, 4))


def test_cosine_weights_are_view_major():
    lights = ubo2003().vectors
    w = cosine_weights(3, lights)
    np.testing.assert_allclose(w.reshape(3, 81), np.tile(np.maximum(lights[:, 2], 0), (3, 1)))
    assert direction_products(ubo2003().vectors[:3], lights).shape == (3 * 81, 3)


def test_more_lobes_fit_no_worse(rng):
    btf, _ = _known_btf(rng, n_texels=3)
    losses = [fit_btf(get_model("lafortune", lobes=k), btf).stats["loss"] for k in (1, 2)]
    assert np.all(losses[1] <= losses[0] * (1 + 1e-5) + 1e-9), (losses[0], losses[1])  # per texel (nested start)


def test_synthetic_lafortune_material():
    """The synthetic ``lafortune`` material (data/synthetic/analytic.py, its own formula with the cosine)."""
    from btfbench.data import synthetic as synthetic
    btf = synthetic.generate("lafortune", texels=8, seed=1).subset(views=VIEWS, y=slice(0, 2), x=slice(0, 3))
    fit = fit_btf(get_model("lafortune", lobes=2), btf, FitOptions(lm=LMOptions(max_iter=100)))
    err = np.abs(reconstruct(fit, btf) - btf.luminance())
    assert err.mean() < 1e-3 * max(1e-6, float(btf.luminance().mean())) + 1e-5, err.mean()


def test_dark_and_nan_texels_are_finite(rng):
    btf, _ = _known_btf(rng, n_texels=3)
    btf.data[:, :, 0, 0] = 0.0
    btf.data[2, 5, 0, 1] = np.nan
    fit = fit_btf(get_model("lafortune"), btf)
    for arr in fit.params.values():
        assert np.all(np.isfinite(arr))
    assert fit.record["nonfinite_samples"] == 3
    assert np.all(np.isfinite(reconstruct(fit, btf)))
