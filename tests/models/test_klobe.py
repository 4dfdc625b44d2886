"""The paper's non-linear k-lobe model (Meseth, Mueller, Klein 2003, eq. 1): evaluation, Jacobian, recovery of
known lobes, initialisation, robustness, monotonicity in k."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import btfbench.models
from btfbench.data.directions import ubo2003
from btfbench.fitting.solvers.lm import LOSS_NONFINITE
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.fitting.driver import fit_btf, resolved_fit_options
from btfbench.models.klobe import (KLobe, fit_fields, internal_to_pinned, klobe_luminance, lobe_jacobian,
                                   lobe_residual)

LIGHTS = ubo2003().vectors.astype(np.float32)


def _lm(**kw) -> LMOptions:
    """LM settings resolved as the driver resolves them for klobe (``fit_fields`` takes resolved options)."""
    return resolved_fit_options(KLobe(), FitOptions(lm=LMOptions(**kw))).lm


OPTIONS = _lm(solver="batched", max_iter=100, compact_every=0)  # one compiled shape per stage


def _np_luminance(lobes, lights):
    """The pinned formula in numpy: ``lobes`` ``[N, k, 4]``, ``lights`` ``[L, 3]`` -> ``[N, L]``."""
    dots = np.einsum("lc,nkc->nlk", lights.astype(np.float64), lobes[..., :3].astype(np.float64))
    return (np.clip(dots, 0, None) ** lobes[:, None, :, 3]).sum(-1)


def _known_lobes(rng, n):
    """Two lobes per field: broad (n 2..6, peak 0.25..0.45, <= 20 deg off the normal) and glossy (n 10..40,
    peak 0.2..0.5, 30..50 deg off the normal, at least 30 deg from the broad one)."""
    lobes = np.zeros((n, 2, 4))
    for i, (t0, t1, amp, expo) in enumerate([(0, 20, (0.25, 0.45), (2, 6)), (30, 50, (0.2, 0.5), (10, 40))]):
        theta = np.deg2rad(rng.uniform(t0, t1, n))
        phi = rng.uniform(0, 2 * np.pi, n) if i == 0 else phi0 + np.pi + rng.uniform(-0.5, 0.5, n)
        if i == 0:
            phi0 = phi
        axis = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
        peak, n_i = rng.uniform(*amp, n), rng.uniform(*expo, n)
        lobes[:, i, :3] = (peak ** (1 / n_i))[:, None] * axis
        lobes[:, i, 3] = n_i
    return lobes.astype(np.float32)


def _axes(lobes):
    return lobes[..., :3] / np.linalg.norm(lobes[..., :3], axis=-1, keepdims=True)


def test_registered_with_pinned_layout():
    model = btfbench.models.get_model("klobe", lobes=3)
    assert isinstance(model, KLobe) and model.per_view
    assert model.param_shapes(81) == {"lobes": (3, 4)}
    assert model.param_count(81) == 3 * 4 + 3
    assert "Meseth" in model.citation
    with pytest.raises(ValueError):
        KLobe(lobes=5)


def test_evaluate_matches_pinned_formula(rng):
    lobes = _known_lobes(rng, 6)
    lobes[0, 1, :3] *= -1.0  # a lobe facing away: clamped at 0
    want = _np_luminance(lobes, LIGHTS)
    got = jax.vmap(lambda p: KLobe(2).evaluate({"lobes": p}, LIGHTS, None))(jnp.asarray(lobes))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    huge = np.array([[[3.0, 0.0, 3.0, 250.0]]], np.float32)  # (dot)^n overflows float32: must stay finite
    assert np.all(np.isfinite(np.asarray(klobe_luminance(huge[:, None], LIGHTS[None]))))


@pytest.mark.parametrize("kappa", [None, 0.05])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_analytic_jacobian_matches_forward_mode(rng, k, kappa):
    """Also with ``kappa`` (the half-spacing peak bound, ``shared = (lights, kappa)``)."""
    theta = np.concatenate([[rng.normal(0, 0.4), rng.normal(0, 0.4), np.log(rng.uniform(0.2, 0.8)),
                             rng.uniform(1, 30)] for _ in range(k)]).astype(np.float32)
    y = rng.uniform(0, 1, len(LIGHTS)).astype(np.float32)
    shared = LIGHTS if kappa is None else (jnp.asarray(LIGHTS), jnp.asarray(kappa, jnp.float32))
    analytic = lobe_jacobian(jnp.asarray(theta), y, shared)
    forward = jax.jacfwd(lobe_residual)(jnp.asarray(theta), y, shared)
    np.testing.assert_allclose(np.asarray(analytic), np.asarray(forward), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("k", [1, 2, 4])
def test_residual_and_jacobian_broadcast_over_a_trailing_batch(rng, k):
    """The batched LM calls the residual and Jacobian once on ``theta [4k, B]``, ``y [L, B]``: the same numbers
    as per-field calls, laid out batch last (``[L, B]``, ``[L, 4k, B]``)."""
    b = 5
    theta = np.stack([np.concatenate([[rng.normal(0, 0.4), rng.normal(0, 0.4), np.log(rng.uniform(0.2, 0.8)),
                                       rng.uniform(1, 30)] for _ in range(k)]) for _ in range(b)]).astype(np.float32)
    y = rng.uniform(0, 1, (b, len(LIGHTS))).astype(np.float32)
    res = np.asarray(lobe_residual(jnp.asarray(theta.T), jnp.asarray(y.T), LIGHTS))
    jac = np.asarray(lobe_jacobian(jnp.asarray(theta.T), jnp.asarray(y.T), LIGHTS))
    assert res.shape == (len(LIGHTS), b) and jac.shape == (len(LIGHTS), 4 * k, b)
    for i in range(b):
        np.testing.assert_allclose(res[:, i], np.asarray(lobe_residual(theta[i], y[i], LIGHTS)), rtol=1e-6,
                                   atol=1e-7)
        np.testing.assert_allclose(jac[..., i], np.asarray(lobe_jacobian(theta[i], y[i], LIGHTS)), rtol=1e-6,
                                   atol=1e-7)


def test_record_stores_the_resolved_lm_options():
    """klobe's preferences fill the ``"auto"`` / ``None`` LM fields, and the fit record says what was used."""
    from btfbench.data.synthetic import generate
    from btfbench.models.klobe import LM_DEFAULTS

    btf = generate("klobe", texels=8, seed=0).subset(y=slice(0, 2), x=slice(0, 2))
    fit = fit_btf(KLobe(1), btf.subset(views=[0, 40]), FitOptions(lm=LMOptions(max_iter=20)))
    lm = fit.record["fit_options"]["lm"]
    assert (lm["solver"], lm["tol"], lm["damping"]) == (LM_DEFAULTS["solver"], LM_DEFAULTS["tol"],
                                                        LM_DEFAULTS["damping"])
    assert lm["max_iter"] == 20
    explicit = fit_btf(KLobe(1), btf.subset(views=[0]), FitOptions(lm=LMOptions(solver="jaxopt", tol=1e-6)))
    lm = explicit.record["fit_options"]["lm"]
    assert (lm["solver"], lm["tol"], lm["damping"]) == ("jaxopt", 1e-6, LM_DEFAULTS["damping"])


