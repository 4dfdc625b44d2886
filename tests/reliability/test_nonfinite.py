"""NaN/Inf data is refused where it is read, with or without the hash check; a fit holding NaN/Inf is refused by
every reader."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.data.io.native import NativeWriter

from .conftest import assert_one_error, leftovers, run_cli


@pytest.fixture
def nan_store(tmp_path):
    """A 3-view x 81-light x 4x4 store whose texel (1, 2) is NaN in every sample (the writer records its hash)."""
    s = ubo2003()
    views = s.__class__(name="v3", theta=s.theta[[0, 4, 20]], phi=s.phi[[0, 4, 20]])
    data = np.full((3, 81, 4, 4, 3), 0.4, np.float32)
    data[:, :, 1, 2, :] = np.nan
    path = tmp_path / "nan.btfn"
    with NativeWriter(path, data.shape, views, s, name="nan") as w:
        w.data[:] = data
    return path


@pytest.mark.parametrize("argv", [
    ["fit", "{data}", "--model", "ptm", "-o", "{tmp}/f", "--quiet"],
    ["fit", "{data}", "--model", "ptm", "-o", "{tmp}/f", "--quiet", "--no-verify"],
    ["convert", "{data}", "-o", "{tmp}/c.btfn", "--quiet"],
    ["synthesize", "{data}", "--sample", "4", "--size", "8", "-o", "{tmp}/i.npz"],
    ["render", "{data}", "--device", "cpu", "--size", "4", "-o", "{tmp}/r.png"],
])
def test_nonfinite_data_is_refused_at_load(tmp_path, capsys, nan_store, argv):
    argv = [a.format(data=nan_store, tmp=tmp_path) for a in argv]
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert_one_error(err, argv[0], "nan.btfn", "729 of 11664 values are NaN or infinite",
                     "view 0, light 0, y 1, x 2")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.btfn"] and leftovers(tmp_path) == []


def test_score_refuses_nonfinite_data(tmp_path, capsys, nan_store, tiny_native):
    fit = tmp_path / "f"
    assert run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", fit, "--quiet")[0] == 0
    code, out, err = run_cli(capsys, "score", nan_store, fit, "--json")
    assert code == 2 and out == ""
    assert_one_error(err, "score", "NaN or infinite")


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_fit_with_nonfinite_parameters_is_refused_by_every_reader(tmp_path, capsys, tiny_native, value):
    fit = tmp_path / "f"
    assert run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", fit, "--quiet")[0] == 0
    with np.load(fit / "params.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["param__coeffs"] = arrays["param__coeffs"].copy()
    arrays["param__coeffs"][0, 0, 0, 0] = value
    np.savez(fit / "params.npz", **arrays)
    for argv in (["score", tiny_native, fit],
                 ["render", fit, "--device", "cpu", "--size", "4", "-o", tmp_path / "r.png"],
                 ["view", fit, "--out", tmp_path / "page"]):
        code, out, err = run_cli(capsys, *argv)
        assert code == 2, (argv, err)
        assert_one_error(err, argv[0], "params.npz", "parameter 'coeffs' holds 1 non-finite values")
    assert not (tmp_path / "r.png").exists() and not (tmp_path / "page").exists()


def test_a_run_refuses_a_nonfinite_path_material(nan_store, tmp_path):
    import types

    from btfbench.data.errors import BTFFormatError
    from btfbench.experiments.config import MaterialSpec
    from btfbench.experiments.runner import load_material

    ctx = types.SimpleNamespace(store=types.SimpleNamespace(records=[], cache=tmp_path / "cache", version="t"))
    with pytest.raises(BTFFormatError, match="729 of 11664 values are NaN or infinite"):
        load_material(ctx, MaterialSpec(name="nan", path=str(nan_store)))
