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
