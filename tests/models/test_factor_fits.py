"""pca and raw fitted straight from a UBO2014 file's factors equal the fits of the decoded values.

Each case writes a tiny DFMF / FMF file with btfbench's own writer, fits it as opened (a linear decode: the factor
path) and as a dense copy of its decoded values (the chunked path), and compares.  Tolerances: the decoded values
are float32, so the covariance the chunked fit builds differs from the exact one by about 1e-7 relative; the
reconstructions and losses agree to 1e-5 of the data's scale, raw samples to float32 rounding (3e-6 relative).
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, ubo2014
from btfbench.data.io.ubo2014 import read_ubo2014
from btfbench.data.io.ubo2014_write import write_factors, write_ubo2014
from btfbench.data.lowrank import linear_factors
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model


def _dirs(n, start):
    dome = ubo2014()
    idx = np.arange(start, start + 9 * n, 9)[:n]
    return Sampling("sub", dome.theta[idx], dome.phi[idx])


def _file(tmp_path, rng, fmt="DFMF", model=1, scalar=4, cosine=False, drr=0, nv=3, nl=12, h=6, w=8, ks=(5, 3, 3)):
    """A low-rank file from random factors (not from a dense tensor: its rank is ``ks``, below L and N)."""
    views, lights = _dirs(nv, 0), _dirs(nl, 2)
    if fmt == "DFMF":
        factors = []
        for c, k in enumerate(ks):
            u = rng.normal(0, 1 / np.sqrt(k), (nv * nl, k))
            sxv = rng.normal(0, 0.05, (w * h, k))
            if c == 0 and model != 3:
                u[:, 0], sxv[:, 0] = 1.0, 0.4  # positive luminance
            factors.append((None, u, sxv))
        kwargs = {"colour_model": model}
        if model == 3:
            kwargs.update(colour_mean=(0.3, 0.25, 0.2), colour_matrix=[[0.6, 0.5, 0.4], [0.3, -0.2, 0.1],
                                                                          [0.0, 0.2, -0.3]])
    else:
        k = ks[0]
        u = rng.normal(0, 1 / np.sqrt(k), (3 * nv * nl, k))
        sxv = rng.normal(0, 0.05, (w * h, k))
        u[:, 0], sxv[:, 0] = (-1.0 if drr else 1.0), 0.4
        factors = [(None, u, sxv)]
        kwargs = {"dynamic_range_reduction": drr}
    path = write_factors(tmp_path / f"{fmt}{model}{scalar}{int(cosine)}{drr}.btf", views, lights, w, h, factors,
                         fmt=fmt, scalar_size=scalar, cosine_in_data=cosine, **kwargs)
    return read_ubo2014(path)


def _dense(btf):
    return BTF(np.asarray(btf.data), btf.view_sampling, btf.light_sampling, name=btf.name)


CASES = [("DFMF", 1, 2, False), ("DFMF", 1, 4, True), ("DFMF", 0, 4, False), ("DFMF", 3, 4, False),
         ("DFMF", 4, 8, False), ("FMF", 0, 4, False)]


@pytest.mark.parametrize("fmt,model,scalar,cosine", CASES)
@pytest.mark.parametrize("mask", [False, True])
def test_pca_from_factors_equals_decoded_fit(tmp_path, rng, fmt, model, scalar, cosine, mask):
    btf = _file(tmp_path, rng, fmt, model, scalar, cosine)
    assert linear_factors(btf) is not None
    options = FitOptions(chunk_texels=16, light_mask=(np.arange(btf.n_lights) % 3 != 1) if mask else None)
    pca = get_model("pca", components=4)
    fast = pca.fit_stream(btf, options)
    ref = pca.fit_stream(_dense(btf), options)
    lights = np.flatnonzero(options.light_mask) if mask else np.arange(btf.n_lights)
    scale = float(np.abs(btf.luminance()).max())
    p, q = fast.params, ref.params
    np.testing.assert_allclose(p["mean"], q["mean"], atol=1e-6 * scale)
    # basis rows are eigenvectors: equal up to sign
    sign = np.sign(np.einsum("vcl,vcl->vc", p["basis"], q["basis"]))
    np.testing.assert_allclose(p["basis"] * sign[..., None], q["basis"], atol=1e-4)
    recon_fast = p["mean"][:, :, None] + np.einsum("vhwc,vcl->vlhw", p["weights"], p["basis"]).reshape(
        btf.n_views, len(lights), -1)
    recon_ref = q["mean"][:, :, None] + np.einsum("vhwc,vcl->vlhw", q["weights"], q["basis"]).reshape(
        btf.n_views, len(lights), -1)
    np.testing.assert_allclose(recon_fast, recon_ref, atol=1e-5 * scale)
    np.testing.assert_allclose(fast.stats["loss"], ref.stats["loss"], atol=1e-10 * scale ** 2, rtol=1e-3)
    np.testing.assert_allclose(fast.colour, ref.colour, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(p["light_dirs"], q["light_dirs"])
    assert fast.nonfinite == ref.nonfinite == 0
    for key in ("converged", "iterations", "fallback"):
        np.testing.assert_array_equal(fast.stats[key], ref.stats[key])


def test_pca_rank_deficient_components_reproduce_exactly(tmp_path, rng):
    """With components >= the luminance rank (1 + 3 + 3 here) the reconstruction is exact and the loss ~0."""
    btf = _file(tmp_path, rng, ks=(1, 3, 3))
    fit = get_model("pca", components=8).fit_stream(btf, FitOptions(chunk_texels=16))
    p = fit.params
    recon = p["mean"][:, :, None, None] + np.einsum("vhwc,vcl->vlhw", p["weights"], p["basis"])
    np.testing.assert_allclose(recon, btf.luminance(), atol=1e-6)
    assert fit.stats["loss"].max() < 1e-12


@pytest.mark.parametrize("fmt,model,scalar,cosine", CASES)
def test_raw_from_factors_equals_decoded_fit(tmp_path, rng, fmt, model, scalar, cosine):
    btf = _file(tmp_path, rng, fmt, model, scalar, cosine)
    options = FitOptions(chunk_texels=16, light_mask=np.arange(btf.n_lights) % 4 != 0)
    raw = get_model("raw")
    fast = raw.fit_stream(btf, options)
    ref = raw.fit_stream(_dense(btf), options)
    scale = float(np.abs(np.asarray(btf.data)).max())
    np.testing.assert_allclose(fast.params["rgb"], ref.params["rgb"], rtol=3e-6, atol=3e-7 * scale)
    np.testing.assert_array_equal(fast.params["light_dirs"], ref.params["light_dirs"])
    assert fast.colour is None and fast.nonfinite == 0


@pytest.mark.parametrize("fmt,model,drr", [("DFMF", 9, 0), ("DFMF", 12, 0), ("FMF", 0, 1)])
def test_exp_decodes_fall_back_to_decoded_chunks(tmp_path, rng, fmt, model, drr):
    """Logarithmic colour models and dynamic-range reduction are not low rank in the values: the decoded path
    runs, with results identical to the dense copy's."""
    btf = _file(tmp_path, rng, fmt, model, 4, False, drr=drr, ks=(3, 2, 2))
    assert linear_factors(btf) is None
    for name, kwargs in (("pca", {"components": 3}), ("raw", {})):
        m = get_model(name, **kwargs)
        a, b = m.fit_stream(btf, FitOptions(chunk_texels=16)), m.fit_stream(_dense(btf), FitOptions(chunk_texels=16))
        for key in a.params:
            np.testing.assert_array_equal(np.asarray(a.params[key]), np.asarray(b.params[key]))


def test_dense_round_trip_file_is_linear_too(tmp_path, rng):
    """A file written from a dense tensor (full rank) takes the factor path and matches its decoded fit."""
    data = rng.uniform(0.05, 1.5, (2, 6, 4, 5, 3))
    path = write_ubo2014(tmp_path / "d.btf", data, _dirs(2, 0), _dirs(6, 2), colour_model=1, scalar_size=8)
    btf = read_ubo2014(path)
    pca = get_model("pca", components=6)
    a, b = pca.fit_stream(btf, FitOptions(chunk_texels=16)), pca.fit_stream(_dense(btf), FitOptions(chunk_texels=16))
    recon = [f.params["mean"][:, :, None] + np.einsum("vhwc,vcl->vlhw", f.params["weights"], f.params["basis"]
                                                      ).reshape(2, 6, -1) for f in (a, b)]
    np.testing.assert_allclose(recon[0], recon[1], atol=1e-5)
