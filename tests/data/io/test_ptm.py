"""HP PTM files: LRGB / RGB / JPEG_LRGB write-read round trips, the Fit mapping, bad files, real tablet1.ptm."""

from __future__ import annotations

import os

import numpy as np
import pytest

from btfbench.data.colour import LUMINANCE_WEIGHTS, luminance, srgb_decode
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import detect_layout
from btfbench.data.io.ptm import (load_ptm, read_ptm, write_ptm_jpeg_lrgb, write_ptm_jpeg_rgb, write_ptm_lrgb,
                        write_ptm_rgb)

SCALE = np.array([2.0, 2.0, 2.0, 1.5, 1.5, 1.0])
BIAS = np.array([160, 160, 160, 127, 127, 0])
H, W = 6, 5


def random_bytes(rng, shape):
    return rng.integers(0, 256, shape).astype(np.uint8)


def test_lrgb_round_trip_is_exact_and_rows_are_stored_bottom_up(tmp_path, rng):
    q = random_bytes(rng, (H, W, 6))
    rgb = random_bytes(rng, (H, W, 3))
    coeffs = (q.astype(float) - BIAS) * SCALE
    path = write_ptm_lrgb(tmp_path / "a.ptm", coeffs, rgb, SCALE, BIAS)
    assert detect_layout(path) == "ptm"
    ptm = read_ptm(path)
    assert ptm.format == "PTM_FORMAT_LRGB" and (ptm.width, ptm.height) == (W, H)
    np.testing.assert_array_equal(ptm.coeff_bytes[0], q)
    np.testing.assert_array_equal(ptm.rgb, rgb)
    np.testing.assert_allclose(ptm.coefficients()[0], coeffs, atol=1e-12)
    blob = path.read_bytes()
    payload = blob[len(blob) - H * W * 9:]
    assert payload[:W * 6] == q[-1].tobytes()  # first stored row = bottom row of the picture


def test_rgb_round_trip_is_exact(tmp_path, rng):
    q = random_bytes(rng, (3, H, W, 6))
    coeffs = (q.astype(float) - BIAS) * SCALE
    ptm = read_ptm(write_ptm_rgb(tmp_path / "c.ptm", coeffs, SCALE, BIAS))
    assert ptm.format == "PTM_FORMAT_RGB" and ptm.rgb is None
    np.testing.assert_array_equal(ptm.coeff_bytes, q)


