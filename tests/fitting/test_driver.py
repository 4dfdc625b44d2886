"""The streaming driver: chunking does not change the fit, memory stays bounded, colour and record conventions."""

from __future__ import annotations

import tracemalloc
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest

from btfbench.data.colour import luminance
from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.io import load_native, save_native
from btfbench.fitting.evaluation import reconstruct
from btfbench.data.chunks import DARK_LUMINANCE
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import get_model
from btfbench.models.base import Model

VIEWS = [0, 5, 20, 45]


def _btf(rng, h=3, w=4):
    s = ubo2003()
    views = s.__class__(name="ubo2003[4]", theta=s.theta[VIEWS], phi=s.phi[VIEWS])
    shade = 0.2 + 0.6 * np.clip(s.vectors[:, 2], 0, 1)  # a smooth light dependence
    data = shade[None, :, None, None, None] * rng.uniform(0.2, 1.0, size=(len(VIEWS), 1, h, w, 3))
    data = data + 0.02 * rng.uniform(size=(len(VIEWS), 81, h, w, 3))
    return BTF(data.astype(np.float32), views, s, name="smooth")


def _lafortune_btf():
    from btfbench.data import synthetic as synthetic
    return synthetic.generate("lafortune", texels=8, seed=2).subset(views=VIEWS + [60, 75], y=slice(0, 3),
                                                                    x=slice(0, 4))


# lafortune (14 s) is slow: `pytest -m slow` and CI; tests/fitting/test_fit_threads.py compares its tiles bit for bit.
@pytest.mark.parametrize("model_id", ["ptm", pytest.param("lafortune", marks=pytest.mark.slow)])
def test_tiny_chunks_equal_one_chunk(rng, model_id):
    """Same fit whatever the chunking.  Lafortune: chunk luminance can differ in the last float32 bit (numpy's
    matmul kernel depends on the chunk shape) and its parameters are not identifiable (rho_s |C|^n trade off),
    so for it the fitted function and loss are compared, on converged fits (the batched LM stops at a relative
    cost decrease of 1e-6, so two float32 runs in different lane compositions may stop a step apart: 3e-4 on
    values of 0.1-0.3)."""
    btf = _btf(rng) if model_id == "ptm" else _lafortune_btf()
    model = get_model(model_id)
    lm = LMOptions(max_iter=100)
    one = fit_btf(model, btf, FitOptions(lm=lm, chunk_texels=1000))
    tiny = fit_btf(model, btf, FitOptions(lm=lm, chunk_texels=1))  # one row of 4 texels per chunk
    if model_id == "ptm":
        np.testing.assert_allclose(tiny.params["coeffs"], one.params["coeffs"], rtol=1e-5, atol=1e-6)
    else:
        np.testing.assert_allclose(reconstruct(tiny, btf), reconstruct(one, btf), atol=3e-4)
        np.testing.assert_allclose(tiny.stats["loss"], one.stats["loss"], atol=1e-7)
    np.testing.assert_allclose(tiny.colour, one.colour, rtol=1e-6)  # float32 summation order only
    for name in one.stats:
        assert tiny.stats[name].shape == one.stats[name].shape


@pytest.mark.parametrize("threads", [1, 2])
def test_peak_memory_bounded_on_memmapped_btf(tmp_path, rng, threads):
    """Only chunks are held: the fitting threads' tiles and one read ahead (16 chunks of 1.3 MB here, read from
    the file into memory); the compilation (warmed up first on one row) is not what is measured."""
    s = ubo2003()
    data = rng.uniform(size=(81, 81, 16, 16, 3)).astype(np.float32)  # 20 MB
    save_native(BTF(data, s, s, name="big"), tmp_path / "big.btfn")
    del data
    btf = load_native(tmp_path / "big.btfn")
    data_bytes = 81 * 81 * 16 * 16 * 3 * 4
    fit_btf(get_model("ptm"), btf.subset(y=slice(0, 1)), FitOptions(chunk_texels=16, threads=threads))  # compiled
    tracemalloc.start()
    try:
        fit = fit_btf(get_model("ptm"), btf, FitOptions(chunk_texels=16, threads=threads))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert fit.params["coeffs"].shape == (81, 16, 16, 6)
    assert fit.record["fit_threads"] == threads
    # at most threads + 2 chunks of 1.3 MB (the fitting threads', one read ahead, one being read), each with its
    # luminance, plus the fit's own arrays (1 MB): far below the data
    assert peak < data_bytes * (threads + 2) / 7, f"peak {peak / 1e6:.1f} MB for {data_bytes / 1e6:.1f} MB of data"


