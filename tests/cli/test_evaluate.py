"""``btfbench evaluate`` and ``btfbench leaderboard`` through :func:`btfbench.cli.main`, bad inputs included."""

from __future__ import annotations

import json

import pytest

from btfbench.cli import main
from btfbench.data.io import save_native
from btfbench.data.synthetic import generate


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """Two tiny clean synthetic native stores and a raw fit of the second (a fit of another BTF)."""
    root = tmp_path_factory.mktemp("evaluate")
    flat = save_native(generate("flat", 8, seed=0), root / "flat")
    other = save_native(generate("flat", 8, seed=1), root / "other")
    assert main(["fit", str(other), "--model", "ptm", "-o", str(root / "other.fit"), "--quiet"]) == 0
    return root, flat, other, root / "other.fit"


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_evaluate_data_as_raw_fit_writes_out_folder_then_leaderboard(stores, tmp_path, capsys):
    root, flat, _, _ = stores
    out = tmp_path / "eval"
    assert main(["evaluate", str(flat), str(flat), "--frames", "2", "--size", "12", "--device", "cpu",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "btfbench-eval/1" in text and "\nraw " in text
    for name in ("frames.json", "metrics.csv", "metrics.json", "summary.csv", "summary.json"):
        assert (out / name).is_file(), name
    assert (out / "frames" / "frame01-raw-flip.npy").is_file() and (out / "frames" / "frame00-truth.png").is_file()
    assert main(["evaluate", str(flat), str(flat), "--frames", "2", "--size", "12", "--device", "cpu",
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["info"]["protocol"] == "btfbench-eval/1" and summary["summary"][0]["model"] == "raw"
    board = tmp_path / "board.md"
    assert main(["leaderboard", str(out), "--out", str(board)]) == 0
    assert "| raw |" in board.read_text()
    html = tmp_path / "board.html"
    assert main(["leaderboard", str(next((out / "results").glob("*.json"))), "--out", str(html)]) == 0
    assert html.read_text().startswith("<!DOCTYPE html>")


def test_evaluate_refuses_a_fit_of_another_btf(stores, tmp_path, capsys):
    _, flat, _, other_fit = stores
    out = tmp_path / "eval"
    assert main(["evaluate", str(flat), str(other_fit), "--frames", "2", "--size", "8", "--device", "cpu",
                 "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert str(other_fit) in line and "another BTF" in line
    assert not out.exists() and not list(tmp_path.iterdir())


def test_evaluate_refuses_another_data_source_as_raw_fit(stores, tmp_path, capsys):
    _, flat, other, _ = stores
    assert main(["evaluate", str(flat), str(other), "--frames", "1", "--size", "8", "--device", "cpu",
                 "--out", str(tmp_path / "eval")]) == 2
    assert "another data source" in _one_error_line(capsys)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("flag", ["--size", "--frames"])
def test_evaluate_refuses_zero(stores, tmp_path, capsys, flag):
    _, flat, _, _ = stores
    with pytest.raises(SystemExit) as exc:         # argparse refuses it before the handler runs
        main(["evaluate", str(flat), str(flat), flag, "0", "--out", str(tmp_path / "eval")])
    assert exc.value.code == 2
    line = _one_error_line(capsys)
    assert flag in line and "0" in line
    assert not list(tmp_path.iterdir())


def test_leaderboard_refuses_another_protocol_version(stores, tmp_path, capsys):
    _, flat, _, _ = stores
    out = tmp_path / "eval"
    assert main(["evaluate", str(flat), str(flat), "--frames", "1", "--size", "8", "--device", "cpu",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    src = next((out / "results").glob("*.json"))
    record = json.loads(src.read_text())
    record["protocol"] = "btfbench-eval/0"
    old = tmp_path / "old.json"
    old.write_text(json.dumps(record))
    board = tmp_path / "board.md"
    assert main(["leaderboard", str(old), "--out", str(board)]) == 2
    line = _one_error_line(capsys)
    assert str(old) in line and "btfbench-eval/0" in line
    assert main(["leaderboard", str(src), str(old), "--out", str(board)]) == 2
    assert "different protocol versions" in _one_error_line(capsys)
    assert not board.exists()


def test_evaluate_force_replaces_its_own_folder_only(stores, tmp_path, capsys):
    _, flat, _, _ = stores
    out = tmp_path / "eval"
    args = ["evaluate", str(flat), str(flat), "--frames", "1", "--size", "8", "--device", "cpu", "--out", str(out)]
    assert main(args) == 0
    assert main(args) == 2 and "already exists" in _one_error_line(capsys)
    assert main(args + ["--force"]) == 0
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    capsys.readouterr()
    assert main(args[:-1] + [str(foreign), "--force"]) == 2
    assert "--force replaces only" in _one_error_line(capsys) and (foreign / "notes.txt").read_text() == "keep"


def test_measured_data_raw_from_training_views_and_fits_that_saw_heldout_samples_refused(tmp_path, capsys):
    store = save_native(generate("klobe", 8, seed=0), tmp_path / "klobe")    # per-view material: measured truth
    assert main(["fit", str(store), "--model", "ptm", "-o", str(tmp_path / "full.fit"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(store), str(store), "--frames", "2", "--size", "8", "--device", "cpu",
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["info"]["data"]["truth"] == "measured" and summary["summary"][0]["flip_mean"] > 0
    assert main(["evaluate", str(store), str(tmp_path / "full.fit"), "--frames", "2", "--size", "8",
                 "--device", "cpu", "--out", str(tmp_path / "eval")]) == 2
    assert "held-out" in _one_error_line(capsys) and not (tmp_path / "eval").exists()
