"""``btfbench info FIT``: a fit folder's model, label, options and, for klobe, which lobe choice it used."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from btfbench.cli import main
from btfbench.data.directions import Sampling, ubo2003
from btfbench.models.testing import random_fit


def _info(path, capsys, *extra) -> dict:
    assert main(["info", str(path), *extra]) == 0
    out = capsys.readouterr().out
    return json.loads(out) if "--json" in extra else out


def _small():
    full = ubo2003()
    return Sampling("v", full.theta[:2], full.phi[:2]), full


def test_info_says_which_lobe_choice_a_klobe_fit_used(tmp_path, capsys):
    for select, text in (("cv", "cv: per field at most 3 lobes, the count chosen by 4-fold cross-validation"),
                         ("fixed", "fixed: 3 lobes in every field")):
        fit = random_fit("klobe", _small(), 3, 4, np.random.default_rng(1), lobes=3, select=select)
        fit.save(tmp_path / f"{select}.fit")
        out = _info(tmp_path / f"{select}.fit", capsys, "--json")
        assert out["layout"] == "fit" and out["model"] == "klobe" and out["options"]["select"] == select
        assert out["select"].startswith(text)
        assert (out["views"], out["height"], out["width"], out["storage"]) == (2, 3, 4, "f32")
        assert out["label"] == ("klobe(lobes=3,select=cv)" if select == "cv" else "klobe(lobes=3)")
        assert text in _info(tmp_path / f"{select}.fit", capsys)          # the plain listing too


def test_info_reads_a_fit_stored_before_select_existed_as_fixed(tmp_path, capsys):
    fit = random_fit("klobe", _small(), 3, 4, np.random.default_rng(2), lobes=2)
    options = {k: v for k, v in fit.options.items() if k not in ("select", "folds")}
    dataclasses.replace(fit, options=options).save(tmp_path / "old.fit")
    out = _info(tmp_path / "old.fit", capsys, "--json")
    assert out["options"]["select"] == "fixed" and out["select"] == "fixed: 2 lobes in every field"
    assert out["label"] == "klobe(lobes=2)"


def test_info_on_other_fits_has_no_lobe_choice(tmp_path, capsys):
    fit = random_fit("ptm", _small(), 3, 4, np.random.default_rng(3))
    fit.save(tmp_path / "ptm.fit")
    out = _info(tmp_path / "ptm.fit", capsys, "--json")
    assert out["model"] == "ptm" and out["label"] == "ptm" and "select" not in out and out["options"] == {"order": 2}