def test_colour_convention(rng):
    btf = _btf(rng)
    btf.data[:, :, 1, 2] = 0.0  # dark texel
    fit = fit_btf(get_model("ptm"), btf)
    rgb = btf.data[2, :, 0, 3].astype(np.float64)
    expect = rgb.mean(axis=0) / luminance(rgb).mean()
    np.testing.assert_allclose(fit.colour[2, 0, 3], expect, rtol=1e-5)
    np.testing.assert_allclose(luminance(fit.colour), 1.0, atol=1e-5)  # Y(colour) = 1
    np.testing.assert_array_equal(fit.colour[:, 1, 2], 1.0)
    per_texel = fit_btf(get_model("lafortune", lobes=1), btf, FitOptions(lm=LMOptions(max_iter=5)))
    assert per_texel.colour.shape == (3, 4, 3)
    all_rgb = btf.data[:, :, 0, 3].reshape(-1, 3).astype(np.float64)
    np.testing.assert_allclose(per_texel.colour[0, 3], all_rgb.mean(0) / luminance(all_rgb).mean(), rtol=1e-5)
    assert DARK_LUMINANCE > 0


def test_light_mask_and_record(rng):
    btf = _btf(rng)
    mask = np.ones(81, bool)
    mask[[3, 17, 60]] = False
    fit = fit_btf(get_model("ptm"), btf, FitOptions(light_mask=tuple(mask.tolist())))
    rec = fit.record
    assert rec["heldout_lights"] == [3, 17, 60]
    assert len(rec["fitted_lights"]) == 78
    assert rec["model"] == "ptm" and rec["data_hash"] == btf.content_hash
    assert rec["code_version"]["package"]
    assert rec["fit_wall_s"] >= 0
    assert rec["convergence"]["converged_fraction"] == 1.0 and rec["convergence"]["fallback_count"] == 0
    # The fit only saw the masked lights: corrupting a held-out light changes nothing.
    btf.data[:, 17] = 100.0
    again = fit_btf(get_model("ptm"), btf, FitOptions(light_mask=tuple(mask.tolist())))
    np.testing.assert_array_equal(again.params["coeffs"], fit.params["coeffs"])
    with pytest.raises(ValueError, match="light_mask"):
        fit_btf(get_model("ptm"), btf, FitOptions(light_mask=(True, False)))


@dataclass(frozen=True)
class _NaNModel(Model):
    """A model whose fit returns NaN for every other texel (to test the driver's last-resort guard)."""

    id: ClassVar[str] = "nan-test"
    per_view: ClassVar[bool] = False
    citation: ClassVar[str] = "test double"

    def param_shapes(self, n_lights):
        return {"p": (2,)}

    def evaluate(self, params, light, view):
        return params["p"][0] + 0 * light[..., 0]

    def fit_chunk(self, lum, views, lights, options):
        n = lum.shape[-1]
        p = np.ones((n, 2), np.float32)
        p[::2, 1] = np.nan
        stats = {"converged": np.ones(n, bool), "iterations": np.ones(n, np.int32),
                 "loss": np.zeros(n, np.float32)}
        return {"p": p}, stats


def test_nonfinite_params_replaced_and_counted(rng):
    btf = _btf(rng, h=2, w=2)
    btf.data[0, 0, 0, 0, 1] = np.inf
    fit = fit_btf(_NaNModel(), btf, FitOptions(chunk_texels=2))
    assert np.all(np.isfinite(fit.params["p"]))
    np.testing.assert_array_equal(fit.stats["fallback"], [[True, False], [True, False]])
    assert fit.record["convergence"]["fallback_count"] == 2
    assert fit.record["nonfinite_samples"] == 1


def test_progress_bar_on_a_terminal_only(rng, monkeypatch):
    """A bar on a terminal; none in a log file (stderr not a TTY), which would fill with its redraws."""
    import io
    import sys

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    for stream, shown in ((Terminal(), True), (io.StringIO(), False)):
        monkeypatch.setattr(sys, "stderr", stream)
        fit_btf(get_model("ptm"), _btf(rng), FitOptions(progress=True, chunk_texels=4))
        assert ("texel" in stream.getvalue()) == shown, stream.getvalue()
