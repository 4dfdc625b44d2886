"""PTM (Malzbender et al. 2001): exact biquadratics are reproduced; rank-deficient light sets stay finite."""

from __future__ import annotations

import numpy as np

from btfbench.data.directions import from_vectors, sph_to_vec, ubo2003
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model
from btfbench.models.ptm import ptm_basis


def test_exact_biquadratic_field(rng):
    model = get_model("ptm")
    lights = ubo2003().vectors
    coeffs = rng.normal(size=(3, 10, 6))  # [V, N, 6]
    lum = np.einsum("lp,vnp->vln", ptm_basis(lights), coeffs)
    params, stats = model.fit_chunk(lum.astype(np.float32), np.zeros((3, 3)), lights, FitOptions())
    np.testing.assert_allclose(params["coeffs"], coeffs, atol=1e-5)
    assert stats["loss"].shape == (3, 10) and np.all(stats["loss"] < 1e-10)
    assert np.all(stats["converged"]) and not np.any(stats["fallback"])
    y = np.asarray(model.evaluate({"coeffs": params["coeffs"][1, 4]}, lights, None))
    np.testing.assert_allclose(y, lum[1, :, 4], atol=1e-5)


def test_rank_deficient_light_set_is_minimum_norm(rng):
    """Lights in the x-z plane only (ly = 0): the v^2, uv and v columns vanish; lstsq gives the min-norm answer."""
    model = get_model("ptm")
    lights = sph_to_vec(np.array([0, 20, 40, 60, 20, 40, 60]), np.array([0, 0, 0, 0, 180, 180, 180]))
    s = from_vectors(lights)
    lum = rng.uniform(size=(1, len(s), 5)).astype(np.float32)
    params, stats = model.fit_chunk(lum, np.array([[0, 0, 1.0]]), s.vectors, FitOptions())
    c = params["coeffs"][0]
    assert np.all(np.isfinite(c))
    np.testing.assert_allclose(c[:, [1, 2, 4]], 0.0, atol=1e-6)
    expect = np.linalg.lstsq(ptm_basis(s.vectors), lum[0].astype(np.float64), rcond=None)[0].T
    np.testing.assert_allclose(c, expect, atol=1e-5)
    assert np.all(np.isfinite(stats["loss"]))


def test_every_order_reproduces_its_own_polynomial(rng):
    """Orders 1..4 fit an exact polynomial of their degree; the coefficients keep the pinned order-2 layout's
    place at order 2 and end with (u, v, 1) at every order."""
    from btfbench.models.ptm import ptm_exponents

    lights = ubo2003().vectors
    for order, count in ((1, 3), (2, 6), (3, 10), (4, 15)):
        model = get_model("ptm", order=order)
        assert model.param_shapes(81) == {"coeffs": (count,)}
        assert ptm_exponents(order)[-3:] == [(1, 0), (0, 1), (0, 0)]
        coeffs = rng.normal(size=(2, 7, count))
        lum = np.einsum("lp,vnp->vln", ptm_basis(lights, order), coeffs)
        params, stats = model.fit_chunk(lum.astype(np.float32), np.zeros((2, 3)), lights, FitOptions())
        np.testing.assert_allclose(params["coeffs"], coeffs, atol=2e-4)
        y = np.asarray(model.evaluate({"coeffs": params["coeffs"][0, 3]}, lights, None))
        np.testing.assert_allclose(y, lum[0, :, 3], atol=2e-4)
    assert ptm_exponents(2) == [(2, 0), (0, 2), (1, 1), (1, 0), (0, 1), (0, 0)]
    u, v = lights[:, 0], lights[:, 1]
    np.testing.assert_allclose(ptm_basis(lights, 3)[:, :4], np.stack([u ** 3, v ** 3, u * u * v, u * v * v], -1))


def test_a_higher_order_fits_a_real_reflectance_field_at_least_as_well(rng):
    """The orders nest (each basis holds the lower ones), so the training loss never grows with the order."""
    lights = ubo2003().vectors
    lum = (0.2 + np.maximum(lights[:, 2], 0)[None, :, None] ** 8 * rng.uniform(0.5, 1.0, (1, 1, 9)))
    losses = [float(get_model("ptm", order=o).fit_chunk(lum.astype(np.float32), np.zeros((1, 3)), lights,
                                                        FitOptions())[1]["loss"].mean()) for o in (1, 2, 3, 4)]
    assert all(b <= a * (1 + 1e-6) for a, b in zip(losses, losses[1:])), losses
    assert losses[-1] < 0.5 * losses[0], losses


def test_order_is_checked_and_labelled():
    import pytest

    assert get_model("ptm").label == "ptm" and get_model("ptm", order=3).label == "ptm(order=3)"
    for bad in (0, 5):
        with pytest.raises(ValueError, match="ptm.*order"):
            get_model("ptm", order=bad)
