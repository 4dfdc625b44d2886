"""Lafortune lobes (McAllister et al. 2002): analytic Jacobian, recovery of known lobes, robustness."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.fitting.evaluation import reconstruct
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import get_model
from btfbench.models.lafortune import direction_products, lafortune_jacobian, lafortune_residual, lafortune_value
from btfbench.fitting.driver import fit_btf

VIEWS = [0, 3, 8, 14, 22, 31, 45, 60, 75]  # 9 views over all rings: enough to pin down 2 lobes, fast


def _known_btf(rng, n_texels=4):
    """Luminance-only BTF (grey RGB) from random forward + retro lobes with the pinned formula."""
    s = ubo2003()
    views = s.__class__(name="ubo2003[9]", theta=s.theta[VIEWS], phi=s.phi[VIEWS])
    q = direction_products(views.vectors, s.vectors)
    truth = []
    for _ in range(n_texels):
        truth.append([rng.uniform(0.02, 0.1),
                      rng.uniform(0.2, 0.6), -rng.uniform(0.8, 1.1), -rng.uniform(0.8, 1.1), rng.uniform(0.9, 1.1),
                      rng.uniform(5, 20),
                      rng.uniform(0.05, 0.2), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(0.6, 0.9),
                      rng.uniform(1, 4)])
    truth = np.asarray(truth, np.float32)
    lum = np.stack([np.asarray(lafortune_value(jnp.asarray(x), jnp.asarray(q, jnp.float32))) for x in truth], -1)
    data = np.repeat(lum.reshape(len(VIEWS), 81, 1, n_texels)[..., None], 3, axis=-1)
    return BTF(data.astype(np.float32), views, s, name="known-lafortune"), truth


def test_analytic_jacobian_matches_forward_mode(rng):
    q = jnp.asarray(rng.uniform(-1, 1, (60, 3)), jnp.float32)
    lum = jnp.asarray(rng.uniform(0, 1, 60), jnp.float32)
    x = jnp.asarray([0.1, 0.5, -0.8, -0.7, 0.9, 5.0, 0.3, 0.6, 0.5, 0.7, 2.5], jnp.float32)
    analytic = lafortune_jacobian(x, lum, q)
    forward = jax.jacfwd(lafortune_residual)(x, lum, q)
    np.testing.assert_allclose(analytic, forward, rtol=1e-4, atol=1e-5)


def test_jacobian_finite_at_clamp_and_huge_exponent():
    q = jnp.asarray([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [-1.0, 0.0, 0.0]], jnp.float32)
    x = jnp.asarray([0.0, 1.0, 30.0, 30.0, 30.0, 500.0], jnp.float32)
    assert np.all(np.isfinite(lafortune_jacobian(x, jnp.zeros(3), q)))
    assert np.all(np.isfinite(lafortune_value(x, q)))


@pytest.mark.parametrize("solver", ["jaxopt", "batched"])
def test_recovers_known_lobes(rng, solver):
    btf, truth = _known_btf(rng)
    fit = fit_btf(get_model("lafortune", lobes=2), btf, FitOptions(lm=LMOptions(solver=solver, max_iter=100)))
    y = reconstruct(fit, btf)
    np.testing.assert_allclose(y, btf.luminance(), atol=1e-4)
    assert fit.stats["converged"].mean() >= 0.75
    # The exponents are identifiable (rho_s and |C| trade off through rho_s |C|^n); match lobes by exponent.
    got_n = np.sort(fit.params["lobes"][0, :, :, 4], axis=-1)
    want_n = np.sort(truth[:, [5, 10]], axis=-1)
    np.testing.assert_allclose(got_n, want_n, rtol=1e-2)
    np.testing.assert_allclose(fit.params["rho_d"][0, :, 0], truth[:, 0], atol=1e-3)


def test_more_lobes_fit_no_worse(rng):
    btf, _ = _known_btf(rng, n_texels=3)
    losses = [fit_btf(get_model("lafortune", lobes=k), btf).stats["loss"] for k in (1, 2)]
    assert np.all(losses[1] <= losses[0] * (1 + 1e-5) + 1e-9), (losses[0], losses[1])  # per texel (nested start)


def test_synthetic_lafortune_material():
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
