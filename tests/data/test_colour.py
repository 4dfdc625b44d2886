import colour
import numpy as np

from btfbench.data.colour import delta_e2000, luminance, srgb_decode, srgb_encode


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
