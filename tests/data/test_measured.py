"""Measured-like captures (:mod:`btfbench.data.synthetic.measured`): each step changes the clean data the way
its docstring says, measured on the output."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.colour import luminance, srgb_encode
from btfbench.data.directions import from_vectors, sph_to_vec
from btfbench.data.io import load_native, save_native
from btfbench.data.io.images import decode_lut, quantise_srgb
from btfbench.data.synthetic import generate, generate_to
from btfbench.data.synthetic.measured import (MEASURED_KEYS, MeasuredSettings, apply, jpeg_roundtrip,
                                              measure_view, measured_settings, noise_variance, sensor_noise)

#: 25 directions (theta 0..75) for cheap captures.
SMALL = from_vectors(sph_to_vec(np.repeat([0, 30, 50, 75], [1, 6, 8, 10]),
                                np.concatenate([[0], np.arange(6) * 60, np.arange(8) * 45, np.arange(10) * 36])),
                     name="small25")


@pytest.fixture(scope="module")
def flat():
    """``flat`` at 32^2: smooth periodic albedo times cos(theta_l), the same image in every view."""
    return generate("flat", texels=32, sampling=SMALL, seed=1)


@pytest.fixture(scope="module")
def corduroy():
    return generate("corduroy", texels=16, sampling=SMALL, seed=0)


def _shift_estimate(ref, img, up: int = 20) -> np.ndarray:
    """Phase correlation: ``(dy, dx)`` with ``img(y, x) ~ ref(y - dy, x - dx)``, the peak of the cross-power
    spectrum's inverse upsampled ``up`` times by zero padding (resolution 1 / up texel)."""
    n = ref.shape[0]
    cross = np.fft.fftshift(np.fft.fft2(img - img.mean()) * np.conj(np.fft.fft2(ref - ref.mean())))
    big = np.zeros((n * up, n * up), complex)
    o = (n * up - n) // 2
    big[o:o + n, o:o + n] = cross
    corr = np.abs(np.fft.ifft2(np.fft.ifftshift(big)))
    peak = np.asarray(np.unravel_index(np.argmax(corr), corr.shape), float) / up
    return np.where(peak > n / 2, peak - n, peak)


def test_values_lie_on_the_8bit_srgb_grid(corduroy):
    m = apply(corduroy, MeasuredSettings(), seed=0)
    lut = decode_lut(8)
    assert m.data.dtype == np.float32 and m.data.shape == corduroy.data.shape
    assert np.isin(m.data, lut).all()  # every value is one of the 256 decoded 8-bit levels
    codes = srgb_encode(m.data) * 255  # re-encoding gives integer code values
    np.testing.assert_allclose(codes, np.rint(codes), atol=1e-6)
    assert len(np.unique(m.data)) > 50
    # With an exposure the levels are divided by it (the data keep the clean units).
    m2 = apply(corduroy, MeasuredSettings(exposure=2.0), seed=0)
    assert np.isin(m2.data * np.float32(2.0), lut).all()


def test_jpeg_is_a_real_jpeg(corduroy):
    """The JPEG step changes the 8-bit codes, less at higher quality, and decodes what Pillow encodes."""
    rf = corduroy.data[3]
    base = dict(registration_px=0.0, photons=0.0)
    png, _ = measure_view(rf, 3, MeasuredSettings(jpeg_quality=0, **base))
    np.testing.assert_array_equal(png, decode_lut(8)[quantise_srgb(np.clip(rf, 0, 1))])  # 8-bit only
    errs = {}
    for q in (50, 75, 95):
        jpg, _ = measure_view(rf, 3, MeasuredSettings(jpeg_quality=q, **base))
        errs[q] = float(np.abs(luminance(jpg) - luminance(png)).mean())
    assert errs[50] > errs[75] > errs[95] > 0
    # Chroma subsampling costs luminance accuracy at the same quality (sRGB is not linear).
    s444, _ = measure_view(rf, 3, MeasuredSettings(jpeg_quality=75, jpeg_subsampling="4:4:4", **base))
    assert float(np.abs(luminance(s444) - luminance(png)).mean()) < errs[75]
    codes = quantise_srgb(np.clip(rf[:2], 0, 1))
    assert jpeg_roundtrip(codes, 0) is not codes and np.array_equal(jpeg_roundtrip(codes, 0), codes)
    with pytest.raises(ValueError, match="uint8"):
        jpeg_roundtrip(codes.astype(np.uint16), 75)


