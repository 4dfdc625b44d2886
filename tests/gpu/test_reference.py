"""The numpy reference renderer on its own (no GL) and its analytic G-buffers against the GL rasteriser."""

import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.gpu.reference import LOBE_MAX_LOG, raycast_gbuffer, render_cpu, safe_pow, texel_coordinates
from btfbench.gpu.scene import Camera, Light


def test_safe_pow_is_the_clamped_power_and_stays_finite():
    d = np.array([0.5, 0.9, 1.0, 1.1])
    n = np.array([3.0, 40.0, 1e3, 5.0])
    np.testing.assert_allclose(safe_pow(d, n), d ** n, rtol=1e-12)
    assert np.all(safe_pow(np.array([-0.5, 0.0, -1e-30]), 0.01) == 0)         # d <= 0 -> 0 even for tiny n
    huge = safe_pow(np.array([1.5, 1e30]), np.array([1e3, 65504.0]))
    np.testing.assert_allclose(huge, np.exp(LOBE_MAX_LOG))


def test_shader_and_reference_use_the_same_exponent_bound():
    from btfbench.gpu.program import SHADER_DIR

    assert f"const float LOBE_MAX_LOG = {LOBE_MAX_LOG};" in (SHADER_DIR / "lobe.glsl").read_text()


def test_texel_coordinates_wrap_and_follow_the_index():
    uv = np.array([[0.0, 0.0], [0.999, 0.5], [1.25, -0.25], [0.5, 0.999]], np.float32)
    row, col = texel_coordinates(uv, 1.0, (4, 8))
    assert row.tolist() == [0, 2, 3, 3] and col.tolist() == [0, 7, 2, 4]
    index = np.stack(np.mgrid[0:2, 0:2], -1)[::-1]                          # flipped rows
    row, col = texel_coordinates(uv[:2], 1.0, (4, 8), index)
    assert row.tolist() == [1, 0] and col.tolist() == [0, 1]


def test_cpu_plane_reproduces_raw_data_without_gl(fit_factory):
    fit = fit_factory("raw")
    s = ubo2003()
    v, l = s.find(45, 60), s.find(30, 330)
    img, mask = render_cpu(fit, "plane", Camera(45, 60), [Light.directional(30, 330)], size=8)
    assert mask.all()
    np.testing.assert_allclose(img, fit.params["rgb"][v, :, :, l], rtol=1e-6)


def test_cpu_interpolates_between_measured_views(fit_factory):
    """Halfway between two azimuths of a ring the plane shows the mean of the two fields."""
    fit = fit_factory("raw")
    s = ubo2003()
    a, b, l = s.find(60, 18), s.find(60, 36), s.find(0, 0)
    img, _ = render_cpu(fit, "plane", Camera(60, 27), [Light.directional(0, 0)], size=8)
    rgb = fit.params["rgb"]
    np.testing.assert_allclose(img, 0.5 * (rgb[a, :, :, l] + rgb[b, :, :, l]), rtol=1e-5)


@pytest.mark.parametrize("scene", ["sphere", "torus"])
def test_analytic_gbuffer_agrees_with_the_rasterised_mesh(gl, fit_factory, scene):
    from btfbench.gpu.renderer import GLRenderer

    r = GLRenderer(fit_factory("ptm"), cube_resolution=16)
    cam = Camera(55.0, 20.0)
    a = r.gbuffer(scene, cam, (64, 40))                              # non-square: aspect handled alike
    b = raycast_gbuffer(scene, cam, (64, 40))
    assert a["mask"].shape == b["mask"].shape == (40, 64)
    r.release()
    both = a["mask"] & b["mask"]
    assert np.mean(a["mask"] != b["mask"]) < 0.02                    # tessellation differs only at silhouettes
    # normals and positions agree up to the tessellation (96 / 128 segments)
    na = a["normal"][both] / np.linalg.norm(a["normal"][both], axis=-1, keepdims=True)
    assert np.percentile(np.sum(na * b["normal"][both], -1), 1) > 0.995
    du = np.abs(a["uv"][both] - b["uv"][both])
    du = np.minimum(du, 1 - du)                                      # the u and v seams wrap
    assert np.percentile(du, 99) < 0.02


def test_cpu_torus_renders_without_gl(fit_factory):
    img, mask = render_cpu(fit_factory("klobe", smooth=True), "torus", Camera(60, 30, 4.5),
                           [Light.directional(30, 0)], size=32)
    assert 0.2 < mask.mean() < 0.8 and np.all(np.isfinite(img)) and img[mask].mean() > 0
    assert np.all(img[~mask] == 0)


@pytest.mark.parametrize("model_id", ["klobe", "ptm", "lafortune", "pca", "raw", "neural"])
def test_cpu_reference_matches_the_registered_model_between_measured_lights(fit_factory, registered_rgb, model_id):
    """At a measured view and an unmeasured light the reference equals models.<id>.evaluate_rgb (which
    interpolates pca/raw over the lights with nearest4 as well)."""
    from btfbench.data.directions import sph_to_vec

    fit = fit_factory(model_id)
    s = ubo2003()
    vt, vp, lt, lp = 30.0, 90.0, 52.0, 107.0                           # light between rings and azimuths
    img, _ = render_cpu(fit, "plane", Camera(vt, vp), [Light.directional(lt, lp)], size=8)
    expect = registered_rgb(fit, s.find(vt, vp), sph_to_vec(lt, lp), sph_to_vec(vt, vp))
    np.testing.assert_allclose(img, expect, rtol=1e-4, atol=1e-5)


def test_cpu_identity_index_equals_no_index(fit_factory):
    fit = fit_factory("klobe")
    ident = np.stack(np.mgrid[0:8, 0:8], -1)
    a, _ = render_cpu(fit, "sphere", Camera(40, 10), [Light.directional(30, 0)], size=32, tiling=2.0)
    b, _ = render_cpu(fit, "sphere", Camera(40, 10), [Light.directional(30, 0)], size=32, tiling=2.0, index=ident)
    assert np.array_equal(a, b)
