"""``btfbench fit DATA --model neural`` on every data source (native, UBO2003, UTIA, RTI, UBO2014 .btf), then
``btfbench score`` on the held-out lights and a CPU render of the fit.

The decoder takes the directions as inputs, so one view (RTI) and arbitrary light sets (Dome 1) need nothing
special.  Tiny data and 60 training steps: the point is that every source goes through, not the error.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, from_vectors, ubo2003, ubo2014
from btfbench.data.fit import Fit

TRAIN = ["--model-option", "steps=60", "--model-option", "batch=512", "--model-option", "hidden=8"]


def _btf(rng, sampling, views, lights, h=4, w=5):
    s = sampling
    v = Sampling("v", s.theta[views], s.phi[views])
    lt = Sampling("l", s.theta[lights], s.phi[lights])
    shade = 0.1 + 0.8 * lt.vectors[:, 2]
    data = shade[None, :, None, None, None] * rng.uniform(0.3, 1.0, (len(views), 1, h, w, 3))
    return BTF(data.astype(np.float32), v, lt, name="tiny")


def _source(layout, tmp_path, rng):
    if layout == "native":
        from btfbench.data.io import save_native

        return save_native(_btf(rng, ubo2003(), [0, 4, 20], list(range(0, 81, 4))), tmp_path / "d.btfn")
    if layout == "ubo2003":
        from btfbench.data.io.ubo2003 import write_ubo2003

        return write_ubo2003(_btf(rng, ubo2003(), list(range(81)), list(range(0, 81, 8))), tmp_path / "u3")
    if layout == "utia":
        from btfbench.data.io.utia import write_utia

        return write_utia(_btf(rng, ubo2003(), list(range(81)), list(range(0, 81, 8))), tmp_path / "ut")
    if layout == "rti":
        from btfbench.data.io.rti import write_rti

        vecs = [[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8], [-0.6, 0, 0.8], [0, -0.6, 0.8], [0.4, 0.4, 0.82],
                [-0.4, 0.4, 0.82], [0.4, -0.4, 0.82], [-0.4, -0.4, 0.82], [0.8, 0.2, 0.566]]
        lights = from_vectors(vecs)
        data = (0.2 + 0.7 * lights.vectors[:, 2])[None, :, None, None, None] * rng.uniform(0.3, 1, (1, 1, 6, 7, 3))
        path = tmp_path / "rti"
        write_rti(BTF(data.astype(np.float32), Sampling("v", [0], [0]), lights), path, fmt="png")
        return path
    if layout == "ubo2014":
        from btfbench.data.io.ubo2014_write import write_btf

        btf = _btf(rng, ubo2014(), [0, 3, 9, 40], list(range(0, 151, 6)))
        return write_btf(btf, tmp_path / "d.btf", fmt="DFMF", colour_model=1, scalar_size=4, components=[4, 2, 2])
    raise AssertionError(layout)


@pytest.mark.parametrize("layout", ["native", "ubo2003", "utia", "rti", "ubo2014"])
def test_fit_neural_on_every_source(layout, tmp_path, rng, capsys):
    from btfbench.data.io import detect_layout

    src = _source(layout, tmp_path, rng)
    assert detect_layout(src) == layout
    out = tmp_path / "neural.fit"
    assert main(["fit", str(src), "--model", "neural", *TRAIN, "--holdout", "0.2", "-o", str(out), "--quiet"]) == 0
    fit = Fit.load(out)
    assert fit.model_id == "neural" and fit.per_view is False and fit.params["latent"].shape[-1] == 8
    assert fit.record["training"]["steps"] == 60 and len(fit.record["heldout_lights"]) > 0
    assert all(np.all(np.isfinite(a)) for a in fit.params.values())
    capsys.readouterr()
    assert main(["score", str(src), str(out), "--lights", "heldout", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["model"] == "neural" and result["nan_count"] == 0
    assert np.isfinite(result["mean_abs_luminance_error"]) and result["mean_abs_luminance_error"] < 0.5
    png = tmp_path / "r.png"
    assert main(["render", str(out), "--scene", "plane", "--device", "cpu", "--size", "16", "-o", str(png)]) == 0
    assert png.is_file()
