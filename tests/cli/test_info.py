"""``btfbench info PATH --json`` on every supported source: native, UBO2003, UTIA, RTI folder, .ptm."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, from_vectors, ubo2003
from btfbench.data.io import save_native
from btfbench.data.io.ptm import write_ptm_lrgb
from btfbench.data.io.rti import write_rti
from btfbench.data.io.ubo2003 import write_ubo2003
from btfbench.data.io.utia import write_utia

KEYS = {"views", "lights", "height", "width", "channels", "layout"}


def info(path, capsys) -> dict:
    assert main(["info", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture
def btf(rng):
    full = ubo2003()
    return BTF(rng.uniform(0, 1, (2, 3, 4, 5, 3)).astype(np.float32), Sampling("v", full.theta[:2], full.phi[:2]),
               Sampling("l", full.theta[:3], full.phi[:3]), name="fixture")


@pytest.mark.parametrize("layout", ["native", "ubo2003", "utia"])
def test_info_on_btf_folders(tmp_path, capsys, btf, layout):
    path = tmp_path / layout
    {"native": save_native, "ubo2003": write_ubo2003, "utia": write_utia}[layout](btf, path)
    out = info(path, capsys)
    assert KEYS <= set(out) and out["layout"] == layout
    assert (out["views"], out["lights"], out["height"], out["width"], out["channels"]) == (2, 3, 4, 5, 3)
    assert out["content_hash"].startswith("sha256:") and out["size_on_disk_bytes"] > 0


def test_info_on_rti_folder(tmp_path, capsys, rng):
    lights = from_vectors([[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8], [0.3, -0.3, 0.9]])
    rti = BTF(rng.uniform(0, 1, (1, 4, 6, 7, 3)).astype(np.float32), Sampling("v", [0], [0]), lights)
    write_rti(rti, tmp_path / "c", fmt="png", subdir="jpg")
    out = info(tmp_path / "c", capsys)
    assert out["layout"] == "rti"
    assert (out["views"], out["lights"], out["height"], out["width"], out["channels"]) == (1, 4, 6, 7, 3)
    assert out["failed_light_images"] == []  # 4 lights: too few to judge


def test_info_names_a_failed_light_image(tmp_path, capsys):
    """A Lambertian dome capture of 24 lights, one image at 25 % brightness: info names that image."""
    elev = np.radians(np.linspace(15, 75, 24))
    azim = np.linspace(0, 2 * np.pi, 24, endpoint=False) * 5 % (2 * np.pi)
    vectors = np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], -1)
    albedo = np.linspace(0.3, 0.7, 6 * 7 * 3).reshape(6, 7, 3)
    data = (albedo[None] * vectors[:, 2, None, None, None])[None].astype(np.float32)
    data[0, 11] *= 0.25
    write_rti(BTF(data, Sampling("v", [0], [0]), from_vectors(vectors)), tmp_path / "c", fmt="png")
    out = info(tmp_path / "c", capsys)
    assert len(out["failed_light_images"]) == 1 and "11" in out["failed_light_images"][0]


def test_info_on_ptm(tmp_path, capsys, rng):
    path = write_ptm_lrgb(tmp_path / "a.ptm", np.zeros((6, 9, 6)), rng.integers(0, 256, (6, 9, 3)).astype(np.uint8),
                          [1.0] * 6, [0] * 6)
    out = info(path, capsys)
    assert KEYS <= set(out) and out["layout"] == "ptm" and out["ptm_format"] == "PTM_FORMAT_LRGB"
    assert (out["views"], out["lights"], out["height"], out["width"], out["channels"]) == (1, None, 6, 9, 3)


def test_info_on_the_real_captures(shared_data, capsys):
    cases = [("rti-loewenkopf64", (1, 240, 43, 64)), ("ptm-tablet1/tablet1.ptm", (1, None, 512, 512))]
    for rel, expected in cases:
        path = shared_data / rel
        if not path.exists():
            pytest.skip(f"{path} not available")
        out = info(path, capsys)
        assert (out["views"], out["lights"], out["height"], out["width"]) == expected


def test_info_on_bad_input_exits_2_with_the_problem(tmp_path, capsys):
    bad = tmp_path / "x.ptm"
    bad.write_bytes(b"PTM_1.2\nPTM_FORMAT_LRGB\n4\n4\n")
    assert main(["info", str(bad), "--json"]) == 2
    err = capsys.readouterr().err
    assert "x.ptm" in err and "truncated header" in err
