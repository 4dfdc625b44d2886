"""``--force`` replaces only what btfbench wrote (a marked store, fit, page or run folder, a file of the expected
type); no output is the input, holds it or lies inside it."""

from __future__ import annotations

import os

import pytest

from btfbench.cli.checks import check_output

from .conftest import assert_one_error, leftovers, run_cli


@pytest.fixture
def unrelated(tmp_path):
    """A folder of someone else's files."""
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"\xff\xd8\xff keep me")
    return folder


@pytest.mark.parametrize("command", ["fit", "render"])
def test_force_never_replaces_an_unrelated_folder(tmp_path, capsys, tiny_native, unrelated, command):
    argv = (["fit", tiny_native, "--model", "ptm", "--quiet"] if command == "fit"
            else ["render", tiny_native, "--device", "cpu", "--size", "4"])
    code, _, err = run_cli(capsys, *argv, "-o", unrelated, "--force")
    assert code == 2
    assert_one_error(err, command, str(unrelated), "--force replaces only", "no btfbench marker")
    assert (unrelated / "holiday.jpg").read_bytes() == b"\xff\xd8\xff keep me"
    assert leftovers(tmp_path) == []


def test_force_never_replaces_a_file_of_another_type(tmp_path, capsys, tiny_native):
    notes = tmp_path / "notes.png"
    notes.write_text("my notes, not an image")
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", notes, "--force")
    assert code == 2
    assert_one_error(err, "render", "notes.png", "PNG image")
    assert notes.read_text() == "my notes, not an image"


def test_force_never_replaces_a_special_file(tmp_path, capsys, tiny_native):
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", fifo, "--force")
    assert code == 2
    assert_one_error(err, "render", "pipe.png", "FIFO")
    assert fifo.is_fifo()
    # a device node: refused by the check itself (a render would replace it when run as root)
    with pytest.raises(FileExistsError, match="character device"):
        check_output("/dev/null", force=True, replaces="png")


def test_library_writers_never_replace_a_special_file(tmp_path):
    from btfbench.data.files import atomic_write_text

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(FileExistsError, match="FIFO"):
        atomic_write_text(fifo, "x", overwrite=True)
    assert fifo.is_fifo()


def test_force_replaces_btfbench_outputs(tmp_path, capsys, tiny_native):
    fit = tmp_path / "fit"
    png = tmp_path / "r.png"
    for _ in range(2):                                                     # the second time replaces
        assert run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", fit, "--quiet", "--force")[0] == 0
        assert run_cli(capsys, "render", fit, "--device", "cpu", "--size", "4", "-o", png, "--force")[0] == 0
    ubo = tmp_path / "ubo"
    for _ in range(2):
        code, _, err = run_cli(capsys, "generate", "flat", "--texels", "8", "--layout", "ubo2003", "-o", ubo,
                               "--force")
        assert code == 0, err
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", ubo, "--force", "--quiet")
    assert code == 2                                                        # a UBO2003 folder is not a fit
    assert_one_error(err, "fit", "fit folder", "UBO2003/UTIA folder")
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("target", ["parent", "inside", "self"])
def test_convert_output_never_touches_its_source(tmp_path, capsys, tiny_native, target):
    dst = {"parent": tmp_path, "inside": tiny_native / "meta.json", "self": tiny_native}[target]
    before = {p.name: p.read_bytes() for p in tiny_native.iterdir()}
    code, _, err = run_cli(capsys, "convert", tiny_native, "-o", dst, "--force", "--quiet")
    assert code == 2
    assert_one_error(err, "convert", "would overwrite the input")
    assert {p.name: p.read_bytes() for p in tiny_native.iterdir()} == before


def test_view_out_replaces_only_a_viewer_page(tmp_path, capsys, tiny_native, unrelated):
    code, _, err = run_cli(capsys, "view", tiny_native, "--out", unrelated, "--force")
    assert code == 2
    assert_one_error(err, "view", "viewer page folder")
    assert (unrelated / "holiday.jpg").exists()