def smooth_planes(h, w):
    """Smooth coefficient/colour planes (JPEG-friendly) with the anticorrelations prediction exploits."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    albedo = 120 + 80 * np.sin(3 * xx) * np.cos(2 * yy)
    q = np.stack([160 - albedo / 3, 160 - albedo / 3.2, 160 + 10 * xx, 127 + 30 * yy, 127 - 30 * xx, albedo], -1)
    rgb = np.stack([albedo, 0.8 * albedo + 20, 0.6 * albedo + 30], -1)
    return np.rint(q).astype(np.uint8), np.rint(rgb).astype(np.uint8)


def test_jpeg_lrgb_with_prediction_and_plane_inversion(tmp_path):
    q, rgb = smooth_planes(32, 40)
    coeffs = (q.astype(float) - BIAS) * SCALE
    # tablet1.ptm's scheme: a5 from inverted a0, a1 from inverted a5, R and B from G
    predict = {5: (0, True), 1: (5, True), 6: (7, False), 8: (7, False)}
    path = write_ptm_jpeg_lrgb(tmp_path / "j.ptm", coeffs, rgb, SCALE, BIAS, quality=95, predict=predict)
    ptm = read_ptm(path)
    assert ptm.format == "PTM_FORMAT_JPEG_LRGB" and ptm.header["reference"] == [-1, 5, -1, -1, -1, 0, 7, -1, 7]
    assert ptm.header["transform"] == [0, 1, 0, 0, 0, 1, 0, 0, 0]
    err_coeff = np.abs(ptm.coeff_bytes[0].astype(int) - q).max()
    err_rgb = np.abs(ptm.rgb.astype(int) - rgb).max()
    assert err_coeff <= 4 and err_rgb <= 4  # JPEG q95 on smooth planes; a wrong prediction rule is off by ~100


def test_jpeg_rgb_round_trip_with_prediction_across_channels(tmp_path):
    q, _ = smooth_planes(24, 16)
    q3 = np.stack([q, np.clip(q.astype(int) + 7, 0, 255), np.clip(q.astype(int) - 5, 0, 255)]).astype(np.uint8)
    coeffs = (q3.astype(float) - BIAS) * SCALE
    predict = {6 + i: (i, False) for i in range(6)} | {12 + i: (6 + i, False) for i in range(6)}  # G from R, B from G
    ptm = read_ptm(write_ptm_jpeg_rgb(tmp_path / "j.ptm", coeffs, SCALE, BIAS, quality=95, predict=predict))
    assert ptm.format == "PTM_FORMAT_JPEG_RGB" and ptm.rgb is None and ptm.coeff_bytes.shape == (3, 24, 16, 6)
    assert np.abs(ptm.coeff_bytes.astype(int) - q3).max() <= 4


def test_load_ptm_lrgb_maps_onto_luminance_times_colour(tmp_path, rng):
    # L(u, v) = 1 + 0.4 u - 0.2 v (display units) so L(0, 0) = 1 reproduces the RGB plane exactly.
    q = np.zeros((H, W, 6))
    q[..., :3] = BIAS[:3]
    q[..., 3] = BIAS[3] + 0.4 * 255 / SCALE[3]
    q[..., 4] = BIAS[4] - 0.2 * 255 / SCALE[4]
    q[..., 5] = 255
    rgb = random_bytes(rng, (H, W, 3))
    rgb[0, 0] = 0  # a black texel gets a white (Y = 1) colour and zero coefficients
    coeffs_file = (np.rint(q) - BIAS) * SCALE
    fit = load_ptm(write_ptm_lrgb(tmp_path / "a.ptm", coeffs_file, rgb, SCALE, BIAS))
    assert fit.model_id == "ptm" and fit.record["ptm_format"] == "PTM_FORMAT_LRGB"
    assert fit.params["coeffs"].shape == (1, H, W, 6) and fit.colour.shape == (1, H, W, 3)
    assert len(fit.view_sampling) == 1 and fit.view_sampling.theta[0] == 0 and len(fit.light_sampling) == 0
    np.testing.assert_allclose(luminance(fit.colour[0]), 1.0, atol=1e-5)
    rho = srgb_decode(rgb / 255.0)
    y_ref = luminance(rho)
    c = fit.params["coeffs"][0]
    np.testing.assert_allclose(c[..., 5], y_ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(c[..., 3] / np.maximum(y_ref, 1e-12), np.where(y_ref > 0, 0.4, 0),
                               atol=2 * SCALE[3] / 255)
    np.testing.assert_allclose(c[..., 5:6] * fit.colour[0], rho, rtol=1e-5, atol=1e-6)
    assert fit.height == H and fit.width == W


def test_load_ptm_rgb_is_exact_at_normal_incidence(tmp_path, rng):
    q = random_bytes(rng, (3, H, W, 6))
    q[..., 5] = np.maximum(q[..., 5], 10)
    coeffs = (q.astype(float) - BIAS) * SCALE
    fit = load_ptm(write_ptm_rgb(tmp_path / "c.ptm", coeffs, SCALE, BIAS))
    expected = srgb_decode(np.moveaxis(coeffs[..., 5], 0, -1) / 255.0)  # linear RGB at (u, v) = (0, 0)
    got = fit.params["coeffs"][0, ..., 5:6] * fit.colour[0]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mutate, problem", [
    (lambda b: b.replace(b"PTM_1.2", b"PTM_1.1", 1), "not a PTM 1.2"),
    (lambda b: b.replace(b"PTM_FORMAT_LRGB", b"PTM_FORMAT_LUM", 1), "unsupported PTM format"),
    (lambda b: b[:-7], "truncated"),
    (lambda b: b + b"extra bytes", "unexpected bytes"),
    (lambda b: b.replace(b"2.000000", b"two", 1), "not a number"),
    (lambda b: b[:28], "truncated header: scale"),
])
def test_bad_files_raise_one_clear_error(tmp_path, rng, mutate, problem):
    good = write_ptm_lrgb(tmp_path / "a.ptm", np.zeros((H, W, 6)), random_bytes(rng, (H, W, 3)), SCALE, BIAS)
    bad = tmp_path / "bad.ptm"
    bad.write_bytes(mutate(good.read_bytes()))
    with pytest.raises(BTFFormatError, match=problem) as err:
        read_ptm(bad)
    assert err.value.path == str(bad)


def test_writers_are_atomic_and_refuse_to_overwrite(tmp_path, rng):
    rgb = random_bytes(rng, (H, W, 3))
    path = write_ptm_lrgb(tmp_path / "a.ptm", np.zeros((H, W, 6)), rgb, SCALE, BIAS)
    with pytest.raises(FileExistsError):
        write_ptm_lrgb(path, np.zeros((H, W, 6)), rgb, SCALE, BIAS)
    with pytest.raises(ValueError, match="finite"):
        write_ptm_lrgb(tmp_path / "b.ptm", np.full((H, W, 6), np.nan), rgb, SCALE, BIAS)
    with pytest.raises(ValueError):
        write_ptm_lrgb(tmp_path / "b.ptm", np.zeros((H, W, 5)), rgb, SCALE, BIAS)
    assert os.listdir(tmp_path) == ["a.ptm"]


# --- the real file ----------------------------------------------------------------------------------------

@pytest.fixture
def tablet(shared_data):
    path = shared_data / "ptm-tablet1" / "tablet1.ptm"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    return path


def test_real_tablet_decodes(tablet):
    ptm = read_ptm(tablet)
    assert ptm.format == "PTM_FORMAT_JPEG_LRGB" and (ptm.width, ptm.height) == (512, 512)
    assert ptm.header["transform"] == [0, 1, 0, 0, 0, 1, 0, 0, 0]
    a = ptm.coefficients()[0]
    assert np.all(np.isfinite(a))
    # Orientation (row 0 = top, v = up): the top rim faces up (a4 > 0), the bottom rim down, likewise u.
    top, bottom = a[40:100, 150:350, 4].mean(), a[420:470, 150:350, 4].mean()
    left, right = a[150:350, 20:70, 3].mean(), a[150:350, 450:490, 3].mean()
    assert top > 0 > bottom and right > 0 > left
    for u, v in [(0.0, 0.0), (0.6, 0.0), (0.0, -0.6), (-0.4, 0.4)]:
        img = ptm.render_display(u, v)
        assert img.shape == (512, 512, 3) and 0.0 <= img.min() and img.max() <= 1.0
        assert img.std() > 0.1 and 0.15 < img.mean() < 0.7  # a lit tablet on a dark background, not constant


def test_real_tablet_as_fit(tablet):
    fit = load_ptm(tablet)
    c = fit.params["coeffs"]
    assert c.shape == (1, 512, 512, 6) and np.all(np.isfinite(c)) and np.all(np.isfinite(fit.colour))
    assert fit.record["ptm_format"] == "PTM_FORMAT_JPEG_LRGB"
    basis = np.array([0.09, 0.04, 0.06, 0.3, 0.2, 1.0])  # (u, v) = (0.3, 0.2)
    y = c[0] @ basis
    assert 0.0 <= np.percentile(y, 1) and np.percentile(y, 99) < 1.0 and y.std() > 0.05


def test_refit_mapping_matches_reference_where_the_display_is_linear_and_beats_it_elsewhere(tmp_path, rng):
    from btfbench.data.directions import ubo2003
    from btfbench.data.io.ptm import _display_linear

    rgb = random_bytes(rng, (H, W, 3))
    flat = np.zeros((H, W, 6))
    flat[..., 5] = 255.0  # L = 1 for every light: the display is the RGB plane itself
    scale1, bias0 = np.ones(6), np.zeros(6)
    path = write_ptm_lrgb(tmp_path / "flat.ptm", flat, rgb, scale1, bias0)
    ref, refit = load_ptm(path), load_ptm(path, mapping="refit")
    np.testing.assert_allclose(refit.params["coeffs"], ref.params["coeffs"], atol=2e-5)
    np.testing.assert_allclose(refit.colour, ref.colour, atol=1e-3)

    q, rgb = smooth_planes(8, 8)  # L varies with the light: the sRGB transfer matters
    path = write_ptm_lrgb(tmp_path / "s.ptm", (q.astype(float) - BIAS) * SCALE, rgb, SCALE, BIAS)
    lights = ubo2003().vectors
    truth = _display_linear(read_ptm(path), lights, slice(0, 8)) @ LUMINANCE_WEIGHTS
    u, v = lights[:, 0], lights[:, 1]
    basis = np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], -1)

    def rms(fit):
        return float(np.sqrt(np.mean((fit.params["coeffs"][0] @ basis.T - truth) ** 2)))

    refit = load_ptm(path, mapping="refit")
    assert refit.record["refit_rms_luminance"] == pytest.approx(rms(refit), rel=1e-3, abs=1e-6)
    assert rms(refit) < 0.8 * rms(load_ptm(path))
    with pytest.raises(ValueError, match="mapping"):
        load_ptm(path, mapping="gamma")
