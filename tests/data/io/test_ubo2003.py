"""UBO2003 / ATRIUM layout: round trips on fixtures written in the real layout, name parsing, bad input."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from btfbench.data.colour import srgb_decode
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, ubo2003
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import detect_layout, open_btf
from btfbench.data.io.images import decode_lut, quantisation_error_bound, quantise_srgb
from btfbench.data.io.ubo2003 import looks_like, parse_name, read_ubo2003, write_ubo2003

# Worst-case 8-bit sRGB quantisation error in linear units, plus float32 rounding of the stored values.
QUANT_8BIT = quantisation_error_bound(8) + 1e-6


def small_btf(rng, view_ids=(0, 3, 10), n_texels=8) -> BTF:
    full = ubo2003()
    ids = list(view_ids)
    views = full if len(ids) == len(full) else Sampling("ubo2003[subset]", full.theta[ids], full.phi[ids])
    data = rng.uniform(0.0, 1.0, (len(views), len(full), n_texels, n_texels, 3)).astype(np.float32)
    return BTF(data=data, view_sampling=views, light_sampling=full, name="fixture")


def test_quantisation_bound_is_the_analytic_half_step():
    # Rounding is in encoded space; the worst case is the upper half of the top code step (the EOTF is
    # convex and steepest at 1): bound = 1 - decode(254.5 / 255).
    assert quantisation_error_bound(8) == pytest.approx(1.0 - float(srgb_decode(254.5 / 255)), rel=1e-9)
    x = np.linspace(0.0, 1.0, 200001)
    err = np.abs(decode_lut(8)[quantise_srgb(x)] - x)
    assert err.max() <= quantisation_error_bound(8) + 1e-7
    assert err.max() > 0.99 * quantisation_error_bound(8)  # and it is attained


def test_names_parse_angles():
    assert parse_name("00042 tl015 pl060 tv030 pv090.jpg") == (15, 60, 30, 90)
    assert looks_like("06560 tl075 pl345 tv075 pv345.JPG")
    assert not looks_like("tl015_pl060_tv030_pv090.png")
    assert not looks_like("00042 tl15 pl060 tv030 pv090.jpg")


def test_png_round_trip_within_8bit_quantisation(tmp_path, rng):
    btf = small_btf(rng)
    write_ubo2003(btf, tmp_path / "u")
    # view 1 of 3 is (15, 120); its first image is number 1 * 81 (the running number is view * L + light)
    assert (tmp_path / "u" / "tv015_pv120" / "00081 tl000 pl000 tv015 pv120.png").is_file()
    assert detect_layout(tmp_path / "u") == "ubo2003"
    back = read_ubo2003(tmp_path / "u")
    assert back.data.dtype == np.float32 and back.data.shape == btf.data.shape
    assert back.view_sampling.name == "ubo2003[subset]" and back.light_sampling.name == "ubo2003"
    np.testing.assert_allclose(back.view_sampling.theta, btf.view_sampling.theta, atol=1e-9)
    np.testing.assert_allclose(back.view_sampling.phi, btf.view_sampling.phi, atol=1e-9)
    assert np.abs(back.data - btf.data).max() <= QUANT_8BIT
    # Exactly the decoded code values: the reader's LUT is the colour-science EOTF of each code.
    np.testing.assert_array_equal(back.data, decode_lut(8)[quantise_srgb(btf.data)])


def test_full_sampling_maps_onto_ubo2003(tmp_path, rng):
    full = ubo2003()
    lights = Sampling("two", full.theta[[0, 40]], full.phi[[0, 40]])
    data = rng.uniform(0, 1, (81, 2, 2, 2, 3)).astype(np.float32)
    write_ubo2003(BTF(data, full, lights), tmp_path / "u")
    back = open_btf(tmp_path / "u")
    assert back.view_sampling.name == "ubo2003" and back.view_sampling.is_ring
    assert back.light_sampling.name == "ubo2003[subset]"
    assert np.abs(back.data - data).max() <= QUANT_8BIT


def test_angles_come_from_names_not_running_numbers(tmp_path, rng):
    btf = small_btf(rng, view_ids=(0, 5))
    write_ubo2003(btf, tmp_path / "u")
    for view in (p for p in (tmp_path / "u").iterdir() if p.is_dir()):    # btfbench's marker file beside them
        files = sorted(view.iterdir())
        for k, f in enumerate(files):  # reverse the running numbers
            f.rename(view / f"tmp{k}")
        for k, f in enumerate(files):
            (view / f"tmp{k}").rename(view / f"{len(files) - k:05d}{f.name[5:]}")
    back = read_ubo2003(tmp_path / "u")
    assert np.abs(back.data - btf.data).max() <= QUANT_8BIT


def test_custom_angles_build_a_custom_sampling(tmp_path, rng):
    views = Sampling("c", [0, 10, 10], [0, 0, 90])
    lights = Sampling("c", [20, 20], [45, 135])
    data = rng.uniform(0, 1, (3, 2, 4, 4, 3)).astype(np.float32)
    write_ubo2003(BTF(data, views, lights), tmp_path / "u")
    back = read_ubo2003(tmp_path / "u")
    assert back.view_sampling.name == "custom" and back.light_sampling.name == "custom"
    np.testing.assert_allclose(back.view_sampling.theta, [0, 10, 10])
    np.testing.assert_allclose(back.view_sampling.phi, [0, 0, 90])
    assert np.abs(back.data - data).max() <= QUANT_8BIT


def test_jpeg_output_reads_back_close(tmp_path):
    full = ubo2003()
    ramp = np.linspace(0.05, 0.9, 16, dtype=np.float32)
    img = np.stack(np.broadcast_arrays(ramp[:, None], ramp[None, :], 0.3 * np.ones((16, 16), np.float32)), -1)
    data = np.broadcast_to(img, (1, 3, 16, 16, 3)).copy()
    btf = BTF(data, Sampling("v", [0], [0]), Sampling("l", full.theta[:3], full.phi[:3]))
    write_ubo2003(btf, tmp_path / "u", fmt="jpg")
    assert all(f.suffix == ".jpg" for f in (tmp_path / "u" / "tv000_pv000").iterdir())
    back = read_ubo2003(tmp_path / "u")
    assert np.abs(back.data - data).mean() < 0.01  # JPEG is lossy: only a mean bound on a smooth ramp


def test_stream_into_native(tmp_path, rng):
    btf = small_btf(rng, view_ids=(0,))
    write_ubo2003(btf, tmp_path / "u")
    back = read_ubo2003(tmp_path / "u", out=tmp_path / "n")
    assert isinstance(back.data, np.memmap) and detect_layout(tmp_path / "n") == "native"
    assert np.abs(np.asarray(back.data) - btf.data).max() <= QUANT_8BIT


def test_strict_requires_all_81_directions(tmp_path, rng):
    write_ubo2003(small_btf(rng, view_ids=(0,)), tmp_path / "u")
    with pytest.raises(BTFFormatError, match="strict"):
        read_ubo2003(tmp_path / "u", strict=True)


@pytest.fixture
def written(tmp_path, rng):
    full = ubo2003()
    btf = BTF(rng.uniform(0, 1, (2, 3, 4, 4, 3)).astype(np.float32), Sampling("v", full.theta[:2], full.phi[:2]),
              Sampling("l", full.theta[:3], full.phi[:3]))
    return write_ubo2003(btf, tmp_path / "u")


def test_missing_image_in_one_view_names_the_view(written):
    victim = sorted((written / "tv015_pv000").iterdir())[1]
    victim.unlink()
    with pytest.raises(BTFFormatError, match="tv015_pv000.*missing"):
        read_ubo2003(written)


def test_inconsistent_image_size_names_the_file(written):
    from PIL import Image

    victim = sorted((written / "tv015_pv000").iterdir())[2]
    Image.new("RGB", (5, 4)).save(victim)
    with pytest.raises(BTFFormatError, match="differs") as err:
        read_ubo2003(written)
    assert err.value.path == str(victim)


def test_file_browser_junk_is_ignored(written):
    (written / "tv000_pv000" / "Thumbs.db").write_bytes(b"\0" * 16)
    (written / "tv000_pv000" / ".DS_Store").write_bytes(b"\0" * 16)
    assert read_ubo2003(written).data.shape == (2, 3, 4, 4, 3)


def test_unparsable_name_is_an_error(written):
    (written / "tv000_pv000" / "notes.txt").write_text("x")
    with pytest.raises(BTFFormatError, match="notes.txt.*not a ubo2003 image name"):
        read_ubo2003(written)


def test_duplicate_light_is_an_error(written):
    src = sorted((written / "tv000_pv000").iterdir())[0]
    shutil.copy(src, src.with_name("09999" + src.name[5:]))
    with pytest.raises(BTFFormatError, match="duplicate light"):
        read_ubo2003(written)


def test_name_disagreeing_with_folder_is_an_error(written):
    src = sorted((written / "tv000_pv000").iterdir())[0]
    src.rename(src.with_name(src.name.replace("tv000 pv000", "tv015 pv000")))
    with pytest.raises(BTFFormatError, match="disagree with its folder"):
        read_ubo2003(written)


def test_corrupt_image_names_the_file(written):
    victim = sorted((written / "tv000_pv000").iterdir())[0]
    victim.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    with pytest.raises(BTFFormatError, match="unreadable") as err:
        read_ubo2003(written)
    assert err.value.path == str(victim)


def test_truncated_jpeg_names_the_file(tmp_path, rng):
    full = ubo2003()
    btf = BTF(rng.uniform(0, 1, (1, 1, 32, 32, 3)).astype(np.float32), Sampling("v", [0], [0]),
              Sampling("l", full.theta[:1], full.phi[:1]))
    write_ubo2003(btf, tmp_path / "u", fmt="jpg")
    victim = next((tmp_path / "u" / "tv000_pv000").iterdir())
    victim.write_bytes(victim.read_bytes()[:200])
    with pytest.raises(BTFFormatError) as err:
        read_ubo2003(tmp_path / "u")
    assert err.value.path == str(victim)


def test_writer_leaves_nothing_behind_on_failure(tmp_path, rng):
    btf = small_btf(rng, view_ids=(0,), n_texels=2)
    btf.data[0, 5, 1, 1, 0] = np.nan
    with pytest.raises(BTFFormatError, match="non-finite"):
        write_ubo2003(btf, tmp_path / "u")
    odd = BTF(np.zeros((1, 1, 2, 2, 3), np.float32), Sampling("v", [23.5], [0]), Sampling("l", [0], [0]))
    with pytest.raises(BTFFormatError, match="integer degrees"):
        write_ubo2003(odd, tmp_path / "u")
    assert os.listdir(tmp_path) == []


def test_writer_refuses_to_overwrite_unless_asked(written, rng):
    btf = open_btf(written)
    with pytest.raises(FileExistsError):
        write_ubo2003(btf, written)
    write_ubo2003(btf, written, overwrite=True)
    assert sorted(p.name for p in written.parent.iterdir()) == ["u"]


def test_failed_streamed_read_leaves_no_native_folder(written, tmp_path):
    victim = sorted((written / "tv015_pv000").iterdir())[-1]
    victim.write_bytes(b"broken")
    with pytest.raises(BTFFormatError, match="unreadable"):
        read_ubo2003(written, out=tmp_path / "n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u"]
