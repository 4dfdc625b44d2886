"""Texture storage precisions (:mod:`btfbench.gpu.storage`): 8-bit codes with a scale and offset per channel.

The GL tests compare the shader at ``u8`` with the CPU reference at ``u8`` (both dequantise the same codes:
agreement to float32 round-off, as at f32) and check that the quantisation is really in play (the image moves
away from f32 by far more than that).  The rest needs no GL: round trips within half a step, bytes, and
``btfbench score --precision`` scoring exactly the dequantised parameters.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.gpu.packing import pack_fit
from btfbench.gpu.storage import quantise, quantise_fit, stored_fit, unit_lobes
from btfbench.models import MODELS
from btfbench.models.registry import spec_of
from btfbench.models.testing import model_options, random_fit

U8_MODELS = ("klobe", "ptm", "lafortune", "pca", "neural")
CUBE = 64


def small_fit(model_id: str, texels: int = 6, seed: int = 3):
    opts = model_options(model_id, lobes=2, components=3)
    return random_fit(model_id, ubo2003(), texels, texels, np.random.default_rng(seed), **opts)


def test_the_built_in_models_declare_u8_except_raw():
    for model_id in U8_MODELS:
        assert "u8" in spec_of(model_id).precisions, model_id
    assert spec_of("raw").precisions == ("f32", "f16")
    with pytest.raises(ValueError, match="model raw has no u8 storage; it stores f32, f16"):
        pack_fit(small_fit("raw", 4), "u8")
    with pytest.raises(ValueError, match="model raw has no u8 storage"):
        stored_fit(small_fit("raw", 4), "u8")
    with pytest.raises(ValueError, match="unknown storage precision 'u4'"):
        stored_fit(small_fit("ptm", 4), "u4")


def test_quantise_known_values_and_round_trip_within_half_a_step(rng):
    # one field, 2 x 2 texels, two channels: [0, 1/3, 2/3, 1] and a constant
    a = np.array([0.0, 1 / 3, 2 / 3, 1.0]).reshape(1, 2, 2)
    x = np.stack([a, np.full_like(a, 0.25)], -1)
    q = quantise(x)
    np.testing.assert_array_equal(q.codes[..., 0].ravel(), [0, 85, 170, 255])
    np.testing.assert_array_equal(q.codes[..., 1], 0)
    np.testing.assert_allclose(q.scale, [[1.0, 0.0]]) and np.testing.assert_allclose(q.offset, [[0.0, 0.25]])
    np.testing.assert_allclose(q.values(), x, atol=1e-7)
    # random channels per field: every value within half a step (range / 510) plus float32 rounding
    x = rng.normal(0.0, 3.0, (3, 8, 8, 5)) + np.arange(5) * 10.0
    q = quantise(x)
    half_step = (x.max(axis=(1, 2)) - x.min(axis=(1, 2))) / 510.0
    err = np.abs(q.values() - x)
    assert np.all(err <= half_step[:, None, None] + 1e-5 * np.abs(x))
    assert err.max() > 0.5 * half_step.min()                           # the rounding is in play
    # a log2 channel: within half a step in log2, i.e. a relative error
    n = np.exp(rng.uniform(np.log(0.5), np.log(200.0), (2, 8, 8, 1)))
    q = quantise(n, log=np.array([True]))
    assert q.log.all()
    log_half_step = (np.log2(n).max(axis=(1, 2)) - np.log2(n).min(axis=(1, 2))) / 508.0
    assert np.all(np.abs(np.log2(q.values()) - np.log2(n)) <= log_half_step[:, None, None] + 1e-6)
    # a channel with a value <= 0 falls back to linear
    assert not quantise(n - 1.0, log=np.array([True])).log.any()
    with pytest.raises(ValueError, match="cannot quantise w: it holds non-finite values"):
        quantise(np.full((1, 2, 2, 1), np.nan), name="w")


@pytest.mark.parametrize("model_id", U8_MODELS)
def test_u8_parameter_textures_cost_a_quarter_of_f32(model_id):
    fit = small_fit(model_id)
    f32, f16, u8 = (pack_fit(fit, d) for d in ("f32", "f16", "u8"))
    assert u8.params.dtype == np.uint8 and u8.params.shape == f32.params.shape
    assert u8.params.nbytes * 4 == f32.params.nbytes and u8.colour.nbytes * 4 == f32.colour.nbytes
    assert f16.params.nbytes * 2 == f32.params.nbytes
    # shared arrays stay half; the table: two float32 per channel of every layer and colour field
    if f32.shared is not None:
        assert u8.shared.dtype == np.float16 and u8.shared.shape == f32.shared.shape
    assert u8.quant.shape == (2, len(u8.params) + len(u8.colour), 4)
    assert u8.nbytes == (f32.params.nbytes + f32.colour.nbytes) // 4 + (0 if f32.shared is None else
                                                                        f32.shared.nbytes // 2) + u8.quant.nbytes


@pytest.mark.parametrize("model_id", U8_MODELS)
def test_storage_bytes_count_what_the_8bit_form_holds(model_id):
    from btfbench.experiments.ratedistortion import storage_bytes

    fit = small_fit(model_id)
    model = MODELS[model_id](**fit.options)
    q = quantise_fit(fit)
    n_lights = len(fit.light_sampling)
    sb = storage_bytes(model, fit.height, fit.width, len(fit.view_sampling), n_lights, "uint8")
    shared_half = 2 * sum(int(np.prod(fit.params[k].shape)) for k in model.shared_shapes(n_lights))
    assert sb.per_texel * fit.height * fit.width + sb.shared == q.nbytes + shared_half


@pytest.mark.parametrize("model_id", U8_MODELS)
def test_stored_fit_is_the_dequantised_parameters(model_id):
    """The u8 fit holds per-texel values within half a step of the fit's (log2 channels: relative; lobes of a
    spec's ``unit_lobes`` in their rewritten form), shared arrays rounded to half; f16 rounds everything to half."""
    fit = small_fit(model_id)
    q8, q16 = stored_fit(fit, "u8"), stored_fit(fit, "f16")
    model = MODELS[model_id](**fit.options)
    per_texel = set(model.param_shapes(len(fit.light_sampling)))
    log, forms = spec_of(model_id).log_storage, spec_of(model_id).unit_lobes
    axes = (1, 2) if fit.per_view else (0, 1)
    for name, a in fit.params.items():
        a = np.asarray(a, np.float64)
        if name == "light_dirs":                                        # a sampling, not a texture: kept
            np.testing.assert_array_equal(q8.params[name], fit.params[name])
            continue
        np.testing.assert_array_equal(q16.params[name], np.float16(a).astype(np.float32))
        if name not in per_texel:
            np.testing.assert_array_equal(q8.params[name], np.float16(a).astype(np.float32))
            continue
        value = np.asarray(q8.params[name], np.float64)
        if name in forms:
            a = unit_lobes(a, *forms[name]).astype(np.float64)
        lin = np.ones(a.shape[-1], bool)
        lin[list(log.get(name, ()))] = False
        step = (a.max(axis=axes, keepdims=True) - a.min(axis=axes, keepdims=True)) / 510.0
        assert np.all((np.abs(value - a) <= step + 1e-6 * np.abs(a))[..., lin]), name
        if not lin.all():
            la = np.log2(a[..., ~lin])
            # codes 1..255 span the log2 range (code 0 is 0): half a step is range / 508
            lstep = (la.max(axis=axes, keepdims=True) - la.min(axis=axes, keepdims=True)) / 508.0
            assert np.all(np.abs(np.log2(value[..., ~lin]) - la) <= lstep + 1e-6)
        assert not np.array_equal(value, a)
    step = (fit.colour.max(axis=axes, keepdims=True) - fit.colour.min(axis=axes, keepdims=True)) / 510.0
    assert np.all(np.abs(q8.colour - fit.colour) <= step + 1e-6)
    assert stored_fit(fit, "f32") is fit and q8.record["storage"] == "u8"