def test_fit_fields_takes_resolved_options(rng):
    """The model resolves nothing: unresolved LM settings reach the seam, which refuses them."""
    y = _np_luminance(_known_lobes(rng, 2), LIGHTS).astype(np.float32)
    with pytest.raises(ValueError, match="LM settings must be resolved"):
        fit_fields(y, LIGHTS, 1, LMOptions(max_iter=5))


def test_one_name_per_constant():
    """The exponent cap is ``btfbench.models.lobes.MAX_LOG`` for both lobe models; the dark threshold is the
    data core's ``DARK_LUMINANCE``."""
    from btfbench.data.chunks import DARK_LUMINANCE
    from btfbench.models import klobe, klobe_fit, lafortune, lobes

    assert klobe.MAX_LOG is lobes.MAX_LOG and lafortune.MAX_LOG is lobes.MAX_LOG and lobes.MAX_LOG == 80.0
    assert not hasattr(klobe, "DARK") and not hasattr(lafortune, "LOG_CAP")
    assert klobe_fit.DARK_LUMINANCE is DARK_LUMINANCE  # where the klobe fit reads it


def test_internal_to_pinned_preserves_the_function(rng):
    theta = np.array([[0.3, -0.2, np.log(0.4), 3.0, -0.5, 0.4, np.log(0.3), 25.0]], np.float32)
    scale = np.array([2.5], np.float32)
    internal = scale[0] * (np.asarray(lobe_residual(jnp.asarray(theta[0]), np.zeros(81, np.float32), LIGHTS)))
    pinned = np.asarray(internal_to_pinned(jnp.asarray(theta), jnp.asarray(scale)))
    np.testing.assert_allclose(_np_luminance(pinned, LIGHTS)[0], internal, rtol=1e-4, atol=1e-6)


def test_auto_solver_is_batched(rng):
    """klobe resolves the default ``solver="auto"`` to the batched backend (bit-identical results)."""
    y = _np_luminance(_known_lobes(rng, 8), LIGHTS).astype(np.float32)
    auto = fit_fields(y, LIGHTS, 2, _lm(max_iter=100, compact_every=0))
    batched = fit_fields(y, LIGHTS, 2, OPTIONS)
    np.testing.assert_array_equal(auto[0], batched[0])
    np.testing.assert_array_equal(auto[1]["iterations"], batched[1]["iterations"])