def test_registration_shift_recovered_by_phase_correlation(flat):
    """Every view is translated by the shift recorded in truth, within 0.06 texels, through noise and JPEG."""
    m = apply(flat, MeasuredSettings(registration_px=0.5), seed=4)
    shifts = m.truth["registration_shift_px"]
    assert shifts.shape == (flat.n_views, 2)
    length = np.linalg.norm(shifts, axis=1)
    assert length.max() <= 0.5 and length.max() > 0.3 and length.std() > 0.05  # random sub-texel shifts
    for v in range(flat.n_views):
        est = _shift_estimate(luminance(flat.data[v]).sum(0), luminance(m.data[v]).sum(0))
        np.testing.assert_allclose(est, shifts[v], atol=0.06, err_msg=f"view {v}")
    # No registration error: no shift to find.
    m0 = apply(flat, MeasuredSettings(registration_px=0.0), seed=4)
    assert np.all(m0.truth["registration_shift_px"] == 0)
    np.testing.assert_allclose(_shift_estimate(luminance(flat.data[5]).sum(0), luminance(m0.data[5]).sum(0)),
                               0.0, atol=0.06)


def test_per_image_registration(flat):
    st = MeasuredSettings(registration_px=0.5, registration_per="image", photons=0, jpeg_quality=0)
    out, info = measure_view(flat.data[2], 2, st, seed=1)
    assert info["shift_px"].shape == (flat.n_lights, 2)
    assert len({tuple(s) for s in info["shift_px"].round(6)}) == flat.n_lights


def test_sensor_noise_variance_is_a_plus_b_signal():
    """Var = signal / photons + (read_noise / photons)^2 (Foi et al. 2008), measured on 2e5 samples per level."""
    rng = np.random.default_rng(0)
    photons, read = 2000.0, 20.0
    levels = np.array([0.0, 0.01, 0.1, 0.5, 0.9])
    x = np.repeat(levels[:, None], 200_000, axis=1)
    noisy = sensor_noise(x, photons, read, rng)
    np.testing.assert_allclose(noisy.mean(axis=1), levels, atol=3e-4)  # unbiased
    np.testing.assert_allclose(noisy.var(axis=1), noise_variance(levels, photons, read), rtol=0.02)
    # The slope is the shot noise, the intercept the read noise: fit a + b * signal to the measured variances.
    b, a = np.polyfit(levels, noisy.var(axis=1), 1)
    assert b == pytest.approx(1 / photons, rel=0.03) and a == pytest.approx((read / photons) ** 2, rel=0.05)
    np.testing.assert_array_equal(sensor_noise(x[:, :5], 0, read, rng), x[:, :5])  # photons = 0: off


def test_clipping_at_full_scale(corduroy):
    """Highlights clip at 1 / exposure; the clipped count is that of the exposed clean values (noise off)."""
    st = MeasuredSettings(exposure=2.0, photons=0.0, registration_px=0.0, jpeg_quality=0)
    m = apply(corduroy, st, seed=0)
    assert m.data.max() == pytest.approx(0.5)
    expected = int((corduroy.data.astype(np.float64) * 2.0 >= 1.0).sum())
    assert expected > 0 and m.meta["measured"]["clipped_values"] == expected
    assert m.meta["measured"]["clipped_fraction"] == pytest.approx(expected / corduroy.data.size)
    assert np.all(m.data[corduroy.data * 2.0 >= 1.0] == pytest.approx(0.5))


def test_seeded_streamed_and_in_memory_agree(tmp_path):
    st = MeasuredSettings(registration_per="image")
    a = generate("knitted_wool", texels=8, sampling=SMALL, seed=3, measured=st)
    b = generate("knitted_wool", texels=8, sampling=SMALL, seed=3, measured=st)
    c = generate("knitted_wool", texels=8, sampling=SMALL, seed=4, measured=st)
    np.testing.assert_array_equal(a.data, b.data)
    assert not np.array_equal(a.data, c.data)
    assert a.name == "knitted_wool-measured" and a.meta["measured"]["jpeg_quality"] == 75
    path = generate_to(tmp_path / "m.btfn", "knitted_wool", texels=8, sampling=SMALL, seed=3, measured=st)
    streamed = load_native(path)
    np.testing.assert_array_equal(np.asarray(streamed.data), a.data)
    np.testing.assert_array_equal(streamed.truth["registration_shift_px"], a.truth["registration_shift_px"])
    assert streamed.meta["measured"] == a.meta["measured"] and streamed.name == a.name
    clean = generate("knitted_wool", texels=8, sampling=SMALL, seed=3)
    assert "measured" not in clean.meta and "registration_shift_px" not in clean.truth


