"""The ``neural`` hook (``gpu/shaders/models/neural.glsl``) against the CPU reference's numpy network
(``gpu/reference.py``) and the model's own jax ``evaluate``: GL vs CPU within 1e-3 at every pixel, for both of
the hook's paths (the decoder written out with literal weights, ``models/neural_glsl.py``, the default for small
decoders; and the loops over the decoder texture).

The per-texel model has one field and evaluates the exact view, so no view cube map enters; what differs is
float32 (GL) vs float64 (reference) arithmetic: measured max |GL - CPU| 7e-7 on radiances up to 3.
"""

import numpy as np
import pytest

from btfbench.data.directions import sph_to_vec, ubo2003
from btfbench.gpu.packing import pack_fit
from btfbench.gpu.reference import shade
from btfbench.gpu.renderer import GLRenderer
from btfbench.gpu.scene import Camera, Light
from btfbench.models import neural_glsl
from btfbench.models.testing import random_fit

pytestmark = pytest.mark.gl

LIGHTS = [Light.directional(40.0, 200.0), Light.point([1.07, 2.13, 3.01], 14.0)]
CAMERAS = {"plane": Camera(50.0, 100.0), "sphere": Camera(50.0, 100.0), "torus": Camera(60.0, 30.0, distance=4.5)}


def _max_diff(fit, scene, dtype="f32"):
    r = GLRenderer(fit, dtype=dtype, cube_resolution=64)
    try:
        cam = CAMERAS[scene]
        img, mask = r.render(scene, cam, LIGHTS, size=48)
        ref = shade(fit, r.gbuffer(scene, cam, 48), cam, LIGHTS, dtype=dtype, cube_resolution=64)
    finally:
        r.release()
    assert mask.mean() > 0.2 and np.all(np.isfinite(img))
    assert float(np.abs(ref[mask]).mean()) > 0.1                   # something is lit
    return float(np.abs(img - ref).max())


@pytest.fixture(params=["written", "loops"])
def path(request, monkeypatch):
    """The hook's path: ``written`` (the default for these sizes) or ``loops`` (written code switched off)."""
    if request.param == "loops":
        monkeypatch.setattr(neural_glsl, "MAX_WRITTEN_WEIGHTS", 0)
    return request.param


@pytest.mark.parametrize("dtype", ["f32", "f16", "u8"])
@pytest.mark.parametrize("scene", ["plane", "sphere", "torus"])
def test_gl_equals_the_cpu_network_at_every_pixel(gl, scene, dtype, path):
    fit = random_fit("neural", ubo2003(), 8, 8, np.random.default_rng(3), smooth=True)
    assert ("NN_DECODE" in pack_fit(fit, dtype).defines) == (path == "written")
    assert _max_diff(fit, scene, dtype) < 1e-3


@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
def test_written_and_loop_programs_render_the_same_frame(gl, monkeypatch, filter):
    """Same weights, same float32 terms; only the order of additions may differ: within 1e-5 of radiances ~1."""
    fit = random_fit("neural", ubo2003(), 8, 8, np.random.default_rng(6), smooth=True)
    cam = CAMERAS["torus"]
    images = []
    for limit in (neural_glsl.MAX_WRITTEN_WEIGHTS, 0):
        monkeypatch.setattr(neural_glsl, "MAX_WRITTEN_WEIGHTS", limit)
        r = GLRenderer(fit, cube_resolution=64)
        try:
            images.append(r.render("torus", cam, LIGHTS, size=48, tiling=(3.0, 1.0), filter=filter)[0])
        finally:
            r.release()
    assert float(np.abs(images[0]).mean()) > 0.1
    np.testing.assert_allclose(images[0], images[1], rtol=0, atol=1e-5)


@pytest.mark.parametrize("options", [{"hidden": 6, "layers": 1, "latent": 3}, {"hidden": 9, "layers": 3, "latent": 5}])
def test_other_sizes_pad_to_whole_groups(gl, options, path):
    """Widths that are not multiples of 4 (zero-padded groups) and 1 or 3 hidden layers."""
    fit = random_fit("neural", ubo2003(), 8, 8, np.random.default_rng(4), **options)
    assert _max_diff(fit, "sphere") < 1e-3


def test_plane_at_a_measured_direction_is_the_jax_model(gl, registered_rgb):
    fit = random_fit("neural", ubo2003(), 8, 8, np.random.default_rng(5))
    r = GLRenderer(fit, cube_resolution=64)
    try:
        vt, vp, lt, lp = 60.0, 36.0, 45.0, 100.0
        img, _ = r.render("plane", Camera(vt, vp), [Light.directional(lt, lp)], size=8)
    finally:
        r.release()
    expect = registered_rgb(fit, 0, sph_to_vec(lt, lp), sph_to_vec(vt, vp))
    np.testing.assert_allclose(img, expect, rtol=1e-4, atol=1e-5)


def test_a_trained_fit_renders_the_same_on_gl_and_cpu(gl):
    """A real fit (synthetic corduroy, 8 x 8 texels, a short training), not random parameters."""
    from btfbench.data import synthetic
    from btfbench.fitting.driver import fit_btf
    from btfbench.models import get_model

    btf = synthetic.generate("corduroy", texels=8, seed=0)
    fit = fit_btf(get_model("neural", steps=200, batch=1024), btf)
    assert _max_diff(fit, "sphere") < 1e-3