def _dequantised_by_hand(fit, name):
    """Independent of gpu/storage.py: rint((x - lo) / (hi - lo) * 255) per channel and field, read back as
    code / 255 * (hi - lo) + lo in float32 (linear channels only)."""
    a = np.asarray(fit.params[name], np.float64)
    lo, hi = a.min(axis=(1, 2), keepdims=True), a.max(axis=(1, 2), keepdims=True)
    lo32, s32 = lo.astype(np.float32), (hi - lo).astype(np.float32)
    codes = np.rint((a - lo32) / s32 * 255.0)
    return (codes.astype(np.float32) / np.float32(255) * s32 + lo32).astype(np.float32)


def test_score_precision_scores_what_the_shader_sees(tmp_path, capsys):
    """``btfbench score --precision u8`` equals the score of the hand-dequantised fit and differs from f32."""
    from btfbench.cli import main
    from btfbench.data.container import BTF
    from btfbench.data.io import save_native
    from btfbench.fitting.evaluation import reconstruct, score

    fit = small_fit("ptm", texels=4)
    rgb = reconstruct(fit, (fit.view_sampling, fit.light_sampling), kind="rgb")     # [V, L, H, W, 3]
    data = tmp_path / "ptm.btfn"
    save_native(BTF(rgb, fit.view_sampling, fit.light_sampling, name="ptm"), data)
    fit.save(tmp_path / "ptm.fit")
    results = {}
    for precision in ("f32", "f16", "u8"):
        assert main(["score", str(data), str(tmp_path / "ptm.fit"), "--json", "--precision", precision]) == 0
        results[precision] = json.loads(capsys.readouterr().out)
        assert results[precision]["precision"] == precision
    err = {p: r["mean_abs_luminance_error"] for p, r in results.items()}
    assert err["f32"] < 1e-6 < err["f16"] < err["u8"]
    colour = np.asarray(stored_fit(fit, "u8").colour)
    by_hand = dataclasses.replace(fit, params={"coeffs": _dequantised_by_hand(fit, "coeffs")}, colour=colour)
    btf = BTF(rgb, fit.view_sampling, fit.light_sampling, name="ptm")
    expected = score(btf, by_hand)
    assert results["u8"]["mean_abs_luminance_error"] == pytest.approx(expected["mean_abs_luminance_error"],
                                                                      rel=1e-5)
    assert results["u8"]["rmse"] == pytest.approx(expected["rmse"], rel=1e-5)
    # a model without 8-bit storage is refused before the data is read
    raw = small_fit("raw", texels=4)
    raw.save(tmp_path / "raw.fit")
    assert main(["score", str(tmp_path / "missing.btfn"), str(tmp_path / "raw.fit"), "--precision", "u8"]) == 2
    assert "model raw has no u8 storage" in capsys.readouterr().err


