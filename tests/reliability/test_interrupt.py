"""Real signals to real child processes: Ctrl-C (SIGINT) during a write exits 130 and leaves nothing behind."""

from __future__ import annotations

import signal
import time

import pytest

from .conftest import leftovers, run_cli, spawn


def _signal_during_write(tmp_path, sig) -> tuple[int, str]:
    out = tmp_path / "g.btfn"
    proc = spawn("generate", "flat", "--texels", "48", "-o", out, "--quiet")
    deadline = time.monotonic() + 60
    try:
        while not leftovers(tmp_path):                    # wait until the writer's temporary exists
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"no partial output seen (exit {proc.poll()}): {proc.communicate()[1]}")
            time.sleep(0.005)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists() and leftovers(tmp_path) == []
    return proc.returncode, err


def test_sigint_during_generate_exits_130_without_partial_output(tmp_path):
    code, err = _signal_during_write(tmp_path, signal.SIGINT)
    assert code == 130
    assert err.strip().splitlines() == ["btfbench generate: error: interrupted"]


def test_sigterm_during_generate_exits_143_without_partial_output(tmp_path):
    code, err = _signal_during_write(tmp_path, signal.SIGTERM)
    assert code == 143 and "Traceback" not in err


def test_ctrl_c_between_a_writers_temporary_and_its_with_block_leaves_nothing(tmp_path, capsys, monkeypatch):
    """The signal can land after the native writer made its temporary folder and before ``with`` runs its
    cleanup: the command's own exit path removes what is left."""
    from btfbench.data.io import native

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(native, "content_hasher", interrupted)
    out = tmp_path / "g.btfn"
    code, _, err = run_cli(capsys, "generate", "flat", "--texels", "8", "-o", str(out), "--quiet")
    assert code == 130 and err.strip().splitlines() == ["btfbench generate: error: interrupted"]
    assert not out.exists() and leftovers(tmp_path) == []


def test_a_temporary_left_by_a_failing_command_is_removed(tmp_path, capsys, monkeypatch):
    """Any error exit removes the atomic writers' temporaries that no ``with`` block cleaned up."""
    from btfbench.data import files
    from btfbench.data.io import native

    def failing(*args, **kwargs):
        files.tmp_sibling(tmp_path / "g.btfn").mkdir()  # a temporary whose writer never got to clean up
        raise OSError(5, "input/output error")

    monkeypatch.setattr(native, "content_hasher", failing)
    code, _, err = run_cli(capsys, "generate", "flat", "--texels", "8", "-o", str(tmp_path / "g.btfn"), "--quiet")
    assert code != 0 and "input/output error" in err
    assert leftovers(tmp_path) == []
