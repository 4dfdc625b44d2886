"""Arguments are validated before any work: render directions, sizes and outputs; fit outputs and --holdout."""

from __future__ import annotations

import os

import pytest

from .conftest import assert_one_error, leftovers, run_cli


@pytest.mark.parametrize("flag, value, fragment", [
    ("--light", "nan,0", "finite"),
    ("--light", "100,0", "outside [0, 90]"),
    ("--light", "-10,0", "theta -10 lies outside"),                # parses as a value, then refused
    ("--light", "30,0;95,10", "theta 95"),
    ("--light", "30", "THETA,PHI"),
    ("--view", "95,0", "outside [0, 90)"),
    ("--view", "90,0", "outside [0, 90)"),
    ("--view", "inf,0", "finite"),
    ("--size", "0", "outside [1, 8192]"),
    ("--size", "100000", "outside [1, 8192]"),
    ("--tiling", "-1", "lies outside (0, 1024]"),
])
def test_render_refuses_bad_arguments(tmp_path, capsys, tiny_native, flag, value, fragment):
    out = tmp_path / "r.png"
    code, _, err = run_cli(capsys, "render", tiny_native, flag, value, "-o", out)
    assert code == 2
    assert_one_error(err, "render", flag, fragment)
    assert not out.exists() and leftovers(tmp_path) == []


def test_render_equals_form_takes_negative_values(tmp_path, capsys, tiny_native):
    code, _, err = run_cli(capsys, "render", tiny_native, "--light=-10,0", "-o", tmp_path / "r.png")
    assert code == 2
    assert_one_error(err, "render", "theta -10")
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "--light", "30,-40",
                           "--view=10,-5", "-o", tmp_path / "ok.png")
    assert code == 0, err


def test_render_raw_into_missing_folder_writes_nothing(tmp_path, capsys, tiny_native):
    out = tmp_path / "r.png"
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", out,
                           "--raw", tmp_path / "missing" / "r.npy")
    assert code == 2
    assert_one_error(err, "render", "--raw", "does not exist")
    assert not out.exists() and leftovers(tmp_path) == []


def test_render_png_and_raw_pair_is_atomic(tmp_path, capsys, tiny_native, monkeypatch):
    import numpy as np

    out, raw = tmp_path / "r.png", tmp_path / "r.npy"

    def broken_save(fh, arr, *a, **k):
        raise OSError(28, "No space left on device", str(raw))

    monkeypatch.setattr(np, "save", broken_save)
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", out, "--raw", raw)
    assert code == 3
    assert_one_error(err, "render", "No space left on device")
    assert not out.exists() and not raw.exists() and leftovers(tmp_path) == []
    monkeypatch.undo()
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", out, "--raw", raw)
    assert code == 0, err
    assert out.stat().st_size > 0 and np.load(raw).shape == (4, 4, 3) and leftovers(tmp_path) == []


def test_fit_refuses_its_input_as_output(tmp_path, capsys, tiny_native):
    before = sorted(p.name for p in tiny_native.iterdir())
    for target in (tiny_native, tiny_native / "sub", tmp_path):
        code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", target, "--force", "--quiet")
        assert code == 2
        assert_one_error(err, "fit", "would overwrite the input")
    assert sorted(p.name for p in tiny_native.iterdir()) == before


def test_fit_output_under_a_file_fails_before_the_fit(tmp_path, capsys, tiny_native):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, out, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", blocker / "fit", "--quiet")
    assert code == 3
    assert_one_error(err, "fit", "is a file, not a folder")
    assert leftovers(tmp_path) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_fit_output_in_a_read_only_folder_fails_before_the_fit(tmp_path, capsys, tiny_native):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", ro / "fit", "--quiet")
    finally:
        ro.chmod(0o755)
    assert code == 3
    assert_one_error(err, "fit", "not writable")


def test_fit_output_check_catches_an_unwritable_folder(tmp_path, monkeypatch):
    """The same check as above, made to fail for root too (os.access answers for the test)."""
    from btfbench.cli import checks

    monkeypatch.setattr(checks.os, "access", lambda path, mode: False)
    with pytest.raises(PermissionError, match="not writable"):
        checks.check_output(tmp_path / "fit")


@pytest.mark.parametrize("holdout, fragment", [("0.99", "leaves 1 of 81 lights"), ("0.95", "fewer than the 6 parameters")])
def test_fit_holdout_must_leave_enough_lights(tmp_path, capsys, tiny_native, holdout, fragment):
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "--holdout", holdout, "-o",
                           tmp_path / "f", "--quiet")
    assert code == 2
    assert_one_error(err, "fit", fragment)
    assert not (tmp_path / "f").exists()


@pytest.mark.parametrize("flag, value, fragment", [("--threads", "-1", "--threads must be >= 0"),
                                                    ("--chunk-texels", "0", "--chunk-texels must be >= 1")])
def test_fit_refuses_bad_threads_and_chunks(tmp_path, capsys, tiny_native, flag, value, fragment):
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", flag, value, "-o", tmp_path / "f", "--quiet")
    assert code == 2
    assert_one_error(err, "fit", fragment)
    assert not (tmp_path / "f").exists()


def test_fit_threads_are_recorded_and_do_not_change_the_fit(tmp_path, capsys, tiny_native):
    import numpy as np

    from btfbench.data.fit import Fit

    fits = []
    for threads in ("1", "2"):
        out = tmp_path / f"f{threads}"
        code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "--threads", threads, "--chunk-texels",
                               "1", "-o", out, "--quiet")
        assert code == 0, err
        fits.append(Fit.load(out))
    assert [f.record["fit_threads"] for f in fits] == [1, 2]
    assert np.array_equal(fits[0].params["coeffs"], fits[1].params["coeffs"])


def test_fit_holdout_rule_uses_the_models_parameter_count():
    from btfbench.cli.fit import min_lights
    from btfbench.models import get_model

    assert min_lights(get_model("ptm"), 81) == 6
    assert min_lights(get_model("klobe", lobes=2), 81) == 8
    assert min_lights(get_model("raw"), 40) == 40                      # RGB per light: always satisfiable


def test_render_refuses_to_overwrite_its_source(tmp_path, capsys, tiny_native):
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", tiny_native,
                           "--force")
    assert code == 2
    assert_one_error(err, "render", "would overwrite the input")
    assert (tiny_native / "data.npy").is_file()
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o",
                           tiny_native / "preview.png")                          # next to the data: fine
    assert code == 0, err
