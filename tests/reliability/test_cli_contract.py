"""The error contract of :func:`btfbench.cli.main`: one line, an exit code per class, tracebacks only with --debug."""

from __future__ import annotations

import errno
import types

import pytest

import btfbench.cli as cli
from btfbench.cli import EXIT_CODES, exit_code_for
from btfbench.data.errors import BTFFormatError

from .conftest import assert_one_error, run_cli


@pytest.mark.parametrize("exc, code", [
    (BTFFormatError("/x", "bad"), 2), (ValueError("bad"), 2), (TypeError("bad"), 1),
    (FileExistsError("x"), 2), (FileNotFoundError("x"), 2),
    (PermissionError(errno.EACCES, "Permission denied", "/x"), 3), (OSError(errno.ENOSPC, "No space", "/x"), 3),
    (NotADirectoryError(errno.ENOTDIR, "Not a directory", "/x"), 3), (MemoryError(), 3),
    (KeyboardInterrupt(), 130), (cli.Terminated(), 143), (RuntimeError("bug"), 1), (KeyError("k"), 1),
])
def test_exit_code_classes(exc, code):
    assert exit_code_for(exc) == code


def test_exit_codes_are_documented():
    text = cli.__doc__
    for code in (EXIT_CODES["internal"], EXIT_CODES["usage"], EXIT_CODES["io"], EXIT_CODES["interrupted"]):
        assert f"\n{code} " in text


def _fake(monkeypatch, error):
    def run(args):
        raise error

    fake = types.SimpleNamespace(add_arguments=lambda p: None, run=run, USES_JAX=False)
    monkeypatch.setattr(cli, "command_module", lambda name: fake)


@pytest.mark.parametrize("error, code, fragment", [
    (OSError(errno.ENOSPC, "No space left on device", "/data/out"), 3, "/data/out: No space left on device"),
    (PermissionError(errno.EACCES, "Permission denied", "/ro/out"), 3, "/ro/out: Permission denied"),
    (MemoryError(), 3, "out of memory"),
    (RuntimeError("boom\nsecond line"), 1, "internal error: RuntimeError: boom second line"),
    (BTFFormatError("/d/meta.json", "unparsable"), 2, "/d/meta.json: unparsable"),
])
def test_one_line_per_error_class(monkeypatch, capsys, error, code, fragment):
    _fake(monkeypatch, error)
    got, out, err = run_cli(capsys, "info")
    assert got == code
    assert_one_error(err, "info", fragment)


def test_keyboard_interrupt_exits_130(monkeypatch, capsys):
    _fake(monkeypatch, KeyboardInterrupt())
    code, _, err = run_cli(capsys, "info")
    assert code == 130
    assert_one_error(err, "info", "interrupted")


@pytest.mark.parametrize("argv", [["--debug", "info"], ["info", "--debug"]])
def test_debug_flag_anywhere_prints_the_traceback(monkeypatch, capsys, argv):
    _fake(monkeypatch, RuntimeError("boom"))
    code, _, err = run_cli(capsys, *argv)
    assert code == 1
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("btfbench info: error: internal error")


def test_usage_errors_are_one_line(capsys):
    code, _, err = run_cli(capsys, "fit", "data")                     # --model and -o missing
    assert code == 2
    assert_one_error(err, "fit", "required")


def test_unwritable_home_disables_the_jax_cache(tmp_path, monkeypatch):
    from btfbench.cli import jaxcache

    home = tmp_path / "home-is-a-file"
    home.write_text("")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("BTFBENCH_JAX_CACHE", raising=False)
    monkeypatch.setattr(jaxcache, "_enabled", None)
    assert jaxcache.enable_compilation_cache() is None               # no cache, no exception
    assert jaxcache.enable_compilation_cache(str(home / "jax")) is None


def test_unwritable_home_command_still_runs(tmp_path, monkeypatch, capsys, tiny_native):
    home = tmp_path / "home-is-a-file"
    home.write_text("")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("BTFBENCH_JAX_CACHE", raising=False)
    from btfbench.cli import jaxcache

    monkeypatch.setattr(jaxcache, "_enabled", None)
    code, out, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", tmp_path / "f", "--quiet")
    assert code == 0, err
    assert (tmp_path / "f").is_dir()


def test_a_closed_stdout_pipe_exits_quietly():
    """``btfbench ... | head``: the reader goes away; no traceback, no 'Exception ignored', exit 141."""
    import subprocess
    import sys

    child = ("import sys, types, btfbench.cli as c\n"
             "fake = types.SimpleNamespace(add_arguments=lambda p: None, USES_JAX=False,\n"
             "                             run=lambda a: print('x' * 1_000_000))\n"
             "c.command_module = lambda name: fake\n"
             "sys.exit(c.main(['info']))\n")
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the child writes
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == EXIT_CODES["broken_pipe"], err
    assert b"Traceback" not in err and b"Exception ignored" not in err