# --- GL ---------------------------------------------------------------------------------------------------

def _gl_matches_the_reference(fit) -> dict:
    """Renders ``fit`` on a sphere (GL) at f32 and u8 storage, checks each against the CPU reference of the same
    storage and returns the GL images by storage."""
    from btfbench.gpu.reference import shade
    from btfbench.gpu.renderer import GLRenderer
    from btfbench.gpu.scene import Camera, Light

    lights = [Light.directional(40.0, 200.0), Light.point([1.07, 2.13, 3.01], 14.0)]
    cam = Camera(50.0, 100.0)
    images = {}
    for dtype in ("f32", "u8"):
        r = GLRenderer(fit, dtype=dtype, cube_resolution=CUBE)
        try:
            img, mask = r.render("sphere", cam, lights, size=40)
            ref = shade(fit, r.gbuffer("sphere", cam, 40), cam, lights, dtype=dtype, cube_resolution=CUBE)
        finally:
            r.release()
        images[dtype] = img
        scale = max(1.0, float(np.abs(ref).max()))
        assert np.all(np.isfinite(img)) and mask.mean() > 0.3
        assert np.abs(img - ref).mean() < 2e-5 * scale, dtype
        assert np.mean(np.abs(img - ref).max(-1) > 1e-4 * scale) < 0.005, dtype
    return images


@pytest.mark.gl
@pytest.mark.parametrize("model_id", U8_MODELS + ("hsh",))
def test_u8_gl_matches_the_cpu_reference(gl, model_id):
    """Every model with u8 storage, the example plugin (its own hook, the jax reference) included."""
    assert "u8" in spec_of(model_id).precisions
    images = _gl_matches_the_reference(small_fit(model_id, texels=8))
    moved = np.abs(images["u8"] - images["f32"]).mean()
    assert moved > 1e-4 * max(1.0, float(np.abs(images["f32"]).max()))   # quantisation visible, far above parity


@pytest.mark.gl
@pytest.mark.parametrize("order", (1, 3, 4))
def test_ptm_of_every_order_renders_with_gl_equal_to_the_cpu_reference(gl, order):
    """PTM's hook at orders other than the paper's 2 (PARAM_GROUPS layers per view, the generic polynomial)
    equals the CPU reference between measured views, at f32 and through 8-bit storage."""
    fit = random_fit("ptm", ubo2003(), 8, 8, np.random.default_rng(order), order=order)
    assert fit.params["coeffs"].shape[-1] == (order + 1) * (order + 2) // 2
    _gl_matches_the_reference(fit)


