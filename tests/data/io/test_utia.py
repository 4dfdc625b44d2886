"""UTIA layout: 8/16-bit sRGB PNG round trips, the 16-bit PNG decoder on every filter type, EXR handling."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, ubo2003
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import detect_layout, open_btf
from btfbench.data.io.images import decode_lut, exr_available, quantisation_error_bound, read_linear_rgb
from btfbench.data.io.utia import looks_like, parse_name, read_utia, write_utia

QUANT_8BIT = quantisation_error_bound(8) + 1e-6  # plus float32 rounding of the stored values
QUANT_16BIT = quantisation_error_bound(16) + 1e-6


def small_btf(rng) -> BTF:
    full = ubo2003()
    views = Sampling("ubo2003[subset]", full.theta[[0, 7]], full.phi[[0, 7]])
    data = rng.uniform(0.0, 1.0, (2, 81, 8, 8, 3)).astype(np.float32)
    return BTF(data=data, view_sampling=views, light_sampling=full)


def test_names():
    assert parse_name("tl015_pl060_tv030_pv090.png") == (15, 60, 30, 90)
    assert looks_like("tl000_pl000_tv000_pv000.exr")
    assert not looks_like("00000 tl000 pl000 tv000 pv000.png")


@pytest.mark.parametrize("bits, bound", [(8, QUANT_8BIT), (16, QUANT_16BIT)])
def test_png_round_trip(tmp_path, rng, bits, bound):
    btf = small_btf(rng)
    write_utia(btf, tmp_path / "t", bits=bits)
    assert (tmp_path / "t" / "tv030_pv000" / "tl075_pl345_tv030_pv000.png").is_file()
    assert detect_layout(tmp_path / "t") == "utia"
    back = read_utia(tmp_path / "t")
    assert back.light_sampling.name == "ubo2003" and back.data.shape == btf.data.shape
    assert np.abs(back.data - btf.data).max() <= bound
    assert open_btf(tmp_path / "t").data.shape == btf.data.shape


def _png16_filtered(codes: np.ndarray) -> bytes:
    """A 16-bit RGB PNG whose rows cycle through the five filter types (PNG spec section 9), written by hand."""
    h, w, _ = codes.shape
    raw = codes.astype(">u2").reshape(h, -1).view(np.uint8).astype(np.int32)
    bpp = 6
    out = bytearray()
    prior = np.zeros(w * bpp, np.int32)
    for y in range(h):
        line, kind = raw[y], y % 5
        left = np.concatenate([np.zeros(bpp, np.int32), line[:-bpp]])
        upper_left = np.concatenate([np.zeros(bpp, np.int32), prior[:-bpp]])
        if kind == 0:
            filt = line
        elif kind == 1:
            filt = line - left
        elif kind == 2:
            filt = line - prior
        elif kind == 3:
            filt = line - (left + prior) // 2
        else:
            p = left + prior - upper_left
            pa, pb, pc = abs(p - left), abs(p - prior), abs(p - upper_left)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prior, upper_left))
            filt = line - pred
        out += bytes([kind]) + bytes((filt & 255).astype(np.uint8))
        prior = line

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(bytes(out))) + chunk(b"IEND", b""))


def test_16bit_decoder_handles_every_filter(tmp_path, rng):
    codes = rng.integers(0, 65536, (10, 7, 3)).astype(np.uint16)
    f = tmp_path / "f.png"
    f.write_bytes(_png16_filtered(codes))
    np.testing.assert_array_equal(read_linear_rgb(f), decode_lut(16)[codes])


def test_16bit_grey_png_is_replicated_to_rgb(tmp_path, rng):
    from PIL import Image

    grey = rng.integers(0, 65536, (5, 6)).astype(np.uint16)
    f = tmp_path / "g.png"
    Image.fromarray(grey).save(f)
    img = read_linear_rgb(f)
    assert img.shape == (5, 6, 3)
    np.testing.assert_array_equal(img[..., 1], decode_lut(16)[grey])


def test_truncated_16bit_png_is_an_error(tmp_path, rng):
    f = tmp_path / "f.png"
    f.write_bytes(_png16_filtered(rng.integers(0, 65536, (10, 7, 3)).astype(np.uint16))[:60])
    with pytest.raises(BTFFormatError) as err:
        read_linear_rgb(f)
    assert err.value.path == str(f)


@pytest.mark.skipif(exr_available(), reason="OpenEXR is installed: the missing-reader error cannot occur")
def test_exr_without_reader_raises_a_clear_error(tmp_path):
    view = tmp_path / "t" / "tv000_pv000"
    view.mkdir(parents=True)
    (view / "tl000_pl000_tv000_pv000.exr").write_bytes(b"v/1\x01fake")
    assert detect_layout(tmp_path / "t") == "utia"
    with pytest.raises(BTFFormatError, match="OpenEXR") as err:
        read_utia(tmp_path / "t")
    assert err.value.path.endswith("tl000_pl000_tv000_pv000.exr")


@pytest.mark.skipif(not exr_available(), reason="needs the optional OpenEXR package")
def test_exr_round_trip_is_exact(tmp_path, rng):
    btf = small_btf(rng)
    btf.data[:] *= 4.0  # linear EXR keeps values above 1
    write_utia(btf, tmp_path / "t", fmt="exr")
    np.testing.assert_array_equal(read_utia(tmp_path / "t").data, btf.data)


def test_mixed_view_sets_are_an_error(tmp_path, rng):
    write_utia(small_btf(rng), tmp_path / "t")
    next((tmp_path / "t" / "tv030_pv000").iterdir()).unlink()
    with pytest.raises(BTFFormatError, match="lights differ"):
        read_utia(tmp_path / "t")


@pytest.mark.skipif(not exr_available(), reason="needs the optional OpenEXR package")
@pytest.mark.parametrize("bad, problem", [(np.nan, "NaN"), (-0.5, "negative")])
def test_exr_with_nan_or_negative_values_is_an_error(tmp_path, bad, problem):
    from btfbench.data.io.images import write_exr

    img = np.full((4, 4, 3), 0.5, np.float32)
    img[2, 1, 0] = bad
    f = tmp_path / "tl000_pl000_tv000_pv000.exr"
    write_exr(f, img)
    with pytest.raises(BTFFormatError, match=problem) as err:
        read_linear_rgb(f)
    assert err.value.path == str(f)
