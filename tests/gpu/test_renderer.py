"""GLSL renderer vs the numpy reference, data reproduction on the plane, float16 safety, index texture.

Tolerances: the reference evaluates in float64 and, where it models the shader's cube-map tables
(``cube_resolution=R``), agrees to float32 round-off (~1e-6); with the exact 4-nearest weights it agrees up
to the cube-map discretisation, which falls ~ 1/R.
"""

import numpy as np
import pytest

from btfbench.data.directions import sph_to_vec, ubo2003
from btfbench.gpu.reference import shade
from btfbench.gpu.renderer import GLRenderer
from btfbench.gpu.scene import Camera, Light
from btfbench.models import MODELS
from btfbench.models.testing import random_fit

MODEL_IDS = ("klobe", "ptm", "lafortune", "pca", "raw", "neural")
pytestmark = pytest.mark.gl

CUBE = 64
# The point light sits off any rational relation between the pixel grid and cube texel borders (exact ties
# read an implementation-defined texel).
LIGHTS = [Light.directional(40.0, 200.0), Light.point([1.07, 2.13, 3.01], 14.0)]


@pytest.fixture(scope="module")
def renderers(gl, fit_factory):
    cache = {}

    def get(model_id, dtype="f32", smooth=False, index=None):
        key = (model_id, dtype, smooth, index is not None)
        if index is not None or key not in cache:
            r = GLRenderer(fit_factory(model_id, smooth=smooth), dtype=dtype, cube_resolution=CUBE, index=index)
            if index is not None:
                return r
            cache[key] = r
        return cache[key]

    yield get
    for r in cache.values():
        r.release()


@pytest.mark.parametrize("scene", ["plane", "sphere"])
@pytest.mark.parametrize("model_id", MODEL_IDS)
def test_gl_matches_cpu_reference(renderers, model_id, scene):
    r = renderers(model_id)
    cam = Camera(50.0, 100.0)
    img, mask = r.render(scene, cam, LIGHTS, size=48)
    gb = r.gbuffer(scene, cam, 48)
    assert np.array_equal(mask, gb["mask"]) and mask.mean() > (0.99 if scene == "plane" else 0.3)
    ref = shade(r.fit, gb, cam, LIGHTS, cube_resolution=CUBE)
    assert np.all(np.isfinite(img))
    assert np.abs(img - ref).mean() < 1e-3
    # a pixel whose direction lies on a cube-texel border may read the neighbouring texel: rare outliers
    assert np.mean(np.abs(img - ref).max(-1) > 1e-4 * max(1.0, float(np.abs(ref).max()))) < 0.005


@pytest.mark.parametrize("model_id", ["klobe", "raw"])
def test_torus_matches_cpu_reference(renderers, model_id):
    r = renderers(model_id)
    cam = Camera(60.0, 30.0, distance=4.5)
    img, mask = r.render("torus", cam, LIGHTS[:1], size=48)
    ref = shade(r.fit, r.gbuffer("torus", cam, 48), cam, LIGHTS[:1], cube_resolution=CUBE)
    assert mask.mean() > 0.2
    assert np.abs(img - ref).mean() < 1e-3


@pytest.mark.parametrize("model_id", ["klobe", "pca"])
def test_exact_reference_converges_with_cube_resolution(gl, fit_factory, model_id):
    """Against the exact nearest4 weights (no cube-map model) the difference falls with the resolution."""
    fit = fit_factory(model_id, smooth=True)
    cam = Camera(50.0, 100.0)
    errs = []
    for res in (32, 128):
        r = GLRenderer(fit, cube_resolution=res)
        img, _ = r.render("sphere", cam, LIGHTS[:1], size=48)
        errs.append(np.abs(img - shade(fit, r.gbuffer("sphere", cam, 48), cam, LIGHTS[:1])).mean())
        r.release()
    assert errs[1] < 0.5 * errs[0]
    assert errs[1] < 0.02 * max(1.0, float(img.mean()))


