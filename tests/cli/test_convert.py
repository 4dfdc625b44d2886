"""``btfbench convert`` and ``btfbench info`` on UBO2014 ``.btf`` files, through :func:`btfbench.cli.main`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.directions import Sampling, ubo2003, ubo2014
from btfbench.data.io import detect_layout, load_native, open_btf
from btfbench.data.io.ubo2014_write import write_ubo2014


def make_btf(tmp_path, rng, integer_degrees=False, name="m.btf", cosine=True):
    s = ubo2003() if integer_degrees else ubo2014()
    views = Sampling("v", s.theta[[0, 3, 9]], s.phi[[0, 3, 9]])
    lights = Sampling("l", s.theta[[1, 8, 20, 30]], s.phi[[1, 8, 20, 30]])
    data = rng.uniform(0.05, 0.9, (3, 4, 3, 5, 3))
    path = write_ubo2014(tmp_path / name, data, views, lights, colour_model=1, scalar_size=4, cosine_in_data=cosine)
    return path, data


def leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_convert_to_npy_and_native(tmp_path, rng, capsys):
    src, data = make_btf(tmp_path, rng, cosine=False)
    assert main(["convert", str(src), "-o", str(tmp_path / "d.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "d.npy"), data, rtol=3e-5, atol=3e-5)
    assert main(["convert", str(src), "-o", str(tmp_path / "n.btfn")]) == 0
    back = load_native(tmp_path / "n.btfn")
    assert detect_layout(tmp_path / "n.btfn") == "native"
    np.testing.assert_allclose(np.asarray(back.data), data, rtol=3e-5, atol=3e-5)
    assert back.meta["ubo2014"]["cosine_in_file"] is False
    assert back.view_sampling.theta.tolist() == pytest.approx(open_btf(src).view_sampling.theta.tolist())
    # an existing DST is refused without --force, replaced with it
    assert main(["convert", str(src), "-o", str(tmp_path / "n.btfn")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["convert", str(src), "-o", str(tmp_path / "n.btfn"), "--force", "--components", "1"]) == 0
    assert load_native(tmp_path / "n.btfn").meta["ubo2014"]["components"] == [1, 1, 1]
    assert leftovers(tmp_path) == []


def test_convert_npy_size_limit(tmp_path, rng, monkeypatch, capsys):
    from btfbench.cli import convert

    src, _ = make_btf(tmp_path, rng)
    monkeypatch.setattr(convert, "NPY_LIMIT_BYTES", 100)
    assert main(["convert", str(src), "-o", str(tmp_path / "d.npy")]) == 2
    assert "--force-large" in capsys.readouterr().err
    assert not (tmp_path / "d.npy").exists()
    assert main(["convert", str(src), "-o", str(tmp_path / "d.npy"), "--force-large"]) == 0


def test_convert_to_ubo2003(tmp_path, rng, capsys):
    src, data = make_btf(tmp_path, rng, integer_degrees=True)
    assert main(["convert", str(src), "-o", str(tmp_path / "u3"), "--layout", "ubo2003"]) == 0
    back = open_btf(tmp_path / "u3")
    assert detect_layout(tmp_path / "u3") == "ubo2003"
    np.testing.assert_allclose(np.asarray(back.data), data, atol=0.01)  # 8-bit sRGB
    dome, _ = make_btf(tmp_path, rng, name="dome.btf")  # 23.5 degree rings: no integer-degree names
    assert main(["convert", str(dome), "-o", str(tmp_path / "u3b"), "--layout", "ubo2003"]) == 2
    assert "integer degrees" in capsys.readouterr().err
    assert not (tmp_path / "u3b").exists() and leftovers(tmp_path) == []


def test_convert_bad_input_leaves_nothing(tmp_path, rng, capsys):
    src, _ = make_btf(tmp_path, rng)
    cut = tmp_path / "cut.btf"
    cut.write_bytes(src.read_bytes()[:-7])
    assert main(["convert", str(cut), "-o", str(tmp_path / "x.btfn")]) == 2
    err = capsys.readouterr().err
    assert str(cut) in err and "truncated" in err
    assert not (tmp_path / "x.btfn").exists() and leftovers(tmp_path) == []
    native = tmp_path / "n.btfn"
    assert main(["convert", str(src), "-o", str(native)]) == 0
    assert main(["convert", str(native), "-o", str(tmp_path / "y.npy"), "--components", "2"]) == 2
    assert "--components applies to UBO2014" in capsys.readouterr().err


def test_info_shows_ubo2014_facts(tmp_path, rng, capsys):
    src, _ = make_btf(tmp_path, rng, cosine=False)
    assert main(["info", str(src), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["layout"] == "ubo2014" and info["format"] == "DFMF" and info["signature"] == "!DFMF08FCR"
    assert info["colour_model"] == "1 YUV" and info["components_per_channel"] == [12, 12, 12]  # full rank: min(3 x 4, 3 x 5)
    assert info["cosine_in_file"] is False and info["cosine_applied_on_read"] is True
    assert info["views"] == 3 and info["lights"] == 4 and info["content_hash"].startswith("sha256:")
