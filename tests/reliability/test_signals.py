"""SIGINT/SIGTERM stop a command within a few seconds even while its main thread is inside a jitted loop (where
Python runs no signal handler); what is half-written is removed; one line, exit 130/143."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from btfbench.cli.signals import GRACE_S

from .conftest import REPO, assert_one_error, child_env, leftovers

#: A command whose main thread never returns from a jitted loop (the loop's step is 0 at run time), holding an
#: atomic writer's temporary.
CHILD = """
import sys, types
import btfbench.cli as cli

def run(args):
    import jax, jax.numpy as jnp
    from btfbench.data.files import atomic_file
    forever = jax.jit(lambda x, step: jax.lax.while_loop(lambda v: v < 2.0, lambda v: v + step, x))
    with atomic_file(sys.argv[1]) as tmp:
        tmp.write_bytes(b"half")
        forever(jnp.float32(0.0), jnp.float32(0.0)).block_until_ready()  # compiled first: JIT work is C too
        print("ready", flush=True)
        forever(jnp.float32(0.0), jnp.float32(0.0)).block_until_ready()
    return 0

cli.command_module = lambda name: types.SimpleNamespace(add_arguments=lambda p: None, run=run, USES_JAX=False)
sys.exit(cli.main(["info"]))
"""


def _signal_child(argv, tmp_path, signals, wait_for_partial: bool, settle: float):
    """Start ``argv``, wait (for an atomic writer's temporary under ``tmp_path`` when ``wait_for_partial``, then
    ``settle`` seconds), send ``signals`` 0.2 s apart; returns (exit code, stderr, seconds from the first signal
    to the exit).  The child is killed if it outlives the test."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=child_env(JAX_PLATFORMS="cpu"), cwd=REPO)
    try:
        deadline = time.monotonic() + 90
        while wait_for_partial and not leftovers(tmp_path):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the child did not start its write (exit {proc.poll()}): {proc.communicate()[1]}")
            time.sleep(0.01)
        time.sleep(settle)
        if proc.poll() is not None:
            pytest.skip(f"the command finished before the signal (exit {proc.returncode})")
        t0 = time.monotonic()
        for i, sig in enumerate(signals):
            if i:
                time.sleep(0.2)
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=GRACE_S + 20)
        return proc.returncode, err, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_a_jitted_loop(tmp_path, sig, code):
    out = tmp_path / "out.bin"
    got, err, seconds = _signal_child([sys.executable, "-c", CHILD, str(out)], tmp_path, [sig], True, 1.0)
    assert got == code, err
    assert seconds < GRACE_S + 3, seconds
    assert_one_error(err, "info", "interrupted")
    assert not out.exists() and leftovers(tmp_path) == []


def test_a_second_signal_stops_at_once(tmp_path):
    out = tmp_path / "out.bin"
    got, err, seconds = _signal_child([sys.executable, "-c", CHILD, str(out)], tmp_path,
                                      [signal.SIGINT, signal.SIGINT], True, 0.5)
    assert got == 130 and seconds < GRACE_S, (seconds, err)
    assert_one_error(err, "info", "interrupted")
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("settle", [2.0, 3.0, 4.0])  # importing, compiling or fitting (fit threads in jitted calls)
def test_sigterm_stops_a_klobe_fit_within_seconds(tmp_path, tiny_native, settle):
    """Exit 143 with the one line, never a crash of the runtime's shutdown under the fit threads."""
    out = tmp_path / "fit"
    argv = [sys.executable, "-m", "btfbench.cli", "fit", str(tiny_native), "--model", "klobe", "--lobes", "3",
            "--max-iter", "1000", "--tol", "1e-12", "-o", str(out)]
    got, err, seconds = _signal_child(argv, tmp_path, [signal.SIGTERM], False, settle)
    assert got == 143, err
    assert seconds < GRACE_S + 3, seconds
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "btfbench fit: error: interrupted"
    assert not out.exists() and leftovers(tmp_path) == []


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_of_a_dask_fit_is_one_line(tmp_path):
    """A terminal's Ctrl-C reaches every process of the group: the workers ignore it, this process closes them."""
    import os

    import numpy as np

    from btfbench.data.container import BTF
    from btfbench.data.directions import ubo2003
    from btfbench.data.io import save_native

    s = ubo2003()
    views = s.__class__(name="v3", theta=s.theta[[0, 4, 20]], phi=s.phi[[0, 4, 20]])
    data = np.random.default_rng(0).uniform(0.2, 0.8, (3, 81, 16, 16, 3)).astype(np.float32)
    store = save_native(BTF(data, views, s, name="d"), tmp_path / "d.btfn")
    out = tmp_path / "fit"
    proc = subprocess.Popen([sys.executable, "-m", "btfbench.cli", "fit", str(store), "--model", "klobe", "--lobes",
                             "3", "--max-iter", "1000", "--tol", "1e-12", "--workers", "2", "--chunk-texels", "16",
                             "-o", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=child_env(), cwd=REPO, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while not (tmp_path / "fit.parts").exists():          # the cluster is up and the tiles are being fitted
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"no tiles started (exit {proc.poll()}): {proc.communicate()[1]}")
            time.sleep(0.05)
        time.sleep(2.0)
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=GRACE_S + 30)
        seconds = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130 and seconds < GRACE_S + 3, (seconds, err)
    assert_one_error(err, "fit", "interrupted")
    assert not out.exists() and (tmp_path / "fit.parts").is_dir()         # finished tiles kept for a resume
