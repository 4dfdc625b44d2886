"""``btfbench render`` (:mod:`btfbench.cli.render`): fit folders and data sources, PNG + raw output, index files,
overwrite refusal."""

import numpy as np
import pytest
from PIL import Image

from btfbench.cli import main
from btfbench.data.colour import srgb_encode
from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003


def _native_source(tmp_path, rng):
    from btfbench.data.io import save_native

    s = ubo2003()
    data = rng.uniform(0.0, 1.0, (81, 81, 4, 4, 3)).astype(np.float32)
    return save_native(BTF(data, s, s, name="tiny"), tmp_path / "tiny.btfn"), data


def test_render_a_data_source_as_raw_reproduces_the_measured_image(tmp_path, rng):
    src, data = _native_source(tmp_path, rng)
    s = ubo2003()
    png, npy = tmp_path / "out.png", tmp_path / "out.npy"
    args = ["render", str(src), "--scene", "plane", "--view", "45,100", "--light", "60,18", "--size", "4",
            "--device", "cpu", "-o", str(png), "--raw", str(npy)]
    assert main(args) == 0
    lin = np.load(npy)
    np.testing.assert_allclose(lin, data[s.find(45, 100), s.find(60, 18)], rtol=1e-6)
    enc = np.asarray(Image.open(png).convert("RGB")) / 255.0
    np.testing.assert_allclose(enc, np.asarray(srgb_encode(lin)), atol=0.5 / 255 + 1e-9)
    assert main(args) == 2                                        # refuses to overwrite ...
    assert main(args + ["--force"]) == 0                          # ... unless told to


@pytest.mark.gl
def test_render_a_fit_folder_on_gl_and_cpu(tmp_path, fit_factory, gl):
    fit = fit_factory("klobe", smooth=True)
    fit.save(tmp_path / "fit")
    out = {}
    for device in ("gl", "cpu"):
        npy = tmp_path / f"{device}.npy"
        assert main(["render", str(tmp_path / "fit"), "--scene", "sphere", "--view", "40,20", "--light",
                     "30,0;60,180", "--size", "32", "--device", device, "--dtype", "f16",
                     "-o", str(tmp_path / f"{device}.png"), "--raw", str(npy)]) == 0
        out[device] = np.load(npy)
    assert out["gl"].shape == (32, 32, 3)
    # different coverage (mesh vs analytic sphere) and cube-map vs exact weights: close on average only
    assert np.abs(out["gl"] - out["cpu"]).mean() < 0.05 * out["cpu"].mean()


@pytest.mark.gl
def test_render_with_an_index_file(tmp_path, fit_factory, gl):
    from btfbench.data.texsynth.indexfile import TextureIndex, save_index

    fit = fit_factory("ptm")
    fit.save(tmp_path / "fit")
    ident = np.stack(np.mgrid[0:8, 0:8], -1).astype(np.int32)
    save_index(TextureIndex(ident, (0, 0), 8), tmp_path / "index.npz")
    common = ["render", str(tmp_path / "fit"), "--scene", "torus", "--size", "24", "--view", "50,10"]
    assert main(common + ["-o", str(tmp_path / "a.png"), "--raw", str(tmp_path / "a.npy")]) == 0
    assert main(common + ["--index", str(tmp_path / "index.npz"), "-o", str(tmp_path / "b.png"),
                          "--raw", str(tmp_path / "b.npy")]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))


def test_render_filter_and_material_scale(tmp_path, fit_factory):
    """``--filter nearest`` is the nearest-texel frame, the default blends; ``--material-scale`` tiles the sample
    (or the index texture) as gpu.scene.material_tiling says."""
    from btfbench.data.texsynth.indexfile import TextureIndex, save_index
    from btfbench.gpu.reference import render_cpu
    from btfbench.gpu.scene import Camera, Light, material_tiling

    fit = fit_factory("klobe", smooth=True)
    fit.save(tmp_path / "fit")
    common = ["render", str(tmp_path / "fit"), "--scene", "sphere", "--size", "24", "--view", "40,20", "--light",
              "30,0", "--device", "cpu"]

    def frame(name, *extra):
        assert main(common + [*extra, "-o", str(tmp_path / f"{name}.png"), "--raw", str(tmp_path / f"{name}.npy")]) == 0
        return np.load(tmp_path / f"{name}.npy")

    cam, lights = Camera(40, 20), [Light.directional(30, 0)]
    for name, extra, kwargs in [("bilinear", (), {}), ("nearest", ("--filter", "nearest"), {"filter": "nearest"}),
                                ("scaled", ("--material-scale",), {"tiling": material_tiling("sphere", (8, 8))})]:
        expect, _ = render_cpu(fit, "sphere", cam, lights, size=24, **kwargs)
        np.testing.assert_array_equal(frame(name, *extra), expect)
    assert material_tiling("sphere", (8, 8)) == (31.0, 15.5)
    ident = np.stack(np.mgrid[0:16, 0:16], -1).astype(np.int32) % 8       # a 16^2 texture of the 8^2 sample
    save_index(TextureIndex(ident, (0, 0), 8), tmp_path / "index.npz")
    expect, _ = render_cpu(fit, "sphere", cam, lights, size=24, tiling=material_tiling("sphere", (16, 16)),
                           index=ident)
    np.testing.assert_array_equal(frame("indexed", "--material-scale", "--index", str(tmp_path / "index.npz")),
                                  expect)
    with pytest.raises(SystemExit) as exc:                          # argparse refuses an unknown filter
        main(common + ["--filter", "cubic", "-o", str(tmp_path / "x.png")])
    assert exc.value.code == 2 and not (tmp_path / "x.png").exists()
