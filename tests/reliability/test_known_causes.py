"""Failures whose cause is known are named: one line saying which file (or plugin) and what is wrong."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from .conftest import REPO, assert_one_error, child_env, run_cli


def test_an_empty_data_array_is_named(tiny_native, capsys):
    (tiny_native / "data.npy").write_bytes(b"")
    code, _, err = run_cli(capsys, "info", tiny_native)
    assert code == 2
    assert_one_error(err, "info", "data.npy", "empty file (0 bytes)")


def test_a_truncated_data_header_is_named(tiny_native, capsys):
    (tiny_native / "data.npy").write_bytes(b"\x93NUMPY\x01\x00")
    code, _, err = run_cli(capsys, "info", tiny_native)
    assert code == 2
    assert_one_error(err, "info", "data.npy")
    assert "internal error" not in err


def test_a_pickled_data_array_is_named_and_never_unpickled(tiny_native, capsys):
    np.save(tiny_native / "data.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    code, _, err = run_cli(capsys, "info", tiny_native)
    assert code == 2
    assert_one_error(err, "info", "data.npy", "pickled Python objects", "never unpickles")
    assert "allow_pickle" not in err


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in ("bad_raises", "bad_syntax", "bad_exits"):
        sys.modules.pop(name, None)


@pytest.mark.parametrize("module, source, fragment", [
    ("bad_raises", "raise RuntimeError('no GPU here')\n", "raised RuntimeError: no GPU here"),
    ("bad_syntax", "def broken(:\n", "syntax error in"),
    ("bad_exits", "import sys\nsys.exit(0)\n", "called sys.exit(0)"),
])
def test_a_broken_plugin_is_a_plugin_error(tmp_path, capsys, tiny_native, plugin_dir, module, source, fragment):
    (plugin_dir / f"{module}.py").write_text(source)
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "--plugin", f"{module}:Model", "-o",
                           tmp_path / "f", "--quiet")
    assert code == 2
    assert_one_error(err, "fit", f"plugin '{module}:Model'", fragment)
    assert not (tmp_path / "f").exists()


def test_a_config_that_is_not_utf8_is_named(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_bytes('name = "caf\u00e9"\n'.encode("latin-1"))
    code, _, err = run_cli(capsys, "run", cfg, "--out", tmp_path / "out")
    assert code == 2
    assert_one_error(err, "run", "c.toml", "not UTF-8 text (byte 11")


def test_a_sidecar_that_is_not_utf8_is_named(tiny_native, capsys):
    (tiny_native / "meta.json").write_bytes(b'{"format": "\xff"}')
    code, _, err = run_cli(capsys, "verify", tiny_native)
    assert code == 2
    assert_one_error(err, "verify")
    assert "internal error" not in err


def test_a_closed_stdout_is_named(tiny_native):
    """``btfbench info DATA >&-``: the result has nowhere to go; one line, exit 3, no traceback."""
    proc = subprocess.run(f"{sys.executable} -m btfbench.cli info {tiny_native} >&-", shell=True, cwd=REPO,
                          capture_output=False, stderr=subprocess.PIPE, text=True, env=child_env(), timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert_one_error(proc.stderr, "info", "standard output is closed")


BOOM_PLUGIN = '''from dataclasses import dataclass

from btfbench.models.ptm import PTM


@dataclass(frozen=True)
class Boom(PTM):
    id = "boom"

    def fit_chunk(self, *args, **kwargs):
        raise RuntimeError("the fit exploded")
'''


def test_a_plugin_that_raises_while_fitting_is_named(tmp_path, capsys, tiny_native, plugin_dir):
    (plugin_dir / "boom_plugin.py").write_text(BOOM_PLUGIN)
    try:
        code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "boom", "--plugin", "boom_plugin:Boom",
                               "-o", tmp_path / "f", "--quiet")
    finally:
        sys.modules.pop("boom_plugin", None)
        from btfbench.models.registry import MODELS, SPECS

        MODELS.pop("boom", None)
        SPECS.pop("boom", None)
    assert code == 1
    assert_one_error(err, "fit", "plugin model 'boom' (boom_plugin) raised RuntimeError: the fit exploded",
                     "an error in the plugin")
    assert "internal error" not in err
    assert not (tmp_path / "f").exists()
