"""``btfbench fit`` / ``btfbench score`` through :func:`btfbench.cli.main` on a small native BTF."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.io import save_native
from btfbench.data.fit import Fit

VIEWS = [0, 4, 20]


@pytest.fixture
def native(tmp_path, rng):
    s = ubo2003()
    views = s.__class__(name="ubo2003[3]", theta=s.theta[VIEWS], phi=s.phi[VIEWS])
    shade = 0.1 + 0.8 * s.vectors[:, 2]
    data = shade[None, :, None, None, None] * rng.uniform(0.3, 1.0, size=(3, 1, 2, 3, 3))
    path = tmp_path / "tiny.btfn"
    save_native(BTF(data.astype(np.float32), views, s, name="tiny"), path)
    return path


def test_fit_then_score_json(native, tmp_path, capsys):
    out = tmp_path / "ptm.fit"
    assert main(["fit", str(native), "--model", "ptm", "-o", str(out), "--quiet"]) == 0
    fit = Fit.load(out)
    assert fit.model_id == "ptm" and fit.params["coeffs"].shape == (3, 2, 3, 6)
    capsys.readouterr()
    assert main(["score", str(native), str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("mean_abs_luminance_error", "rmse", "psnr", "nan_count", "model", "p99_abs_luminance_error",
                "max_abs_luminance_error", "frac_abs_luminance_error_over_0.1"):
        assert key in result, key
    assert result["model"] == "ptm" and result["nan_count"] == 0
    assert 0 <= result["mean_abs_luminance_error"] < 0.1
    assert result["mean_abs_luminance_error"] <= result["p99_abs_luminance_error"] <= result["max_abs_luminance_error"]
    assert 0 <= result["frac_abs_luminance_error_over_0.1"] <= 1
    # The plain output prints them too.
    assert main(["score", str(native), str(out)]) == 0
    text = capsys.readouterr().out
    assert "p99_abs_luminance_error" in text and "frac_abs_luminance_error_over_0.1" in text


def test_refuses_overwrite_without_force(native, tmp_path, capsys):
    out = tmp_path / "fit"
    assert main(["fit", str(native), "--model", "ptm", "-o", str(out), "--quiet"]) == 0
    before = (out / "fit.json").read_text()
    assert main(["fit", str(native), "--model", "pca", "--components", "2", "-o", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "fit.json").read_text() == before
    assert main(["fit", str(native), "--model", "pca", "--components", "2", "-o", str(out), "--quiet",
                 "--force"]) == 0
    assert Fit.load(out).model_id == "pca"


@pytest.mark.parametrize("argv, message", [
    (["--model", "nonesuch"], "unknown model"),
    (["--model", "ptm", "--lobes", "2"], "takes no --lobes"),
    (["--model", "ptm", "--holdout", "1.5"], "--holdout"),
    (["--model", "klobe", "--tol", "0"], "--tol must be > 0"),
])
def test_bad_arguments_give_one_error(native, tmp_path, capsys, argv, message):
    assert main(["fit", str(native), *argv, "-o", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("error:") == 1
    assert not (tmp_path / "f").exists()


def test_bad_data_path(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "missing"), "--model", "ptm", "-o", str(tmp_path / "f")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_holdout_then_score_heldout(native, tmp_path, capsys):
    out = tmp_path / "held.fit"
    assert main(["fit", str(native), "--model", "pca", "--components", "3", "--holdout", "0.25", "--seed", "7",
                 "-o", str(out), "--quiet"]) == 0
    record = Fit.load(out).record
    assert len(record["heldout_lights"]) == 20 and record["holdout_seed"] == 7
    capsys.readouterr()
    assert main(["score", str(native), str(out), "--json", "--lights", "heldout"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["lights"] == "heldout" and result["n_lights_scored"] == 20
    assert main(["score", str(native), str(out)]) == 0
    assert "mean_abs_luminance_error" in capsys.readouterr().out


def test_klobe_fit_records_its_lm_settings(native, tmp_path):
    """``--tol`` / ``--max-iter`` reach the LM and the record; unset ones are klobe's preferences."""
    from btfbench.models.klobe import LM_DEFAULTS

    out = tmp_path / "k.fit"
    assert main(["fit", str(native), "--model", "klobe", "--lobes", "1", "--tol", "1e-5", "--max-iter", "30",
                 "-o", str(out), "--quiet"]) == 0
    lm = Fit.load(out).record["fit_options"]["lm"]
    assert (lm["tol"], lm["max_iter"], lm["solver"], lm["damping"]) == (1e-5, 30, LM_DEFAULTS["solver"],
                                                                        LM_DEFAULTS["damping"])