@pytest.mark.parametrize("model_id", U8_MODELS)
def test_a_fit_saved_in_8bit_storage_reads_back_as_the_stored_fit(tmp_path, model_id):
    """``save_stored(fit, path, "u8")`` writes codes and tables; read back it is ``stored_fit(fit, "u8")``
    exactly, re-packed at u8 it gives the same codes, and its parameters take about a quarter of the bytes."""
    from btfbench.gpu.storage import save_stored
    from btfbench.models import load_fit

    fit = small_fit(model_id, texels=8)
    fit.save(tmp_path / "f32.fit")
    save_stored(fit, tmp_path / "u8.fit", "u8")
    back, expected = load_fit(tmp_path / "u8.fit"), stored_fit(fit, "u8")
    assert back.record["storage"] == "u8"
    for name, a in expected.params.items():
        np.testing.assert_array_equal(back.params[name], a)
    np.testing.assert_array_equal(back.colour, expected.colour)
    np.testing.assert_array_equal(pack_fit(back, "u8").params, pack_fit(fit, "u8").params)
    np.testing.assert_allclose(pack_fit(back, "u8").quant, pack_fit(fit, "u8").quant, rtol=1e-6, atol=1e-7)
    with np.load(tmp_path / "f32.fit" / "params.npz") as z32, np.load(tmp_path / "u8.fit" / "params.npz") as z8:
        def nbytes(z, prefixes):
            return sum(z[k].nbytes for k in z.files if k.startswith(prefixes))
        per_texel = tuple(f"param__{k}" for k in quantise_fit(fit).params) + ("colour",)
        assert nbytes(z8, ("q8__",)) * 4 == nbytes(z32, per_texel)


def test_a_log2_channel_stores_zero_exactly():
    # null lobes (0) beside positive values spanning decades: code 0 is 0, the rest within half a log2 step
    x = np.array([0.0, 1e-6, 1e-3, 0.5, 0.0, 4.0, 300.0, 2.0]).reshape(1, 2, 4, 1)
    q = quantise(x, log=np.array([True]))
    assert q.log.all()
    codes = q.codes.ravel()
    assert codes[0] == codes[4] == 0 and codes[1] == 1 and codes[6] == 255
    v = q.values()
    assert v.ravel()[0] == 0.0 and v.ravel()[4] == 0.0
    pos = x > 0
    half_step = (np.log2(300.0) - np.log2(1e-6)) / 508.0
    assert np.all(np.abs(np.log2(v[pos]) - np.log2(x[pos])) <= half_step + 1e-6)
    # a negative value: linear
    assert not quantise(x - 0.1, log=np.array([True])).log.any()


def test_unit_lobes_rewrites_lobes_exactly(rng):
    """Lafortune lobes rho_s * max(C . w, 0)^n with C scaled to max |C_i| = 1 have the same values (float32
    rounding), rho_s then the largest value over the hemisphere; peaks are capped at UNIT_PEAK_MAX by leaving
    |C| above 1; a lobe within UNIT_TOLERANCE of the form is left alone; rho_s = 0 stays 0."""
    from btfbench.gpu.storage import UNIT_PEAK_MAX

    n = rng.uniform(0.5, 8.0, (4, 5))
    lobes = np.concatenate([rng.uniform(0.01, 1.0, (4, 5, 1)), rng.normal(0.0, 1.5, (4, 5, 3)), n[..., None]], -1)
    lobes[0, 0] = (1e-30, 900.0, -900.0, 850.0, 80.0)        # peak 1e-30 * 900^80 ~ 2e206: capped
    lobes[0, 1] = (0.0, 5.0, 1.0, 1.0, 2.0)                  # a null lobe
    lobes[0, 2] = (0.3, 0.2, -1.01, 0.5, 30.0)               # already (nearly) in the form: kept
    out = unit_lobes(lobes, 0, (1, 2, 3), 4).astype(np.float64)
    np.testing.assert_array_equal(out[0, 2], np.float32(lobes[0, 2]))
    assert out[0, 1, 0] == 0.0 and np.max(np.abs(out[0, 1, 1:4])) == pytest.approx(1.0)
    assert out[0, 0, 0] == pytest.approx(UNIT_PEAK_MAX, rel=1e-5) and np.max(np.abs(out[0, 0, 1:4])) > 1.0
    free = np.ones((4, 5), bool)
    free[0, :3] = False
    np.testing.assert_allclose(np.max(np.abs(out[..., 1:4]), -1)[free], 1.0, rtol=1e-6)
    w = rng.uniform(-1.0, 1.0, (50, 3)) / 3.0                 # sum |w_i| <= 1, as for products l_i v_i
    def value(p):
        d = np.einsum("pc,...c->p...", w, p[..., 1:4])
        return p[..., 0] * np.where(d > 0, np.abs(d) ** p[..., 4], 0.0)
    before, after = value(lobes), value(out)
    ok = before < 1e30
    np.testing.assert_allclose(after[ok], before[ok], rtol=1e-4, atol=1e-30)
    assert np.all(after[:, free] <= out[..., 0][free] * (1 + 1e-6))  # max |C_i| = 1: at most the peak


