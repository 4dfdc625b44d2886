"""Loaders: missing UBO2003 view folders, RTI paths outside the capture, image size bounds, .ptm header integers,
empty index files, damaged fits."""

from __future__ import annotations

import shutil
import struct
import zlib

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.errors import BTFFormatError

from .conftest import assert_one_error, leftovers, run_cli


@pytest.fixture
def ubo_folder(tmp_path):
    """A UBO2003 folder with all 81 views and one light, 2x2 texels."""
    from btfbench.data.io.ubo2003 import write_ubo2003

    s = ubo2003()
    light = s.__class__(name="one", theta=s.theta[:1], phi=s.phi[:1])
    data = np.full((81, 1, 2, 2, 3), 0.5, np.float32)
    return write_ubo2003(BTF(data, s, light, name="u"), tmp_path / "ubo")


def test_ubo2003_missing_view_folder_is_an_error(ubo_folder, capsys):
    from btfbench.data.io.ubo2003 import read_ubo2003

    victim = sorted(p for p in ubo_folder.iterdir() if p.is_dir())[40]
    shutil.rmtree(victim)
    code, _, err = run_cli(capsys, "info", ubo_folder)
    assert code == 2
    assert_one_error(err, "info", "1 of the 81 UBO2003 view folders are missing", victim.name, "--allow-subset")
    assert read_ubo2003(ubo_folder, allow_subset=True).n_views == 80
    code, out, err = run_cli(capsys, "info", ubo_folder, "--allow-subset", "--json")
    assert code == 0 and '"views": 80' in out, err


def _rti(tmp_path, line):
    from PIL import Image

    folder = tmp_path / "rti"
    folder.mkdir()
    Image.new("RGB", (4, 4), (128, 128, 128)).save(folder / "a.png")
    (tmp_path / "outside.png").write_bytes((folder / "a.png").read_bytes())
    (folder / "dirs.lp").write_text(f"2\na.png 0 0 1\n{line} 0.1 0 0.9\n")
    return folder


@pytest.mark.parametrize("name", ["../outside.png", "sub/../../outside.png", "/etc/passwd", "..\\outside.png"])
def test_rti_paths_outside_the_folder_are_refused(tmp_path, capsys, name):
    folder = _rti(tmp_path, name)
    code, _, err = run_cli(capsys, "info", folder)
    assert code == 2
    assert_one_error(err, "info", "dirs.lp", "line 3", "outside the capture folder")


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)


@pytest.mark.parametrize("bits", [8, 16])
def test_decompression_bomb_header_is_refused(tmp_path, bits):
    from btfbench.data.io.images import read_linear_rgb

    ihdr = struct.pack(">IIBBBBB", 20000, 20000, bits, 2, 0, 0, 0)
    f = tmp_path / "bomb.png"
    f.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\0" * 64))
                  + _png_chunk(b"IEND", b""))
    with pytest.raises(BTFFormatError, match="decompression bomb") as info:
        read_linear_rgb(f)
    assert "bomb.png" in str(info.value)


def _ptm(tmp_path, width="4", height="4", scale="1 1 1 1 1 1"):
    f = tmp_path / "x.ptm"
    f.write_bytes(f"PTM_1.2\nPTM_FORMAT_RGB\n{width}\n{height}\n{scale}\n0 0 0 0 0 0\n".encode() + b"\0" * 300)
    return f


@pytest.mark.parametrize("kw, fragment", [({"width": "99999999999999999999"}, "out of range"),
                                          ({"height": "-3"}, "implausible size"),
                                          ({"scale": "1 1 1e999 1 1 1"}, "out of range")])
def test_ptm_header_integers_are_checked(tmp_path, capsys, kw, fragment):
    code, _, err = run_cli(capsys, "info", _ptm(tmp_path, **kw))
    assert code == 2
    assert_one_error(err, "info", "x.ptm", fragment)


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04trunc"])
def test_empty_or_truncated_index_is_a_format_error(tmp_path, capsys, tiny_native, content):
    index = tmp_path / "i.npz"
    index.write_bytes(content)
    out = tmp_path / "r.png"
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "--index", index,
                           "-o", out)
    assert code == 2
    assert_one_error(err, "render", "i.npz", "unreadable index file")
    assert not out.exists() and leftovers(tmp_path) == []


def test_damaged_fit_is_one_error(tmp_path, capsys, tiny_native):
    fit = tmp_path / "f"
    assert run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", fit, "--quiet")[0] == 0
    params = next(p for p in fit.iterdir() if p.suffix == ".npz")
    params.write_bytes(params.read_bytes()[:40])
    for argv in (["score", tiny_native, fit], ["render", fit, "--device", "cpu", "--size", "4", "-o",
                                                 tmp_path / "r.png"]):
        code, _, err = run_cli(capsys, *argv)
        assert code == 2
        assert_one_error(err, argv[0], params.name)


def test_fit_json_disagreeing_with_its_parameters_is_one_error(tmp_path, capsys, tiny_native):
    import json

    fit = tmp_path / "k"
    assert run_cli(capsys, "fit", tiny_native, "--model", "klobe", "--lobes", "2", "--max-iter", "2", "-o", fit,
                   "--quiet")[0] == 0
    meta = json.loads((fit / "fit.json").read_text())
    meta["options"]["lobes"] = 3
    (fit / "fit.json").write_text(json.dumps(meta))
    code, out, err = run_cli(capsys, "score", tiny_native, fit)
    assert code == 2 and out == ""
    assert_one_error(err, "score", str(fit))