def test_raw_plane_at_measured_view_and_light_reproduces_the_data(renderers):
    r = renderers("raw")
    data = r.fit.params["rgb"]                                 # [V, H, W, L, 3]
    s = ubo2003()
    for (vt, vp), (lt, lp) in [((0, 0), (0, 0)), ((30, 60), (45, 20)), ((75, 15), (60, 342)), ((60, 90), (15, 300))]:
        v, l = s.find(vt, vp), s.find(lt, lp)
        img, _ = r.render("plane", Camera(vt, vp), [Light.directional(lt, lp)], size=8)
        np.testing.assert_allclose(img, data[v, :, :, l], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("model_id", ["klobe", "ptm", "lafortune", "pca"])
def test_plane_at_measured_view_and_light_reproduces_the_model(renderers, model_id):
    """Pixel = colour * luminance of the pinned formula at that field and light (written out here)."""
    r = renderers(model_id)
    fit, s = r.fit, ubo2003()
    vt, vp, lt, lp = 45.0, 140.0, 30.0, 270.0
    v, j = s.find(vt, vp), s.find(lt, lp)
    l, vv = sph_to_vec(lt, lp), sph_to_vec(vt, vp)
    p = fit.params
    if model_id == "klobe":
        d = np.einsum("hwkc,c->hwk", p["lobes"][v, ..., :3], l)
        y = np.where(d > 0, np.maximum(d, 0) ** p["lobes"][v, ..., 3], 0).sum(-1)
    elif model_id == "ptm":
        y = p["coeffs"][v] @ np.array([l[0] ** 2, l[1] ** 2, l[0] * l[1], l[0], l[1], 1.0])
    elif model_id == "lafortune":
        d = np.einsum("hwkc,c->hwk", p["lobes"][..., 1:4], l * vv)
        y = p["rho_d"][..., 0] + (p["lobes"][..., 0] * np.maximum(d, 0) ** p["lobes"][..., 4]).sum(-1)
        y = y * max(l[2], 0.0)  # the light's cosine (lafortune's default cosine=True)
    else:
        y = p["mean"][v, j] + p["weights"][v] @ p["basis"][v, :, j]
    colour = fit.colour[v] if fit.colour.ndim == 4 else fit.colour
    img, _ = r.render("plane", Camera(vt, vp), [Light.directional(lt, lp)], size=8)
    np.testing.assert_allclose(img, y[..., None] * colour, rtol=2e-5, atol=2e-6)


@pytest.mark.parametrize("model_id", ["klobe", "ptm", "lafortune", "pca", "raw", "neural"])
def test_plane_matches_the_registered_model_evaluation(renderers, registered_rgb, model_id):
    """Cross-check with models.<id>.evaluate_rgb (the other engineers' jax code) at a measured view/light."""
    r = renderers(model_id)
    vt, vp, lt, lp = 60.0, 36.0, 45.0, 100.0
    img, _ = r.render("plane", Camera(vt, vp), [Light.directional(lt, lp)], size=8)
    expect = registered_rgb(r.fit, ubo2003().find(vt, vp), sph_to_vec(lt, lp), sph_to_vec(vt, vp))
    np.testing.assert_allclose(img, expect, rtol=1e-4, atol=1e-5)


def test_lights_add_up_and_lights_below_the_horizon_contribute_nothing(renderers):
    r = renderers("klobe")
    cam = Camera(30.0, 0.0)
    a, _ = r.render("sphere", cam, LIGHTS[:1], size=32)
    b, _ = r.render("sphere", cam, LIGHTS[1:], size=32)
    ab, _ = r.render("sphere", cam, LIGHTS, size=32)
    np.testing.assert_allclose(ab, a + b, rtol=1e-5, atol=1e-6)
    below, _ = r.render("plane", cam, [Light(direction=np.array([0.3, 0.2, -0.93]))], size=8)
    assert np.all(below == 0)


def test_float16_high_exponents_never_flip_pixels(gl, fit_factory):
    """n up to 1e3 stored as half floats: no NaN/Inf, and no pixel black or saturated where float32 is not."""
    fit = fit_factory("klobe", seed=3)
    rng = np.random.default_rng(7)
    lobes = fit.params["lobes"]
    lobes[..., 3] = 10.0 ** rng.uniform(1.0, 3.0, lobes.shape[:-1])          # n in [10, 1000]
    # lobe axes of norm slightly above 1 around the normal: d^n spans many orders of magnitude
    axis = rng.normal(0, 0.15, lobes.shape[:-1] + (3,))
    axis[..., 2] += 1.0
    norm = rng.uniform(0.98, 1.02, lobes.shape[:-1] + (1,))
    lobes[..., :3] = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * norm
    cam = Camera(20.0, 45.0)
    lights = [Light.directional(10.0, 200.0)]
    imgs = {}
    for dtype in ("f32", "f16"):
        r = GLRenderer(fit, dtype=dtype, cube_resolution=CUBE)
        imgs[dtype], mask = r.render("sphere", cam, lights, size=64)
        if dtype == "f16":
            ref = shade(fit, r.gbuffer("sphere", cam, 64), cam, lights, dtype="f16", cube_resolution=CUBE)
        r.release()
    y32, y16 = imgs["f32"][mask].sum(-1), imgs["f16"][mask].sum(-1)
    assert np.all(np.isfinite(imgs["f16"]))
    assert not np.array_equal(imgs["f16"], imgs["f32"])                      # the half rounding is in play
    lit = y32 > 1e-3
    assert lit.mean() > 0.2
    black = lit & (y16 <= 1e-6 * y32)
    white = y16 >= np.maximum(1e3 * y32, 3 * np.exp(11.0))
    assert black.sum() == 0 and white.sum() == 0
    # the half-float render is the reference evaluated on half-rounded parameters
    np.testing.assert_allclose(imgs["f16"], ref, rtol=2e-3, atol=1e-4)


def test_float16_out_of_range_parameters_stay_finite(gl, fit_factory):
    """A parameter beyond the half-float range is clipped to 65504 on upload, never Inf (Inf * 0 = NaN)."""
    fit = fit_factory("ptm")
    fit.params["coeffs"][:, 2, 3, 0] = 1e6
    r = GLRenderer(fit, dtype="f16", cube_resolution=CUBE)
    img, _ = r.render("plane", Camera(0, 0), [Light.directional(0, 0)], size=8)   # u = 0: 1e6 * 0
    r.release()
    assert np.all(np.isfinite(img))


@pytest.mark.parametrize("dtype", ["f32", "f16"])
def test_raw_light_atlas_is_uploaded_layer_by_layer_as_the_whole_array(gl, fit_factory, dtype):
    """raw's light atlas is made and uploaded one field at a time (TextureLayers; at 256^2 x 81 x 81 the whole
    float32 atlas is 5.2 GB): the texture read back equals the atlas of the module docstring's formula, texel
    ``(x + (j % tiles_x) W, y + (j // tiles_x) H)`` of layer ``field`` = ``rgb[field, y, x, j]``, in the storage
    dtype (f16: clipped to 65504, never Inf), and ``np.asarray`` of the layers is that array too."""
    from btfbench.gpu.packing import numpy_dtype, pack_fit
    from btfbench.models.base import TextureLayers
    from btfbench.models.raw import atlas_tiles

    fit = fit_factory("raw", texels=5)
    rgb = fit.params["rgb"]
    rgb[3, 1, 2, 7] = 1e6                                                    # beyond the half-float range
    v, h, w, n_l, _ = rgb.shape
    tx = atlas_tiles(n_l)
    ty = -(-n_l // tx)
    expected = np.zeros((v, ty * h, tx * w, 3), np.float32)
    for j in range(n_l):
        expected[:, (j // tx) * h:(j // tx + 1) * h, (j % tx) * w:(j % tx + 1) * w] = rgb[:, :, :, j]
    if dtype == "f16":
        expected = np.clip(expected, -65504, 65504)
    expected = expected.astype(numpy_dtype(dtype))
    packed = pack_fit(fit, dtype)
    assert isinstance(packed.params, TextureLayers) and packed.params.nbytes == expected.nbytes
    np.testing.assert_array_equal(np.asarray(packed.params), expected)
    r = GLRenderer(fit, dtype=dtype, cube_resolution=CUBE)
    try:
        tex = r.textures["u_params"]
        back = np.frombuffer(tex.read(), numpy_dtype(dtype)).reshape(expected.shape)
    finally:
        r.release()
    np.testing.assert_array_equal(back, expected)
    assert np.isfinite(back).all()


@pytest.mark.parametrize("model_id", ["klobe", "raw"])
def test_identity_index_equals_no_index(renderers, model_id):
    r = renderers(model_id)
    h, w = r.packed.texels
    ident = np.stack(np.mgrid[0:h, 0:w], -1)
    ri = renderers(model_id, index=ident)
    for scene in ("plane", "sphere"):
        a, _ = r.render(scene, Camera(40, 10), LIGHTS, size=32, tiling=2.0)
        b, _ = ri.render(scene, Camera(40, 10), LIGHTS, size=32, tiling=2.0)
        assert np.array_equal(a, b)
    ri.release()


@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
def test_permuted_index_matches_the_reference(renderers, filter):
    r = renderers("ptm")
    rng = np.random.default_rng(1)
    h, w = r.packed.texels
    index = np.stack([rng.integers(0, h, (12, 20)), rng.integers(0, w, (12, 20))], -1)
    ri = renderers("ptm", index=index)
    cam = Camera(35.0, 250.0)
    img, _ = ri.render("sphere", cam, LIGHTS, size=40, filter=filter)
    ref = shade(r.fit, ri.gbuffer("sphere", cam, 40), cam, LIGHTS, index=index, cube_resolution=CUBE, filter=filter)
    assert np.abs(img - ref).mean() < 1e-3
    plain, _ = r.render("sphere", cam, LIGHTS, size=40, filter=filter)
    assert np.abs(plain - img).mean() > 1e-2        # the index does change the picture
    ri.release()
    with pytest.raises(ValueError, match="outside"):
        GLRenderer(r.fit, index=index + h)


@pytest.mark.parametrize("model_id", sorted(set(MODELS) - set(MODEL_IDS)))
def test_plugin_models_render_through_their_own_hook(gl, registered_rgb, model_id):
    """A registered plugin model (the example hsh, registered by tests/conftest.py) packs generically, renders
    through its ``glsl_hook`` and matches its own evaluate_rgb on the plane at a measured view and light."""
    fit = random_fit(model_id, ubo2003(), 8, 8, np.random.default_rng(1))
    r = GLRenderer(fit, cube_resolution=CUBE)
    try:
        vt, vp, lt, lp = 60.0, 36.0, 45.0, 100.0
        img, _ = r.render("plane", Camera(vt, vp), [Light.directional(lt, lp)], size=8)
    finally:
        r.release()
    expect = registered_rgb(fit, ubo2003().find(vt, vp), sph_to_vec(lt, lp), sph_to_vec(vt, vp))
    np.testing.assert_allclose(img, expect, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("model_id", sorted(set(MODELS) - set(MODEL_IDS)))
def test_plugin_models_gl_matches_the_cpu_reference_on_a_sphere(gl, model_id):
    """Between measured views the shared shader's view interpolation of a plugin's hook equals the CPU reference,
    which evaluates the plugin through its own jax ``evaluate`` (no numpy twin exists for a plugin)."""
    fit = random_fit(model_id, ubo2003(), 8, 8, np.random.default_rng(2))
    r = GLRenderer(fit, cube_resolution=CUBE)
    try:
        cam = Camera(50.0, 100.0)
        img, mask = r.render("sphere", cam, LIGHTS, size=32)
        ref = shade(fit, r.gbuffer("sphere", cam, 32), cam, LIGHTS, cube_resolution=CUBE)
    finally:
        r.release()
    assert mask.mean() > 0.3 and np.all(np.isfinite(img))
    assert np.abs(img - ref).mean() < 1e-3


def test_unknown_model_is_a_clear_error(fit_factory):
    from btfbench.gpu.packing import pack_fit

    fit = fit_factory("ptm")
    fit.model_id = "no-such-model"
    with pytest.raises(ValueError, match="cannot render a fit of model 'no-such-model'"):
        pack_fit(fit)



# --- texel filters ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
@pytest.mark.parametrize("model_id", MODEL_IDS)
def test_texel_filters_match_the_cpu_reference_on_a_tiled_sphere(renderers, model_id, filter):
    r = renderers(model_id)
    cam = Camera(50.0, 100.0)
    tiling = (3.0, 1.5)                                             # (along u, along v): square texels
    img, mask = r.render("sphere", cam, LIGHTS, size=32, tiling=tiling, filter=filter)
    ref = shade(r.fit, r.gbuffer("sphere", cam, 32), cam, LIGHTS, tiling=tiling, cube_resolution=CUBE, filter=filter)
    assert np.all(np.isfinite(img)) and mask.mean() > 0.3
    assert np.abs(img - ref).mean() < 1e-3
    # nearest: a pixel on a texel border may pick the other texel; bilinear is continuous there
    assert np.mean(np.abs(img - ref).max(-1) > 1e-4 * max(1.0, float(np.abs(ref).max()))) < 0.01


@pytest.mark.parametrize("model_id", ["klobe", "raw", "neural"])
def test_bilinear_filter_blends_the_model_outputs_at_the_four_texels(renderers, model_id):
    """On the plane (one view and light for every pixel) the bilinear frame is the stencil blend of the
    per-texel radiance (the plane at one pixel per texel centre), not the radiance of blended parameters."""
    from btfbench.gpu.reference import bilinear_stencil

    r = renderers(model_id)
    cam, lights = Camera(35.0, 40.0), [Light.directional(50.0, 160.0)]
    h, w = r.packed.texels
    per_texel, _ = r.render("plane", cam, lights, size=(w, h), filter="nearest")
    at_centres, _ = r.render("plane", cam, lights, size=(w, h), filter="bilinear")
    np.testing.assert_allclose(at_centres, per_texel, rtol=1e-5, atol=1e-6)     # weight 1 at a texel centre
    img, _ = r.render("plane", cam, lights, size=44, tiling=1.5, filter="bilinear")
    uv = r.gbuffer("plane", cam, 44)["uv"].reshape(-1, 2)
    rows, cols, weights = bilinear_stencil(uv, 1.5, (h, w))
    expect = np.einsum("pk,pkc->pc", weights, per_texel[rows, cols]).reshape(img.shape)
    np.testing.assert_allclose(img, expect, rtol=1e-4, atol=1e-5)
    nearest, _ = r.render("plane", cam, lights, size=44, tiling=1.5, filter="nearest")
    assert np.abs(nearest - img).mean() > 1e-3 * float(np.abs(img).mean())        # the filter changes the frame


def test_unknown_texel_filter_is_a_clear_error(renderers):
    r = renderers("ptm")
    with pytest.raises(ValueError, match="unknown texel filter 'cubic'"):
        r.render("plane", Camera(), LIGHTS, size=8, filter="cubic")