def _extreme_lafortune(texels: int = 8, seed: int = 5):
    """A Lafortune fit of 2 lobes with exponents 20..84, each lobe's C scaled by t in [0.8, 1.12] and rho_s by
    t^-n: the same lobes as peak * (axis . w)^n (peak 0.2..1), stored with rho_s over 1e-4..1.5e7."""
    rng = np.random.default_rng(seed)
    fit = random_fit("lafortune", ubo2003(), texels, texels, rng, lobes=2)
    shape = fit.params["lobes"].shape[:3]
    n = rng.uniform(20.0, 84.0, shape)
    peak = rng.uniform(0.2, 1.0, shape)
    axis = np.array([-1.0, -1.0, 1.0]) + rng.normal(0.0, 0.05, shape + (3,))
    axis /= np.abs(axis).max(-1, keepdims=True)
    t = np.exp(rng.uniform(np.log(0.8), np.log(1.12), shape))
    lobes = np.concatenate([(peak / t ** n)[..., None], axis * t[..., None], n[..., None]], -1)
    params = dict(fit.params, lobes=lobes.astype(np.float32), rho_d=np.full(fit.params["rho_d"].shape, 0.05,
                                                                              np.float32))
    return dataclasses.replace(fit, params=params)


def _lafortune_luminance(fit) -> np.ndarray:
    """Luminance ``[P, H, W]`` at every (view, light) pair of the fit's sampling, by the hook's formula
    (``models/lafortune.glsl``: the power capped at e^11, times the light's cosine), float64."""
    v, l = fit.view_sampling.vectors, fit.light_sampling.vectors
    w = (l[None, :, :] * v[:, None, :]).reshape(-1, 3)
    lobes = np.asarray(fit.params["lobes"], np.float64)
    d = np.einsum("pc,hwkc->phwk", w, lobes[..., 1:4])
    with np.errstate(divide="ignore"):
        power = np.where(d > 0, np.exp(np.minimum(lobes[..., 4] * np.log(np.where(d > 0, d, 1.0)), 11.0)), 0.0)
    y = np.asarray(fit.params["rho_d"], np.float64)[..., 0] + np.sum(lobes[..., 0] * power, -1)
    cosine = np.maximum(np.tile(l[:, 2], len(v)), 0.0)
    return y * cosine[:, None, None]


def test_u8_lafortune_with_extreme_exponents_stays_close():
    """8-bit storage of lobes whose rho_s spans 11 decades (|C| up to 1.12, n up to 84): at every sampled
    (view, light) pair the stored fit's luminance is within 1 % of the fit's on average and 5 % of its largest
    value everywhere (rho_s and C quantised as they were fitted: 16 % and 97 %)."""
    fit = _extreme_lafortune()
    assert fit.params["lobes"][..., 0].max() / fit.params["lobes"][..., 0].min() > 1e10
    y32, y8 = _lafortune_luminance(fit), _lafortune_luminance(stored_fit(fit, "u8"))
    err = np.abs(y8 - y32)
    assert err.mean() <= 0.01 * y32.mean()
    assert err.max() <= 0.05 * y32.max()
    # the shader reads the same stored lobes: a fit saved at u8 re-packs to the same codes
    back = stored_fit(fit, "u8")
    np.testing.assert_array_equal(pack_fit(back, "u8").params, pack_fit(fit, "u8").params)


@pytest.mark.gl
def test_u8_lafortune_with_extreme_exponents_gl_matches_the_cpu_reference(gl):
    """The rewritten lobes reach the shader through the same codes and tables: GL = CPU reference at u8."""
    from btfbench.gpu.reference import shade
    from btfbench.gpu.renderer import GLRenderer
    from btfbench.gpu.scene import Camera, Light

    fit = _extreme_lafortune()
    lights = [Light.directional(40.0, 200.0), Light.point([1.07, 2.13, 3.01], 14.0)]
    cam = Camera(50.0, 100.0)
    r = GLRenderer(fit, dtype="u8", cube_resolution=CUBE)
    try:
        img, mask = r.render("sphere", cam, lights, size=40)
        ref = shade(fit, r.gbuffer("sphere", cam, 40), cam, lights, dtype="u8", cube_resolution=CUBE)
    finally:
        r.release()
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.all(np.isfinite(img)) and mask.mean() > 0.3
    assert np.abs(img - ref).mean() < 2e-5 * scale
    assert np.mean(np.abs(img - ref).max(-1) > 1e-4 * scale) < 0.005
