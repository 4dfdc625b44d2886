import colour
import numpy as np

import pytest

from btfbench.data.colour import (DELTA_E_BLOCK, delta_e2000, delta_e2000_lab, delta_e2000_reference, delta_e2000_sum,
                                  luminance, srgb_decode, srgb_encode)


def test_luminance_matches_colour_science(rng):
    rgb = rng.uniform(0, 1, (100, 3))
    y = colour.RGB_to_XYZ(rgb, colour.RGB_COLOURSPACES["sRGB"], apply_cctf_decoding=False)[:, 1]
    np.testing.assert_allclose(luminance(rgb), y, rtol=1e-6)


def test_srgb_transfer_is_exact_not_gamma():
    np.testing.assert_allclose(srgb_decode(0.04), 0.04 / 12.92, rtol=1e-9)
    np.testing.assert_allclose(srgb_decode(0.5), ((0.5 + 0.055) / 1.055) ** 2.4, rtol=1e-9)
    x = np.linspace(0, 1, 257)
    np.testing.assert_allclose(srgb_encode(srgb_decode(x)), x, atol=1e-9)


def test_delta_e_zero_and_positive():
    a = np.array([[0.2, 0.3, 0.4]])
    assert delta_e2000(a, a)[0] == 0
    assert delta_e2000(a, a * 1.1)[0] > 0.1


def test_delta_e_matches_colour_science_on_rgb(rng):
    # Random colours, greys (a* = b* = 0 up to rounding), black, negative and > 1 values, across two blocks.
    n = DELTA_E_BLOCK + 1000
    a = rng.uniform(-0.05, 1.5, (n, 3))
    b = a * rng.uniform(0.6, 1.4, (n, 3)) + rng.normal(0, 0.02, (n, 3))
    grey = rng.uniform(0, 1, 200)
    a[:200] = grey[:, None]
    b[:200] = (grey * 1.05)[:, None]
    a[200:210] = 0.0
    ours = delta_e2000(a, b)
    assert ours.shape == (n,) and ours.dtype == np.float32
    np.testing.assert_allclose(ours, delta_e2000_reference(a, b), rtol=0, atol=1e-3)
    # Any leading shape; the asynchronous sum equals the sum of the values.
    assert delta_e2000(a[:12].reshape(3, 4, 3), b[:12].reshape(3, 4, 3)).shape == (3, 4)
    assert float(delta_e2000_sum(a, b)) == pytest.approx(float(np.sum(ours, dtype=np.float64)), rel=1e-5)


# Sharma, Wu & Dalal (2005), "The CIEDE2000 color-difference formula", Table 1: pairs 1, 7, 10, 11, 12, 17,
# 26, 31 (published to 4 decimals).  They cover a zero chroma, the hue wrap-around and large differences.
SHARMA_PAIRS = [
    ((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
    ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
    ((50.0, 2.5, 0.0), (50.0, 0.0, -2.5), 4.3065),
    ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
    ((50.0, 2.5, 0.0), (61.0, -5.0, 29.0), 22.8977),
    ((50.0, -0.001, 2.49), (50.0, 0.0009, -2.49), 4.8045),
    ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
    ((22.7233, 20.0904, -46.694), (23.0331, 14.973, -42.5619), 2.0373),
]


def test_delta_e_kernel_reproduces_sharma_pairs():
    lab_a = np.array([p[0] for p in SHARMA_PAIRS])
    lab_b = np.array([p[1] for p in SHARMA_PAIRS])
    expected = np.array([p[2] for p in SHARMA_PAIRS])
    np.testing.assert_allclose(delta_e2000_lab(lab_a, lab_b), expected, rtol=0, atol=1e-4)
    np.testing.assert_allclose(delta_e2000_lab(lab_b, lab_a), expected, rtol=0, atol=1e-4)  # symmetric


def test_delta_e_kernel_matches_colour_science_around_the_hue_wrap(rng):
    # Hues near 0/360 degrees and pairs on opposite sides of it, where the mean hue changes branch.
    n = 4000
    hue = np.deg2rad(rng.normal(0.0, 4.0, (2, n)))
    chroma = rng.uniform(0.0, 60.0, (2, n))
    lab = np.stack([rng.uniform(5, 95, (2, n)), chroma * np.cos(hue), chroma * np.sin(hue)], axis=-1)
    ours = delta_e2000_lab(lab[0], lab[1])
    theirs = colour.delta_E(lab[0], lab[1], method="CIE 2000")
    # float32 can put a pair on the other side of a branch, where CIEDE2000 itself is discontinuous (Sharma et al.
    # sec. 3: up to ~0.3 at the mean-hue branch); all but those few agree to 1e-3.
    close = np.abs(ours - theirs) <= 1e-3
    assert close.mean() > 0.999, np.abs(ours - theirs).max()
    assert np.abs(ours - theirs).max() < 0.5
