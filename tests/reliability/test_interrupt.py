"""Real signals to real child processes: Ctrl-C (SIGINT) during a write exits 130 and leaves nothing behind."""

from __future__ import annotations

import signal
import time

import pytest

from .conftest import leftovers, spawn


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
