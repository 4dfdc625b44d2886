"""RTI captures (images + dirs.lp): round trip, each .lp quirk on its own, and the real shared captures."""

from __future__ import annotations

import os

import numpy as np
import pytest
from PIL import Image

from btfbench.data.colour import luminance
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, from_vectors
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import detect_layout, open_btf
from btfbench.data.io.images import decode_lut, quantisation_error_bound
from btfbench.data.io.rti import RTIWarning, read_lp, read_rti, write_rti

QUANT_8BIT = quantisation_error_bound(8) + 1e-6  # plus float32 rounding of the stored values

LIGHTS = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8], [-0.48, 0.36, 0.8]])


def capture(folder, lp_text: str, images: dict[str, np.ndarray]):
    """Write tiny 8-bit PNG images (code values) and a dirs.lp with exactly ``lp_text``."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, codes in images.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(codes.astype(np.uint8), mode="RGB").save(folder / name)
    (folder / "dirs.lp").write_text(lp_text, newline="")
    return folder


def codes(rng, n, shape=(4, 6)):
    return {f"img{i}.png": rng.integers(0, 256, shape + (3,)) for i in range(n)}


def lp(names, vectors, count=None):
    lines = [str(len(names) if count is None else count)]
    lines += [f"{n} {v[0]} {v[1]} {v[2]}" for n, v in zip(names, vectors)]
    return "\n".join(lines) + "\n"


def test_round_trip_through_write_rti(tmp_path, rng):
    data = rng.uniform(0, 1, (1, 4, 5, 7, 3)).astype(np.float32)
    btf = BTF(data, Sampling("v", [0], [0]), from_vectors(LIGHTS))
    write_rti(btf, tmp_path / "c", fmt="png")
    assert detect_layout(tmp_path / "c") == "rti"
    back = open_btf(tmp_path / "c")
    assert back.data.shape == (1, 4, 5, 7, 3) and back.view_sampling.theta.tolist() == [0.0]
    np.testing.assert_allclose(back.lights, LIGHTS, atol=1e-8)
    assert np.abs(back.data - data).max() <= QUANT_8BIT


def test_values_are_exact_srgb_decode_in_lp_order(tmp_path, rng):
    imgs = codes(rng, 4)
    capture(tmp_path / "c", lp(list(imgs)[::-1], LIGHTS), imgs)
    back = read_rti(tmp_path / "c")
    for li, name in enumerate(list(imgs)[::-1]):
        np.testing.assert_array_equal(back.data[0, li], decode_lut(8)[imgs[name]])
    assert back.meta["images"] == list(imgs)[::-1]


def test_non_unit_vectors_are_normalised(tmp_path, rng):
    imgs = codes(rng, 4)
    capture(tmp_path / "c", lp(list(imgs), LIGHTS * [[0.95], [0.97], [1.0], [0.96]]), imgs)
    back = read_rti(tmp_path / "c")
    np.testing.assert_allclose(np.linalg.norm(back.lights, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(back.lights, LIGHTS, atol=1e-12)
    assert back.meta["lp_norm_range"] == pytest.approx([0.95, 1.0])


def test_light_at_or_below_horizon_is_dropped_with_a_warning(tmp_path, rng):
    imgs = codes(rng, 4)
    vecs = LIGHTS.copy()
    vecs[2] = [0.999, 0.0, -0.001]
    capture(tmp_path / "c", lp(list(imgs), vecs), imgs)
    with pytest.warns(RTIWarning, match=r"lz <= 0.*img2\.png"):
        back = read_rti(tmp_path / "c")
    assert back.n_lights == 3 and back.meta["dropped_lights"] == ["img2.png"]
    np.testing.assert_array_equal(back.data[0, 2], decode_lut(8)[imgs["img3.png"]])


def test_extra_line_beyond_header_is_ignored_with_a_warning(tmp_path, rng):
    imgs = codes(rng, 3)
    text = lp(list(imgs) + ["img3.png"], LIGHTS, count=3)  # like RealRTI item12: 4th line names a missing image
    capture(tmp_path / "c", text, imgs)
    with pytest.warns(RTIWarning, match=r"announces 3.*missing images: \['img3.png'\]"):
        back = read_rti(tmp_path / "c")
    assert back.n_lights == 3 and back.meta["ignored_lines"] == ["img3.png"]


def test_fewer_lines_than_header_is_an_error(tmp_path, rng):
    imgs = codes(rng, 3)
    capture(tmp_path / "c", lp(list(imgs), LIGHTS, count=5), imgs)
    with pytest.raises(BTFFormatError, match="announces 5 images but only 3"):
        read_rti(tmp_path / "c")


def test_missing_listed_image_is_an_error_naming_it(tmp_path, rng):
    imgs = codes(rng, 3)
    capture(tmp_path / "c", lp(list(imgs) + ["gone.jpg"], LIGHTS), imgs)
    with pytest.raises(BTFFormatError, match="missing") as err:
        read_rti(tmp_path / "c")
    assert err.value.path == str(tmp_path / "c" / "gone.jpg")


def test_blank_lines_trailing_spaces_crlf_and_no_final_newline(tmp_path, rng):
    imgs = codes(rng, 4)
    body = lp(list(imgs), LIGHTS).strip().split("\n")
    text = "4  \r\n" + "\r\n".join(line + "   " for line in body[1:3]) + "\r\n\r\n\t" + "\n".join(body[3:])
    capture(tmp_path / "c", text, imgs)
    assert read_rti(tmp_path / "c").n_lights == 4


def test_subfolder_and_backslash_paths(tmp_path, rng):
    # rti-loewenkopf64 lists "jpg/..." paths; Windows-made lists use back-slashes or the capture PC's
    # absolute path, which falls back to the base name beside the .lp file.
    imgs = dict(zip(["jpg/img0.png", "jpg/img1.png", "img2.png", "jpg/img3.png"], codes(rng, 4).values()))
    names = ["jpg/img0.png", "jpg\\img1.png", "C:\\capture\\img2.png", "jpg/img3.png"]
    capture(tmp_path / "c", lp(names, LIGHTS), imgs)
    back = read_rti(tmp_path / "c")
    assert back.n_lights == 4
    np.testing.assert_array_equal(back.data[0, 1], decode_lut(8)[imgs["jpg/img1.png"]])
    np.testing.assert_array_equal(back.data[0, 2], decode_lut(8)[imgs["img2.png"]])


def test_lp_file_path_is_accepted(tmp_path, rng):
    imgs = codes(rng, 4)
    capture(tmp_path / "c", lp(list(imgs), LIGHTS), imgs)
    os.rename(tmp_path / "c" / "dirs.lp", tmp_path / "c" / "capture.lp")
    assert detect_layout(tmp_path / "c" / "capture.lp") == "rti"
    assert open_btf(tmp_path / "c" / "capture.lp").n_lights == 4
    assert read_rti(tmp_path / "c").name == "capture"


def test_crop_then_box_downsample_in_linear_space(tmp_path, rng):
    imgs = codes(rng, 4, shape=(9, 12))
    capture(tmp_path / "c", lp(list(imgs), LIGHTS), imgs)
    full = read_rti(tmp_path / "c")
    half = read_rti(tmp_path / "c", downsample=2)
    assert half.data.shape == (1, 4, 4, 6, 3)  # the odd 9th row is cut
    np.testing.assert_allclose(half.data[0, 1, 0, 0], full.data[0, 1, :2, :2].mean(axis=(0, 1)), atol=1e-6)
    cropped = read_rti(tmp_path / "c", crop=(1, 2, 6, 8), max_size=4)
    assert cropped.data.shape == (1, 4, 3, 4, 3)
    np.testing.assert_allclose(cropped.data[0, 0, 0, 0], full.data[0, 0, 1:3, 2:4].mean(axis=(0, 1)), atol=1e-6)
    with pytest.raises(BTFFormatError, match="crop"):
        read_rti(tmp_path / "c", crop=(5, 0, 6, 4))


def test_stream_into_native(tmp_path, rng):
    imgs = codes(rng, 4)
    capture(tmp_path / "c", lp(list(imgs), LIGHTS), imgs)
    back = read_rti(tmp_path / "c", out=tmp_path / "n")
    assert isinstance(back.data, np.memmap) and detect_layout(tmp_path / "n") == "native"
    np.testing.assert_array_equal(np.asarray(back.data), read_rti(tmp_path / "c").data)


@pytest.mark.parametrize("text, problem", [
    ("four\nimg0.png 0 0 1\n", "image count"),
    ("1\nimg0.png 0 0\n", "line 2"),
    ("1\nimg0.png 0 zero 1\n", "line 2"),
    ("1\nimg0.png 0 0 0\n", "zero-length"),
    ("2\nimg0.png 0 0 1\nimg0.png 0 0.6 0.8\n", "listed twice"),
])
def test_malformed_lp_is_an_error(tmp_path, rng, text, problem):
    capture(tmp_path / "c", text, codes(rng, 1))
    with pytest.raises(BTFFormatError, match=problem) as err:
        read_lp(tmp_path / "c")
    assert err.value.path == str(tmp_path / "c" / "dirs.lp")


def test_inconsistent_sizes_and_corrupt_images_name_the_file(tmp_path, rng):
    imgs = codes(rng, 3)
    imgs["img2.png"] = rng.integers(0, 256, (5, 6, 3))
    capture(tmp_path / "c", lp(list(imgs), LIGHTS), imgs)
    with pytest.raises(BTFFormatError, match="differs") as err:
        read_rti(tmp_path / "c")
    assert err.value.path == str(tmp_path / "c" / "img2.png")
    (tmp_path / "c" / "img1.png").write_bytes(b"not an image")
    with pytest.raises(BTFFormatError, match="unreadable") as err:
        read_rti(tmp_path / "c")
    assert err.value.path == str(tmp_path / "c" / "img1.png")


def test_folder_without_lp_is_not_rti(tmp_path):
    (tmp_path / "c").mkdir()
    with pytest.raises(BTFFormatError, match="dirs.lp"):
        read_rti(tmp_path / "c")


# --- the real captures in ../shared/data (SOURCE.txt documents their counts and quirks) ------------------

REAL = [
    # folder, lights after quirks, (height, width), warning expected
    ("rti-realrti/item2", 47, (466, 481), None),
    ("rti-realrti/item7", 47, (310, 310), "lz <= 0"),
    ("rti-realrti/item9", 48, (289, 279), None),
    ("rti-realrti/item10", 48, (335, 332), None),
    ("rti-realrti/item12", 47, (500, 500), "announces 47 images, 48 lines"),
    ("rti-neuralrti-example", 72, (395, 402), None),
    ("rti-loewenkopf64", 240, (43, 64), None),
]


@pytest.mark.parametrize("folder, n_lights, size, warning", REAL, ids=[r[0] for r in REAL])
def test_real_capture_loads(shared_data, folder, n_lights, size, warning):
    path = shared_data / folder
    if not path.is_dir():
        pytest.skip(f"{path} not available")
    if warning:
        with pytest.warns(RTIWarning, match=warning):
            btf = read_rti(path, max_size=64)
    else:
        btf = read_rti(path, max_size=64)
    assert btf.n_views == 1 and btf.n_lights == n_lights
    assert tuple(btf.meta["source_size"]) == size
    assert max(btf.height, btf.width) <= 64
    np.testing.assert_allclose(np.linalg.norm(btf.lights, axis=1), 1.0, atol=1e-12)
    assert np.all(btf.lights[:, 2] > 0)
    assert np.all(np.isfinite(btf.data)) and 0.0 <= btf.data.min() and btf.data.max() <= 1.0


def test_real_capture_light_frame_is_x_right_y_up(shared_data):
    """Near-field falloff of the dome: lit from +x the right half is brighter, lit from +y the top half."""
    path = shared_data / "rti-loewenkopf64"
    if not path.is_dir():
        pytest.skip(f"{path} not available")
    btf = read_rti(path)
    y = luminance(btf.data[0])
    h, w = y.shape[1:]
    right_minus_left = y[:, :, w // 2:].mean(axis=(1, 2)) - y[:, :, :w // 2].mean(axis=(1, 2))
    top_minus_bottom = y[:, :h // 2].mean(axis=(1, 2)) - y[:, h // 2:].mean(axis=(1, 2))
    assert np.corrcoef(btf.lights[:, 0], right_minus_left)[0, 1] > 0.5  # measured 0.86
    assert np.corrcoef(btf.lights[:, 1], top_minus_bottom)[0, 1] > 0.5  # measured 0.91
