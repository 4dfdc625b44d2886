"""Shared fixtures: seeded RNG, paths to ../shared data (skipping cleanly when absent), small synthetic BTFs.

The example plugin ``examples/hsh-plugin`` is registered here by its spec, before any test module is collected,
so every test parametrized over the registry (the model contract) covers a model from outside btfbench.

The persistent jax compilation cache the CLI enables (``btfbench.cli.jaxcache``) is the test session's own folder,
shared with the CLI processes the tests start and removed afterwards, unless ``BTFBENCH_JAX_CACHE`` is set: a
run of the suite never reads executables other processes wrote into the user's ``~/.cache/btfbench/jax`` (one
such entry crashed a suite while jax loaded it).

Ctrl-C reaches the child processes the tests start: a suite started as a background job of a shell without job
control (``(python -m pytest &)``) inherits SIGINT ignored, which its children would inherit too, so the tests
that send them SIGINT (``tests/reliability/test_interrupt.py``, ``tests/cli/test_view.py``) would see a
command that never hears it.  The default handler is put back here.
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from btfbench.models.plugins import load_plugin

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BTFBENCH_SHARED", REPO.parent / "shared"))
EXAMPLE_PLUGIN = REPO / "examples" / "hsh-plugin"

if "BTFBENCH_JAX_CACHE" not in os.environ:
    os.environ["BTFBENCH_JAX_CACHE"] = tempfile.mkdtemp(prefix="btfbench-test-jax-")
    atexit.register(shutil.rmtree, os.environ["BTFBENCH_JAX_CACHE"], ignore_errors=True)

if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

sys.path.insert(0, str(EXAMPLE_PLUGIN))
load_plugin("btfbench_hsh:HSH")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def shared_data():
    """``../shared/data`` or skip."""
    data = SHARED / "data"
    if not data.is_dir():
        pytest.skip(f"shared data not available at {data}")
    return data
