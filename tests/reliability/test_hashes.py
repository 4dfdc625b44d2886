"""Every command that reads data checks a native store's hashes (the data and the sidecar's metadata);
``--no-verify`` is the one way around, and a damaged store is never copied under a fresh hash."""

from __future__ import annotations

import json

import pytest

from btfbench.data.io.native import load_native

from .conftest import assert_one_error, leftovers, run_cli, tamper


@pytest.mark.parametrize("argv", [
    ["convert", "{data}", "-o", "{tmp}/copy.btfn", "--quiet"],
    ["convert", "{data}", "-o", "{tmp}/copy.npy", "--quiet"],
    ["synthesize", "{data}", "--sample", "2", "--size", "4", "--dims", "2", "--textons", "2", "-o", "{tmp}/i.npz"],
    ["render", "{data}", "--device", "cpu", "--size", "4", "-o", "{tmp}/r.png"],
    ["view", "{data}", "--out", "{tmp}/page"],
])
def test_damaged_data_is_refused_by_every_reader(tmp_path, capsys, tiny_native, argv):
    tamper(tiny_native)
    argv = [a.format(data=tiny_native, tmp=tmp_path) for a in argv]
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert_one_error(err, argv[0], "data.npy", "content hash mismatch")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.btfn"] and leftovers(tmp_path) == []


def test_convert_never_launders_damaged_data(tmp_path, capsys, tiny_native):
    tamper(tiny_native)
    copy = tmp_path / "copy.btfn"
    assert run_cli(capsys, "convert", tiny_native, "-o", copy, "--quiet")[0] == 2
    assert not copy.exists()
    code, _, err = run_cli(capsys, "convert", tiny_native, "-o", copy, "--quiet", "--no-verify")   # explicit
    assert code == 0, err
    assert run_cli(capsys, "verify", copy)[0] == 0


@pytest.mark.parametrize("edit", [
    lambda m: m.update(name="renamed"),
    lambda m: m["meta"].update(seed=123),
    lambda m: m.update(source="elsewhere"),
])
def test_verify_fails_after_the_metadata_is_edited(tiny_native, capsys, edit):
    meta_path = tiny_native / "meta.json"
    meta = json.loads(meta_path.read_text())
    assert meta["meta_hash"].startswith("sha256:")
    edit(meta)
    meta_path.write_text(json.dumps(meta))
    code, out, err = run_cli(capsys, "verify", tiny_native)
    assert code == 2 and out == ""
    assert_one_error(err, "verify", "meta.json", "metadata hash mismatch")


def test_stores_without_a_metadata_hash_stay_readable(tiny_native, capsys):
    meta_path = tiny_native / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["meta_hash"]
    meta["name"] = "edited before metadata hashes existed"
    meta_path.write_text(json.dumps(meta))
    code, out, err = run_cli(capsys, "verify", tiny_native)
    assert code == 0, err
    assert load_native(tiny_native, verify=True).name == "edited before metadata hashes existed"
