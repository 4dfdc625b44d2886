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


def test_bilinear_stencil_weights_wrap_and_reduce_to_the_texel_at_its_centre():
    from btfbench.gpu.reference import bilinear_stencil

    # (4, 8) texels: centres at ((i + 0.5) / 8, (j + 0.5) / 4)
    uv = np.array([[2.5 / 8, 1.5 / 4],          # a texel centre: weight 1 on (1, 2)
                   [0.0, 0.0],                  # the corner: the 4 wrapped corner texels, 1/4 each
                   [3.0 / 8, 1.5 / 4],          # halfway between columns 2 and 3 of row 1
                   [0.25 / 8, 3.875 / 4]], np.float32)
    rows, cols, w = bilinear_stencil(uv, 1.0, (4, 8))
    assert rows.shape == cols.shape == w.shape == (4, 4) and w.dtype == np.float32
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    assert (rows[0, 0], cols[0, 0], w[0, 0]) == (1, 2, 1.0) and np.all(w[0, 1:] == 0)
    assert rows[1].tolist() == [3, 3, 0, 0] and cols[1].tolist() == [7, 0, 7, 0]
    np.testing.assert_allclose(w[1], 0.25)
    assert cols[2, :2].tolist() == [2, 3] and np.allclose(w[2], [0.5, 0.5, 0, 0])
    # u 0.25 texel: 0.25 of column 7 (wrapped), 0.75 of column 0; v 3.875: 0.625 row 3, 0.375 row 0 (wrapped)
    assert cols[3].tolist() == [7, 0, 7, 0] and rows[3].tolist() == [3, 3, 0, 0]
    np.testing.assert_allclose(w[3], [0.25 * 0.625, 0.75 * 0.625, 0.25 * 0.375, 0.75 * 0.375], atol=1e-6)
    # tiling 2: uv and uv + 1/2 pick the same stencil
    a = bilinear_stencil(uv * 0.5, 2.0, (4, 8))
    b = bilinear_stencil(uv * 0.5 + 0.5, 2.0, (4, 8))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-5)


def test_bilinear_stencil_through_an_index_blends_the_synthesised_neighbours():
    from btfbench.gpu.reference import bilinear_stencil, texel_stencil

    rng = np.random.default_rng(3)
    index = np.stack([rng.integers(0, 4, (6, 5)), rng.integers(0, 8, (6, 5))], -1)
    uv = rng.random((50, 2))
    rows, cols, w = bilinear_stencil(uv, 1.0, (4, 8), index)
    irows, icols, iw = bilinear_stencil(uv, 1.0, (6, 5))          # the same stencil over the index texels
    assert np.array_equal(w, iw)
    assert np.array_equal(rows, index[irows, icols, 0]) and np.array_equal(cols, index[irows, icols, 1])
    r1, c1, w1 = texel_stencil(uv, 1.0, (4, 8), index, filter="nearest")
    assert r1.shape == (50, 1) and np.all(w1 == 1)
    row, col = texel_coordinates(uv, 1.0, (4, 8), index)
    assert np.array_equal(r1[:, 0], row) and np.array_equal(c1[:, 0], col)
    with pytest.raises(ValueError, match="unknown texel filter"):
        texel_stencil(uv, 1.0, (4, 8), filter="cubic")


@pytest.mark.parametrize("model_id", ["klobe", "pca", "lafortune"])
def test_cpu_bilinear_frame_is_the_stencil_blend_of_per_texel_radiance(fit_factory, model_id):
    """The reference blends the model's radiance (not its parameters) at the 4 stencil texels."""
    from btfbench.gpu.reference import bilinear_stencil

    fit = fit_factory(model_id)
    cam, lights = Camera(35.0, 40.0), [Light.directional(50.0, 160.0)]
    per_texel, _ = render_cpu(fit, "plane", cam, lights, size=8, filter="nearest")
    centred, _ = render_cpu(fit, "plane", cam, lights, size=8, filter="bilinear")
    np.testing.assert_allclose(centred, per_texel, rtol=1e-6)
    gb = raycast_gbuffer("plane", cam, 20)
    img, _ = render_cpu(fit, "plane", cam, lights, tiling=1.5, gbuffer=gb, filter="bilinear")
    rows, cols, weights = bilinear_stencil(gb["uv"].reshape(-1, 2), 1.5, (8, 8))
    expect = np.einsum("pk,pkc->pc", weights, per_texel[rows, cols]).reshape(img.shape)
    np.testing.assert_allclose(img, expect, rtol=1e-5, atol=1e-7)