@pytest.mark.parametrize("solver", ["batched", "jaxopt"])
def test_recovers_known_two_lobes(rng, solver):
    truth = _known_lobes(rng, 24)
    y = _np_luminance(truth, LIGHTS).astype(np.float32)
    lobes, stats = fit_fields(y, LIGHTS, 2, _lm(solver=solver, max_iter=100))
    fitted = _np_luminance(lobes, LIGHTS)
    assert np.max(np.abs(fitted - y)) < 1e-3
    assert np.all(stats["converged"]) and not np.any(stats["fallback"])
    # Lobe order is the fit's own: match each true lobe to the closest fitted axis.
    cos = np.einsum("nic,njc->nij", _axes(truth.astype(np.float64)), _axes(lobes.astype(np.float64)))
    best = np.rad2deg(np.arccos(np.clip(cos.max(axis=2), -1, 1)))
    assert np.max(best) < 2.0, best


def test_fit_chunk_on_synthetic_klobe_material():
    from btfbench.data import synthetic as synthetic
    from btfbench.data.colour import luminance

    views = [0, 10, 30]
    btf = synthetic.generate("klobe", texels=8, seed=1)
    lum = np.stack([luminance(btf.data[v]).reshape(len(LIGHTS), -1) for v in views]).astype(np.float32)
    params, stats = KLobe(2, select="fixed").fit_chunk(lum, btf.view_sampling.vectors[views], btf.light_sampling.vectors,
                                      FitOptions(lm=OPTIONS))
    assert params["lobes"].shape == (3, 64, 2, 4)
    truth = btf.truth["lobes"][views].reshape(3, 64, 2, 4)
    want = _np_luminance(truth.reshape(-1, 2, 4), LIGHTS)
    got = _np_luminance(params["lobes"].reshape(-1, 2, 4), LIGHTS)
    assert np.max(np.abs(got - want)) < 1e-3
    assert stats["converged"].mean() > 0.95


def test_principal_init_beats_fixed_guess(rng):
    truth = _known_lobes(rng, 64)
    y = _np_luminance(truth, LIGHTS).astype(np.float32)
    options = _lm(solver="batched", max_iter=30, compact_every=0)
    _, principal = fit_fields(y, LIGHTS, 2, options, init="principal")
    _, fixed = fit_fields(y, LIGHTS, 2, options, init="fixed")
    # Noise-free data: a fit either reaches the global optimum (loss ~1e-14) or sticks in a local one.
    good_principal = np.mean(principal["loss"] < 1e-8)
    good_fixed = np.mean(fixed["loss"] < 1e-8)
    assert good_principal > good_fixed, (good_principal, good_fixed)
    assert np.mean(principal["loss"]) < np.mean(fixed["loss"])


def test_dark_saturated_and_nan_fields_stay_finite(rng):
    truth = _known_lobes(rng, 4)
    y = _np_luminance(truth, LIGHTS).astype(np.float32)
    y[0] = 0.0                # dark
    y[1] = 1.0                # saturated (constant)
    y[2, 5] = np.nan          # broken sample
    reference, ref_stats = fit_fields(y[3:], LIGHTS, 2, OPTIONS)
    lobes, stats = fit_fields(y, LIGHTS, 2, OPTIONS)
    assert np.all(np.isfinite(lobes))
    for value in stats.values():
        assert np.all(np.isfinite(value))
    assert stats["loss"][0] == 0.0 and stats["converged"][0] and not stats["fallback"][0]
    assert not stats["fallback"][1] and stats["loss"][1] < 0.05
    assert stats["fallback"][2] and not stats["converged"][2] and stats["loss"][2] == LOSS_NONFINITE
    np.testing.assert_allclose(lobes[3], reference[0], atol=1e-6)   # the bad field did not leak into others
    np.testing.assert_allclose(stats["loss"][3], ref_stats["loss"][0], atol=1e-9)


def test_more_lobes_never_fit_worse(rng):
    truth = _known_lobes(rng, 16)
    y = _np_luminance(truth, LIGHTS) + rng.normal(0, 0.01, (16, len(LIGHTS)))
    y = np.clip(y, 0, None).astype(np.float32)
    losses = [fit_fields(y, LIGHTS, k, OPTIONS)[1]["loss"] for k in (1, 2, 3, 4)]
    for fewer, more in zip(losses, losses[1:]):
        assert np.all(more <= fewer * (1 + 1e-5) + 1e-12), (fewer, more)
