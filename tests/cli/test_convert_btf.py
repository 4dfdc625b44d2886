"""``btfbench convert SRC -o DST.btf``: a UBO2014 DFMF file through the writer (defaults, --components,
--colour-model, --scalar, the size limit), round trips through the reader."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, ubo2014
from btfbench.data.io import detect_layout, open_btf, save_native
from btfbench.data.io.ubo2014 import read_header


def _native(tmp_path, rng, h=3, w=5):
    s = ubo2014()
    views = Sampling("v", s.theta[[0, 3, 9]], s.phi[[0, 3, 9]])
    lights = Sampling("l", s.theta[[1, 8, 20, 30]], s.phi[[1, 8, 20, 30]])
    data = rng.uniform(0.05, 0.9, (3, 4, h, w, 3)).astype(np.float32)
    return save_native(BTF(data, views, lights, name="m"), tmp_path / "m.btfn"), data


def test_convert_to_btf_defaults_round_trip(tmp_path, rng, capsys):
    src, data = _native(tmp_path, rng)
    dst = tmp_path / "m.btf"
    assert main(["convert", str(src), "-o", str(dst)]) == 0
    assert "UBO2014 DFMF, YUV, half, 12 components per channel" in capsys.readouterr().out
    assert detect_layout(dst) == "ubo2014"
    h = read_header(dst)
    assert h.signature == "!DFMF08FCR" and h.colour_model == 1 and h.cosine_flag is True
    assert [f.scalar_size for f in h.factors] == [2, 2, 2] and [f.k for f in h.factors] == [12, 12, 12]
    back = open_btf(dst)
    assert back.data.shape == data.shape
    np.testing.assert_allclose(back.view_sampling.theta, np.asarray(open_btf(src).view_sampling.theta), atol=1e-4)
    np.testing.assert_allclose(np.asarray(back.data), data, atol=5e-3)        # full rank, half precision
    # refused without --force, replaced with it; .btf -> .btf truncated to 2 components, RGB, float
    assert main(["convert", str(src), "-o", str(dst)]) == 2
    small = tmp_path / "small.btf"
    assert main(["convert", str(dst), "-o", str(small), "--components", "2", "--colour-model", "rgb",
                 "--scalar", "float"]) == 0
    h2 = read_header(small)
    assert h2.colour_model == 0 and [f.k for f in h2.factors] == [2, 2, 2] and h2.factors[0].scalar_size == 4
    assert small.stat().st_size < dst.stat().st_size
    # rank 2 is the best rank-2 approximation per RGB channel of what the source file decodes to
    dense = np.asarray(back.data, dtype=np.float64)
    approx = np.empty_like(dense)
    for c in range(3):
        m = dense[..., c].reshape(12, 15)
        u, s, vt = np.linalg.svd(m, full_matrices=False)
        approx[..., c] = ((u[:, :2] * s[:2]) @ vt[:2]).reshape(dense.shape[:4])
    np.testing.assert_allclose(np.asarray(open_btf(small).data), approx, atol=1e-5)
    assert main(["convert", str(src), "-o", str(dst), "--force", "--scalar", "double"]) == 0
    np.testing.assert_allclose(np.asarray(open_btf(dst).data), data, atol=1e-5)


def test_convert_to_btf_refuses_bad_components_and_absurd_sizes(tmp_path, rng, capsys, monkeypatch):
    import btfbench.cli.convert as convert

    src, _ = _native(tmp_path, rng)
    assert main(["convert", str(src), "-o", str(tmp_path / "a.btf"), "--components", "0"]) == 2
    assert "--components" in capsys.readouterr().err
    monkeypatch.setattr(convert, "BTF_LIMIT_BYTES", 100)
    assert main(["convert", str(src), "-o", str(tmp_path / "b.btf")]) == 2
    assert "--force-large" in capsys.readouterr().err
    assert not (tmp_path / "b.btf").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert main(["convert", str(src), "-o", str(tmp_path / "b.btf"), "--force-large", "--quiet"]) == 0
    assert detect_layout(tmp_path / "b.btf") == "ubo2014"
    monkeypatch.undo()
    # an explicit layout for another suffix
    assert main(["convert", str(src), "-o", str(tmp_path / "c.bin"), "--layout", "btf", "--quiet"]) == 0
    assert detect_layout(tmp_path / "c.bin") == "ubo2014"


@pytest.mark.parametrize("colour", ["rgb", "yuv"])
def test_dome1_file_converts_to_btf_and_back(tmp_path, rng, colour):
    """151 x 151 directions (Dome 1), 2 x 2 texels: .btf -> native -> .btf keeps the values and directions."""
    from btfbench.data.io.ubo2014_write import write_ubo2014

    s = ubo2014()
    data = rng.uniform(0.05, 0.9, (151, 151, 2, 2, 3))
    src = write_ubo2014(tmp_path / "d.btf", data, s, s, colour_model=1, scalar_size=4)
    assert main(["convert", str(src), "-o", str(tmp_path / "d.btfn"), "--quiet"]) == 0
    assert main(["convert", str(tmp_path / "d.btfn"), "-o", str(tmp_path / "e.btf"), "--colour-model", colour,
                 "--scalar", "float", "--quiet"]) == 0
    back = open_btf(tmp_path / "e.btf")
    assert back.view_sampling.name == "ubo2014" and back.data.shape == (151, 151, 2, 2, 3)
    np.testing.assert_allclose(np.asarray(back.data), data, rtol=1e-4, atol=1e-5)
