"""pca: all components reproduce the field exactly; fewer components are monotonically worse; streaming."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import sph_to_vec, ubo2003, nearest4
from btfbench.fitting.evaluation import reconstruct, score
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model
from btfbench.fitting.driver import fit_btf


def _btf(rng):
    """Smooth, texel-varying fields (a few latent factors plus noise) so components matter in order."""
    s = ubo2003()
    n_tex = 36
    lights = s.vectors
    factors = np.stack([np.ones(81), lights[:, 2], lights[:, 0], lights[:, 1] ** 2, lights[:, 0] * lights[:, 1]])
    w = rng.uniform(0.1, 1.0, size=(3, n_tex, 5)) * np.array([1.0, 0.5, 0.3, 0.2, 0.1])
    lum = np.einsum("vnk,kl->vln", w, factors) + 0.01 * rng.normal(size=(3, 81, n_tex))
    data = np.repeat(lum.reshape(3, 81, 6, 6)[..., None], 3, axis=-1).astype(np.float32)
    views = s.__class__(name="3views", theta=s.theta[[0, 7, 40]], phi=s.phi[[0, 7, 40]])
    return BTF(data, views, s, name="latent")


def test_all_components_exact(rng):
    btf = _btf(rng)
    fit = fit_btf(get_model("pca", components=81), btf)
    y = reconstruct(fit, btf)
    np.testing.assert_allclose(y, btf.luminance(), atol=1e-5)


def test_fewer_components_monotonically_worse(rng):
    btf = _btf(rng)
    errors = [score(btf, fit_btf(get_model("pca", components=c), btf))["rmse"] for c in (1, 2, 3, 5, 10, 30)]
    assert all(a >= b - 1e-9 for a, b in zip(errors, errors[1:])), errors
    assert errors[0] > 2 * errors[-1]


def test_streaming_matches_one_chunk(rng):
    btf = _btf(rng)
    model = get_model("pca", components=4)
    one = reconstruct(fit_btf(model, btf, FitOptions(chunk_texels=10_000)), btf)
    tiny = reconstruct(fit_btf(model, btf, FitOptions(chunk_texels=1)), btf)
    np.testing.assert_allclose(tiny, one, atol=1e-5)


def test_interpolated_light_uses_nearest4(rng):
    btf = _btf(rng)
    model = get_model("pca", components=3)
    fit = fit_btf(model, btf)
    light = sph_to_vec(52.0, 200.0)
    ids, w = nearest4(btf.light_sampling, light)
    measured = reconstruct(fit, btf, views=[1])[0, :, 2, 3]  # [L]
    params = {k: v[1] for k, v in fit.params.items()}
    params["weights"] = params["weights"][2, 3]
    got = float(model.evaluate(params, light, None))
    assert got == pytest.approx(float(w @ measured[ids]), abs=1e-5)


def test_too_many_components_is_an_error(rng):
    with pytest.raises(ValueError, match="exceeds"):
        fit_btf(get_model("pca", components=82), _btf(rng))