def test_settings_are_checked():
    assert measured_settings(None) is None and measured_settings(False) is None
    assert measured_settings(True) == MeasuredSettings()
    assert measured_settings({"jpeg_quality": 90}).jpeg_quality == 90
    assert set(MEASURED_KEYS) == set(MeasuredSettings().to_json())
    for options, fragment in [({"jpeg_quality": 101}, "jpeg_quality: 101 lies outside"),
                              ({"jpeg_quality": 7.5}, "jpeg_quality: expected an integer"),
                              ({"photons": -1.0}, "photons: -1.0 lies outside"),
                              ({"exposure": float("inf")}, "exposure: must be finite"),
                              ({"registration_per": "pixel"}, "registration_per: 'pixel' is not one of"),
                              ({"jpeg_subsampling": "4:1:1"}, "jpeg_subsampling"),
                              ({"photon": 10.0}, "unknown keys ['photon']"),
                              ("yes", "expected true/false")]:
        with pytest.raises(ValueError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
            measured_settings(options)


@pytest.mark.parametrize("material", ["knitted_wool", "lafortune"])
def test_views_rendered_side_by_side_equal_one_at_a_time(monkeypatch, material):
    """generate renders RENDER_THREADS views at once; the values, the capture's per-view shifts (in view order)
    and its clipped count do not depend on it."""
    import btfbench.data.synthetic as synthetic

    st = MeasuredSettings(registration_per="image")
    monkeypatch.setattr(synthetic, "RENDER_THREADS", 1)
    one = generate(material, texels=8, sampling=SMALL, seed=3, measured=st)
    monkeypatch.setattr(synthetic, "RENDER_THREADS", 3)
    three = generate(material, texels=8, sampling=SMALL, seed=3, measured=st)
    np.testing.assert_array_equal(three.data, one.data)
    np.testing.assert_array_equal(three.truth["registration_shift_px"], one.truth["registration_shift_px"])
    assert three.meta == one.meta


def test_an_error_in_a_rendered_view_stops_generate_to_and_leaves_nothing(tmp_path, monkeypatch):
    import btfbench.data.synthetic.render as render

    calls = []
    original = render.HeightfieldRenderer.render_view

    def failing(self, view):
        calls.append(1)
        if len(calls) == 4:
            raise RuntimeError("render failed")
        return original(self, view)

    monkeypatch.setattr(render.HeightfieldRenderer, "render_view", failing)
    with pytest.raises(RuntimeError, match="render failed"):
        generate_to(tmp_path / "x.btfn", "corduroy", texels=8, sampling=SMALL, seed=1)
    assert not (tmp_path / "x.btfn").exists() and list(tmp_path.iterdir()) == []
    assert len(calls) <= 4 + 2  # the views already submitted finish; no later one starts


@pytest.mark.parametrize("material", ["corduroy", "klobe"])
def test_capture_of_a_saved_clean_rendering_equals_a_new_rendering(tmp_path, material):
    """``generate(clean=...)`` captures the clean views read back from a native store instead of rendering them
    again: the same values, content hash, name, meta and truth as a measured-like generation from scratch."""
    settings = MeasuredSettings(jpeg_quality=75)
    direct = generate(material, texels=8, sampling=SMALL, seed=3, measured=settings)
    save_native(generate(material, texels=8, sampling=SMALL, seed=3), tmp_path / "clean.btfn")
    clean = load_native(tmp_path / "clean.btfn", verify=True)
    derived = generate(material, texels=8, sampling=SMALL, seed=3, measured=settings, clean=clean)
    assert np.array_equal(derived.data, direct.data) and derived.content_hash == direct.content_hash
    assert derived.name == direct.name == f"{material}-measured"
    assert derived.meta == direct.meta
    assert sorted(derived.truth) == sorted(direct.truth)
    for key, value in direct.truth.items():
        assert derived.truth[key].dtype == value.dtype and np.array_equal(derived.truth[key], value), key


@pytest.mark.parametrize("change, message", [
    ({"seed": 4}, "not the clean synthetic rendering"),
    ({"texels": 16}, "not the clean synthetic rendering"),
    ({"material": "flat"}, "not the clean synthetic rendering"),
    ({"sampling": "ubo2003"}, "light sampling is not 'ubo2003'"),
])
def test_capture_of_another_rendering_is_refused(change, message):
    clean = generate("klobe", texels=8, sampling=SMALL, seed=3)
    args = dict({"material": "klobe", "texels": 8, "sampling": SMALL, "seed": 3}, **change)
    with pytest.raises(ValueError, match=message):
        generate(args.pop("material"), measured=MeasuredSettings(), clean=clean, **args)


def test_capture_of_a_measured_capture_is_refused():
    once = generate("klobe", texels=8, sampling=SMALL, seed=3, measured=MeasuredSettings())
    with pytest.raises(ValueError, match="measured"):
        generate("klobe", texels=8, sampling=SMALL, seed=3, measured=MeasuredSettings(), clean=once)


@pytest.mark.parametrize("shifts", [np.array([0.3, -0.2]), np.array([1.7, -2.25]), "per image"])
def test_registration_plane_by_plane_equals_one_shift_of_the_whole_array(shifts):
    from scipy import ndimage

    from btfbench.data.synthetic.measured import register

    rng = np.random.default_rng(5)
    images = rng.random((6, 12, 10, 3))
    if isinstance(shifts, str):
        shifts = rng.uniform(-0.5, 0.5, (6, 2))
        want = np.stack([ndimage.shift(img, (dy, dx, 0.0), order=1, mode="grid-wrap")
                         for img, (dy, dx) in zip(images, shifts)])
    else:
        want = ndimage.shift(images, (0.0, shifts[0], shifts[1], 0.0), order=1, mode="grid-wrap")
    assert np.array_equal(register(images, shifts), want)
