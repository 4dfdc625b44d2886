"""The whole pipeline on 151 x 151 Dome 1 data read from a UBO2014 ``.btf`` file.

The files are written by :mod:`btfbench.data.io.ubo2014_write` from a smooth synthetic material rendered on the
Dome 1 sampling (4 x 4 texels, all 151 views x 151 lights; a view subset where a step costs per view), then read
back lazily: every built-in model is fitted and scored through ``btfbench fit`` / ``btfbench score``, a fit is
rendered on GL and compared with the CPU reference (151-view cube maps, nearest-4 on Dome 1), textures are
synthesised with ``btfbench synthesize``, ``BTF.subset`` decodes only what it selects, and an experiment config
names the ``.btf`` file as a material.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data import synthetic
from btfbench.data.directions import Sampling, ubo2014
from btfbench.data.fit import Fit
from btfbench.data.io import detect_layout, open_btf
from btfbench.data.io.ubo2014_write import write_btf

DOME_VIEWS = [0, 3, 20, 60, 120]


def _write(path, btf, **kw):
    kw = {"fmt": "DFMF", "colour_model": 1, "scalar_size": 4, **kw}
    return write_btf(btf, path, **kw)


@pytest.fixture(scope="module")
def dome_btf():
    """A smooth synthetic Dome 1 material, 4 x 4 texels, 151 x 151 directions (in memory)."""
    full = synthetic.generate("lafortune", texels=8, sampling="ubo2014", seed=0)  # 8 is the generator's minimum
    return full.subset(y=slice(0, 4), x=slice(0, 4))


@pytest.fixture(scope="module")
def dome_file(tmp_path_factory, dome_btf):
    """``dome_btf`` as a full-rank float DFMF (YUV) file."""
    return _write(tmp_path_factory.mktemp("ubo2014") / "dome.btf", dome_btf)


@pytest.fixture(scope="module")
def dome_views_file(tmp_path_factory, dome_btf):
    """Five Dome 1 views x all 151 lights, 4 x 4 texels (for the per-view fits)."""
    sub = dome_btf.subset(views=DOME_VIEWS)
    return _write(tmp_path_factory.mktemp("ubo2014v") / "views.btf", sub)


def test_the_file_reads_as_dome1(dome_file, dome_btf):
    assert detect_layout(dome_file) == "ubo2014"
    btf = open_btf(dome_file)
    assert btf.data.shape == (151, 151, 4, 4, 3)
    assert btf.view_sampling.name == "ubo2014" and btf.light_sampling.name == "ubo2014"
    np.testing.assert_allclose(np.asarray(btf.data[7]), dome_btf.data[7], rtol=1e-4, atol=1e-6)


# --- every model, fitted and scored through the CLI ---------------------------------------------------------
MODEL_ARGS = {
    "klobe": ["--model", "klobe", "--lobes", "1", "--max-iter", "15"],
    "ptm": ["--model", "ptm"],
    "lafortune": ["--model", "lafortune", "--lobes", "1", "--max-iter", "15"],
    "pca": ["--model", "pca", "--components", "4"],
    "raw": ["--model", "raw"],
}


@pytest.mark.parametrize("model_id", list(MODEL_ARGS))
def test_fit_and_score_every_model_from_a_btf_file(dome_views_file, tmp_path, capsys, model_id):
    out = tmp_path / f"{model_id}.fit"
    assert main(["fit", str(dome_views_file), *MODEL_ARGS[model_id], "-o", str(out), "--quiet"]) == 0
    fit = Fit.load(out)
    assert fit.model_id == model_id
    capsys.readouterr()
    assert main(["score", str(dome_views_file), str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["model"] == model_id and result["nan_count"] == 0
    for key in ("mean_abs_luminance_error", "rmse"):
        assert np.isfinite(result[key]), key
    assert result["psnr"] is None or result["psnr"] > 0  # None / inf: an exact reconstruction (raw)
    mean_y = float(np.asarray(open_btf(dome_views_file).luminance()).mean())
    if model_id == "raw":
        assert result["mean_abs_luminance_error"] < 1e-4 * max(1.0, mean_y)
    elif model_id in ("klobe", "ptm"):
        assert result["mean_abs_luminance_error"] < 0.1 * mean_y, result


# --- texture synthesis -----------------------------------------------------------------------------------
def test_synthesize_on_a_btf_file(dome_views_file, tmp_path):
    from btfbench.data.texsynth import load_index

    out = tmp_path / "index.npz"
    assert main(["synthesize", str(dome_views_file), "--sample", "4", "--size", "8", "--dims", "4",
                 "--textons", "4", "--wrap", "-o", str(out)]) == 0
    index = load_index(out)
    assert (index.height, index.width) == (8, 8) and index.sample_size == 4
    assert np.asarray(index.index).min() >= 0 and np.asarray(index.index).max() < 4


# --- BTF.subset decodes only what it selects ----------------------------------------------------------------
def test_subset_of_a_lazy_btf_decodes_only_the_selection(dome_file, dome_btf, monkeypatch):
    from btfbench.data.io.ubo2014 import UBO2014Array

    btf = open_btf(dome_file)
    decoded = []
    original = UBO2014Array.decode

    def counting(self, views, lights, ys, xs):
        block = original(self, views, lights, ys, xs)
        decoded.append(block.size)
        return block

    monkeypatch.setattr(UBO2014Array, "decode", counting)
    views, lights = [0, 5, 150], [1, 2, 3, 100]
    sub = btf.subset(views=views, lights=lights, y=slice(1, 3), x=slice(0, 2))
    assert sub.data.shape == (3, 4, 2, 2, 3)
    assert sum(decoded) == sub.data.size                  # nothing but the selection was decoded
    np.testing.assert_allclose(sub.data, dome_btf.data[views][:, lights][:, :, 1:3, 0:2], rtol=1e-4, atol=1e-6)
    assert isinstance(sub.light_sampling, Sampling) and len(sub.light_sampling) == 4
    decoded.clear()
    whole_views = btf.subset(views=[2])
    assert sum(decoded) == whole_views.data.size == 151 * 16 * 3
    assert whole_views.light_sampling is btf.light_sampling


# --- the shader on Dome 1: 151-view cube maps, nearest-4 ---------------------------------------------------
from tests.gpu.conftest import gl  # noqa: E402,F401  (the shared GL fixture: skips without EGL)

CUBE = 64


def _gl_vs_reference(fit, size=32):
    from btfbench.gpu.reference import shade
    from btfbench.gpu.renderer import GLRenderer
    from btfbench.gpu.scene import Camera, Light

    lights = [Light.directional(40.0, 200.0), Light.point([1.07, 2.13, 3.01], 14.0)]
    r = GLRenderer(fit, cube_resolution=CUBE)
    try:
        cam = Camera(50.0, 100.0)
        img, mask = r.render("sphere", cam, lights, size=size)
        gb = r.gbuffer("sphere", cam, size)
        assert np.array_equal(mask, gb["mask"]) and mask.mean() > 0.3
        ref = shade(fit, gb, cam, lights, cube_resolution=CUBE)
    finally:
        r.release()
    assert np.all(np.isfinite(img)) and float(np.abs(ref).max()) > 0
    assert np.abs(img - ref).mean() < 1e-3
    assert np.mean(np.abs(img - ref).max(-1) > 1e-4 * max(1.0, float(np.abs(ref).max()))) < 0.005


@pytest.mark.gl
@pytest.mark.parametrize("model_id", ["raw", "ptm"])
def test_gl_render_of_a_fit_of_the_btf_file_matches_the_cpu_reference(gl, dome_file, tmp_path, model_id):
    out = tmp_path / "fit"
    assert main(["fit", str(dome_file), "--model", model_id, "-o", str(out), "--quiet"]) == 0
    fit = Fit.load(out)
    assert len(fit.view_sampling) == 151 and fit.view_sampling.name == "ubo2014"
    _gl_vs_reference(fit)


@pytest.mark.gl
@pytest.mark.parametrize("model_id", ["klobe", "lafortune", "pca"])
def test_gl_matches_cpu_reference_on_dome1_for_every_model(gl, model_id):
    from btfbench.models.testing import model_options, random_fit

    opts = model_options(model_id, lobes=1, components=3)
    _gl_vs_reference(random_fit(model_id, ubo2014(), 4, 4, np.random.default_rng(1), smooth=True, **opts))


@pytest.mark.gl
def test_btfbench_render_of_a_dome1_fit(gl, dome_file, tmp_path):
    out = tmp_path / "fit"
    assert main(["fit", str(dome_file), "--model", "raw", "-o", str(out), "--quiet"]) == 0
    imgs = {}
    for device in ("gl", "cpu"):
        npy = tmp_path / f"{device}.npy"
        assert main(["render", str(out), "--scene", "plane", "--view", "37.5,0", "--light", "23.5,0", "--size",
                     "16", "--device", device, "-o", str(tmp_path / f"{device}.png"), "--raw", str(npy)]) == 0
        imgs[device] = np.load(npy)
    assert imgs["gl"].shape == (16, 16, 3) and np.isfinite(imgs["gl"]).all()
    assert np.abs(imgs["gl"] - imgs["cpu"]).mean() < 0.05 * max(1e-6, float(imgs["cpu"].mean()))
