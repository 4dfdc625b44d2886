"""Every option is checked by type and range before any work: one error line naming the option."""

from __future__ import annotations

import pytest

from .conftest import assert_one_error, leftovers, run_cli


@pytest.mark.parametrize("flag, value, fragment", [
    ("--solver", "bogus", "invalid choice: 'bogus'"),
    ("--tol", "inf", "must be > 0 and finite"),
    ("--tol", "0", "must be > 0"),
    ("--tol", "-1e-3", "must be > 0"),
    ("--tol", "nan", "must be > 0 and finite"),
    ("--max-iter", "0", "outside [1, 1000000]"),
    ("--max-iter", "2.5", "is not an integer"),
    ("--holdout", "1", "must lie in [0, 1)"),
    ("--holdout", "nan", "must lie in [0, 1)"),
    ("--seed", "-1", "outside [0, 4294967295]"),
    ("--workers", "0", "outside [1, 1024]"),
    ("--scheduler", "tcp://host:99999", "not a scheduler address"),
    ("--scheduler", "not an address", "not a scheduler address"),
    ("--threads", "100000", "--threads must be <= 1024"),
])
def test_fit_options(tmp_path, capsys, tiny_native, flag, value, fragment):
    out = tmp_path / "f"
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", flag, value, "-o", out, "--quiet")
    assert code == 2
    assert_one_error(err, "fit", flag, fragment)
    assert not out.exists() and leftovers(tmp_path) == []


@pytest.mark.parametrize("flag, value, fragment", [
    ("--dims", "-3", "outside [1, 4096]"),
    ("--textons", "-1", "outside [1, 65536]"),
    ("--textons", "0", "outside [1, 65536]"),
    ("--sample", "0", "outside [2, 4096]"),
    ("--size", "-5", "outside [1, 16384]"),
    ("--origin", "1,-2", "is not Y,X"),
    ("--seed", "-1", "outside"),
])
def test_synthesize_options(tmp_path, capsys, tiny_native, flag, value, fragment):
    out = tmp_path / "i.npz"
    code, _, err = run_cli(capsys, "synthesize", tiny_native, flag, value, "-o", out)
    assert code == 2
    assert_one_error(err, "synthesize", flag, fragment)
    assert not out.exists()


@pytest.mark.parametrize("command, flag, value", [
    ("render", "--tiling", "1e30"), ("render", "--tiling", "inf"), ("render", "--tiling", "0"),
    ("view", "--tiling", "1e30"), ("view", "--exposure", "1e300"),
])
def test_render_and_view_number_ranges(tmp_path, capsys, tiny_native, command, flag, value):
    out = ["-o", tmp_path / "r.png"] if command == "render" else ["--screenshot", tmp_path / "r.png"]
    code, _, err = run_cli(capsys, command, tiny_native, flag, value, *out)
    assert code == 2
    assert_one_error(err, command, flag)
    assert not (tmp_path / "r.png").exists()


def test_convert_components_must_be_positive(tmp_path, capsys, tiny_native):
    code, _, err = run_cli(capsys, "convert", tiny_native, "-o", tmp_path / "x.btf", "--components", "-2")
    assert code == 2
    assert_one_error(err, "convert", "--components must be >= 1")


def test_solver_choices_are_the_fitting_layers():
    from btfbench.cli.fit import SOLVER_CHOICES
    from btfbench.fitting.solvers.lm import SOLVERS

    assert set(SOLVER_CHOICES) == {"auto", *SOLVERS}


def test_fit_with_more_unknowns_than_lights_is_refused(tmp_path, capsys, rng):
    """A 6-coefficient PTM on one light would report converged with error 0."""
    import numpy as np

    from btfbench.data.container import BTF
    from btfbench.data.directions import ubo2003
    from btfbench.data.io import save_native

    s = ubo2003()
    one = s.__class__(name="one", theta=s.theta[:1], phi=s.phi[:1])
    store = tmp_path / "one-light.btfn"
    save_native(BTF(rng.uniform(0.2, 0.8, (1, 1, 4, 4, 3)).astype(np.float32), one, one, name="one"), store)
    code, _, err = run_cli(capsys, "fit", store, "--model", "ptm", "-o", tmp_path / "f", "--quiet")
    assert code == 2
    assert_one_error(err, "fit", "1 light(s), fewer than the 6 parameters", "underdetermined")
    assert not (tmp_path / "f").exists()
    code, _, err = run_cli(capsys, "fit", store, "--model", "raw", "-o", tmp_path / "r", "--quiet")
    assert code == 0, err                                                   # one value per light: fine
