"""Measured data from the command line: ``btfbench fit DATA --holdout eval`` leaves out the evaluation protocol's
held-out views and lights, ``btfbench evaluate DATA FIT`` accepts that fit and refuses fits that saw them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling
from btfbench.data.io import open_btf, save_native
from btfbench.experiments.imageeval import PROTOCOL, check_fit, heldout_split, training_data
from btfbench.experiments.imageeval.truth import truth_kind
from btfbench.models import load_fit


def _rings(name, thetas, counts):
    theta = np.concatenate([[t] * n for t, n in zip(thetas, counts)])
    phi = np.concatenate([np.arange(n) * 360.0 / n for n in counts])
    return Sampling(name=name, theta=theta, phi=phi, ring_theta=np.asarray(thetas, float),
                    ring_counts=np.asarray(counts, np.int64), ring_offsets=np.zeros(len(counts)))


def _measured(seed: int) -> BTF:
    """8x8 texels, 15 views (pole, 6 at 30 degrees, 8 at 60) x 17 lights (pole, 8 at 35, 8 at 65): a textured
    diffuse surface with a view-dependent highlight, stored as a capture (no generator provenance)."""
    views, lights = _rings("views", [0, 30, 60], [1, 6, 8]), _rings("lights", [0, 35, 65], [1, 8, 8])
    rng = np.random.default_rng(seed)
    albedo = 0.2 + 0.6 * rng.random((8, 8, 3))
    half = views.vectors[:, None] + lights.vectors[None]
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    spec = 0.3 * half[..., 2] ** 20                                          # [V, L]
    cos_l = np.maximum(lights.vectors[:, 2], 0)[None, :, None, None, None]
    data = (albedo[None, None] + spec[:, :, None, None, None]) * cos_l
    return BTF(data=data.astype(np.float32), view_sampling=views, light_sampling=lights, name=f"capture{seed}",
               meta={"source": "a test capture", "measured": "test"})


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("measured")
    return root, save_native(_measured(0), root / "capture"), save_native(_measured(1), root / "other")


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _evaluate(store, fit, *extra):
    return main(["evaluate", str(store), str(fit), "--frames", "3", "--size", "8", "--device", "cpu", *extra])


def test_fit_on_the_eval_split_is_evaluated_and_records_the_split(stores, capsys):
    root, store, _ = stores
    btf = open_btf(store)
    assert truth_kind(btf) == "measured"
    fit_path = root / "split.fit"
    assert main(["fit", str(store), "--model", "ptm", "--holdout", "eval", "-o", str(fit_path)]) == 0
    assert f"{PROTOCOL} training split: 7 views and 8 lights held out" in capsys.readouterr().out
    fit = load_fit(fit_path)
    fv, hv, _, hl = heldout_split(btf.view_sampling, btf.light_sampling)
    split = fit.record["eval_split"]
    assert split == {"protocol": PROTOCOL, "data_hash": btf.content_hash, "truth": "measured",
                     "heldout_views": hv.tolist(), "heldout_lights": hl.tolist()}
    assert len(fit.view_sampling) == len(fv) == 8 and sorted(fit.record["heldout_lights"]) == hl.tolist()
    assert np.allclose(fit.view_sampling.vectors, btf.view_sampling.vectors[fv])
    assert fit.record["data_hash"] == training_data(btf)[0].content_hash
    assert _evaluate(store, fit_path, "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["info"]["data"]["truth"] == "measured" and summary["info"]["frames"] == 3
    (row,) = summary["summary"]
    assert row["model"] == "ptm" and 0 < row["flip_mean"] < 1


def test_fits_that_saw_heldout_samples_are_refused(stores, tmp_path, capsys):
    _, store, other = stores
    full, lights = tmp_path / "full.fit", tmp_path / "lights.fit"
    assert main(["fit", str(store), "--model", "ptm", "-o", str(full), "--quiet"]) == 0
    assert main(["fit", str(store), "--model", "ptm", "--holdout", "0.4", "-o", str(lights), "--quiet"]) == 0
    capsys.readouterr()
    for fit in (full, lights):                                  # every view seen; random lights are not the split
        assert _evaluate(store, fit, "--out", str(tmp_path / "eval")) == 2
        line = _one_error_line(capsys)
        assert "held-out views included" in line and "--holdout eval" in line, line
        assert not (tmp_path / "eval").exists()
    foreign = tmp_path / "foreign.fit"
    assert main(["fit", str(other), "--model", "ptm", "--holdout", "eval", "-o", str(foreign), "--quiet"]) == 0
    capsys.readouterr()
    assert _evaluate(store, foreign) == 2
    assert "training split of another BTF" in _one_error_line(capsys)


def test_a_split_of_another_protocol_version_is_refused(stores, tmp_path):
    _, store, _ = stores
    path = tmp_path / "split.fit"
    assert main(["fit", str(store), "--model", "ptm", "--holdout", "eval", "-o", str(path), "--quiet"]) == 0
    fit = load_fit(path)
    btf = open_btf(store)
    check_fit(btf, fit, "split.fit")                            # accepted as written
    fit.record["eval_split"] = dict(fit.record["eval_split"], protocol="btfbench-eval/0")
    with pytest.raises(ValueError, match="protocol 'btfbench-eval/0'"):
        check_fit(btf, fit, "split.fit")


def test_holdout_eval_on_synthetic_data_holds_nothing_out(tmp_path, capsys):
    from btfbench.data.synthetic import generate

    store = save_native(generate("flat", 8, seed=0), tmp_path / "flat")
    path = tmp_path / "flat.fit"
    assert main(["fit", str(store), "--model", "ptm", "--holdout", "eval", "-o", str(path), "--quiet"]) == 0
    split = load_fit(path).record["eval_split"]
    assert split["truth"] == "synthetic" and split["heldout_views"] == split["heldout_lights"] == []
    assert load_fit(path).record["heldout_lights"] == []
    assert _evaluate(store, path) == 0 and "ptm" in capsys.readouterr().out


def test_bad_holdout_is_one_line(stores, tmp_path, capsys):
    _, store, _ = stores
    out = tmp_path / "x.fit"
    with pytest.raises(SystemExit) as exc:                      # a usage error
        main(["fit", str(store), "--model", "ptm", "-o", str(out), "--holdout", "evaluation"])
    assert exc.value.code == 2 and "expected a fraction in [0, 1) or 'eval'" in _one_error_line(capsys)
    assert main(["fit", str(store), "--model", "ptm", "-o", str(out), "--holdout", "eval", "--workers", "2"]) == 2
    assert "not with --workers or --scheduler" in _one_error_line(capsys) and not out.exists()
