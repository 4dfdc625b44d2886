"""Names from configs and data never lead outside the output folder; ``run --out`` takes only a run folder, and a
folder never mixes the outputs of two runs."""

from __future__ import annotations

import json

import pytest

from btfbench.data.errors import BTFFormatError
from btfbench.data.files import OUTPUT_MARKER, safe_name

from .conftest import assert_one_error, run_cli

BASE = '''{name}
[materials.{material}]
synthetic = "flat"
texels = 8

[[models]]
id = "ptm"
'''


@pytest.mark.parametrize("name, material, fragment", [
    ('name = "../escape"', "a", "the run name '../escape'"),
    ('name = "/tmp/abs"', "a", "the run name '/tmp/abs'"),
    ("", '"../../outside"', "material name '../../outside'"),
    ("", '"sub/dir"', "material name 'sub/dir'"),
    ("", '".hidden"', "material name '.hidden'"),
])
def test_config_names_cannot_leave_the_output(tmp_path, capsys, name, material, fragment):
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE.format(name=name, material=material))
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "run", cfg, "--out", out)
    assert code == 2
    assert_one_error(err, "run", "c.toml", fragment, "cannot be used in file names")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]


@pytest.mark.parametrize("name", ["..", "a/../b", "a\\b", "", "x" * 101, "-flag"])
def test_safe_name_refuses(name):
    with pytest.raises(BTFFormatError, match="cannot be used in file names"):
        safe_name(name, "name", "where.toml")


def test_safe_name_keeps_ordinary_names():
    assert safe_name("knitted_wool-2.v1+x", "name", None) == "knitted_wool-2.v1+x"


def test_run_out_must_be_a_run_folder(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE.format(name="", material="a"))
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run_cli(capsys, "run", cfg, "--out", afile)
    assert code == 2
    assert_one_error(err, "run", "afile", "is a file, not a folder")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.md").write_text("keep")
    code, _, err = run_cli(capsys, "run", cfg, "--out", mine)
    assert code == 2
    assert_one_error(err, "run", "not a btfbench run folder")
    assert (mine / "thesis.md").read_text() == "keep"


def test_run_folder_never_mixes_two_runs(tmp_path):
    from btfbench.experiments.runner import open_run_folder

    out = tmp_path / "out"
    open_run_folder(out, "A")
    (out / "table1.csv").write_text("run A")
    (out / "cache").mkdir()
    (out / "cache" / "keep.json").write_text("{}")
    assert json.loads((out / OUTPUT_MARKER).read_text())["complete"] is False    # marked until the run ends
    open_run_folder(out, "A")                                                     # same run: resumes
    assert (out / "table1.csv").read_text() == "run A"
    open_run_folder(out, "B")                                                     # another run: starts clean
    assert not (out / "table1.csv").exists() and (out / "cache" / "keep.json").exists()
    assert json.loads((out / OUTPUT_MARKER).read_text())["identity"] == "B"


def test_a_finished_run_is_marked_complete(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE.format(name='name = "t"', material="a"))
    out = tmp_path / "out"
    from btfbench.experiments.runner import run

    run(cfg, out=out, sections=("table1",))
    marker = json.loads((out / OUTPUT_MARKER).read_text())
    assert marker["kind"] == "run" and marker["complete"] is True
    assert (out / "table1.csv").is_file() and (out / "REPORT.md").is_file()
