"""Held-out views (fitting/view_holdout.py): the split keeps ring samplings, held-out views are reconstructed
by the shader's 4-nearest weights of the fitted views, and the metrics are those of evaluation.score."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, nearest4, ubo2003, ubo2014
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.fitting.view_holdout import raw_baseline, view_holdout, view_split
from btfbench.models.klobe import KLobe


def _btf(view_factor, texels: int = 2, seed: int = 0) -> BTF:
    """Grey BTF on the Bonn sampling: ``value[v, l, y, x] = view_factor(view) * albedo(y, x) * max(lz, 0)``
    (grey, so luminance = value)."""
    views, lights = ubo2003(), ubo2003()
    albedo = np.random.default_rng(seed).uniform(0.2, 0.8, (texels, texels))
    value = (view_factor(views.vectors)[:, None, None, None] * np.maximum(lights.vectors[:, 2], 0)[None, :, None, None]
             * albedo[None, None])
    data = np.repeat(value[..., None], 3, axis=-1).astype(np.float32)
    return BTF(data=data, view_sampling=views, light_sampling=lights, name="grey")


@pytest.mark.parametrize("sampling, n_fitted", [(ubo2003(), 1 + 3 + 6 + 9 + 10 + 12),
                                               (ubo2014(), 1 + 3 + 6 + 6 + 6 + 9 + 9 + 12 + 12 + 12)])
def test_split_keeps_every_other_azimuth_as_rings(sampling, n_fitted):
    fitted, heldout, sub = view_split(sampling, every=2)
    assert len(fitted) == n_fitted and len(fitted) + len(heldout) == len(sampling)
    assert not set(fitted) & set(heldout) and 0 in fitted  # the pole is kept
    assert sub.is_ring
    np.testing.assert_allclose(sub.vectors, sampling.vectors[fitted], atol=1e-12)
    np.testing.assert_array_equal(sub.ring_counts[1:], np.asarray(sampling.ring_counts)[1:] // 2)


def test_split_refuses_a_single_view():
    with pytest.raises(ValueError, match="none can be held out"):
        view_split(Sampling(name="rti-view", theta=[0.0], phi=[0.0]))
    with pytest.raises(ValueError, match="every"):
        view_split(ubo2003(), every=1)


def test_view_independent_material_interpolates_exactly():
    """A Lambertian, view-independent material: the 4-nearest weights sum to 1, so raw is exact at the held-out
    views, and one klobe lobe (n = 1 on the normal) fits and interpolates it to round-off."""
    btf = _btf(lambda v: np.ones(len(v)))
    raw = raw_baseline(btf)
    assert len(raw["heldout_views"]) == 40 and raw["n_lights_scored"] == 81
    assert raw["rmse"] < 1e-6 and raw["max_abs_luminance_error"] < 1e-5
    k1 = view_holdout(btf, KLobe(1), FitOptions(lm=LMOptions(max_iter=50)))
    assert k1["rmse"] < 1e-4 and k1["psnr"] > 80


def test_raw_baseline_is_the_nearest4_interpolation_of_the_fitted_views():
    """A view-dependent material: raw's held-out error equals the error of interpolating the fitted views'
    data by nearest4 on the fitted-view sampling, computed here by hand."""
    factor = lambda v: 0.3 + 0.7 * v[:, 0] ** 2 + 0.4 * v[:, 1]  # noqa: E731
    btf = _btf(factor)
    fitted, heldout, sub = view_split(btf.view_sampling)
    ids, weights = nearest4(sub, btf.views[heldout])  # ids index the fitted views
    y = btf.data[..., 0].astype(np.float64)  # grey: luminance
    interpolated = np.einsum("hk,hklyx->hlyx", weights, y[fitted][ids])
    want = np.sqrt(np.mean((interpolated - y[heldout]) ** 2))
    raw = raw_baseline(btf)
    assert want > 1e-3  # the views do not interpolate exactly: the check is not vacuous
    assert raw["rmse"] == pytest.approx(want, rel=1e-4)
    assert raw["mean_abs_luminance_error"] == pytest.approx(np.mean(np.abs(interpolated - y[heldout])), rel=1e-4)
