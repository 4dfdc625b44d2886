"""Helpers of the reliability suite: run the CLI in-process or as a real child process, small data on disk.

Every case asserts three things: the exit code (:data:`btfbench.cli.EXIT_CODES`), one error line
``btfbench <cmd>: error: ...`` on stderr without a traceback, and that nothing was left behind
(:func:`leftovers`: no hidden ``.NAME.partial-*`` / ``.NAME.old-*`` sibling, no output).
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.io import save_native

REPO = Path(__file__).resolve().parents[2]

# Hypothesis (test_fuzz.py) keeps caches under ./.hypothesis: keep them in a temporary folder instead, so that
# the suite leaves nothing in the working tree.
_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="btfbench-hypothesis-")
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, True)
try:
    from hypothesis import configuration as _hypothesis_configuration

    _hypothesis_configuration.set_hypothesis_home_dir(_HYPOTHESIS_HOME)
except ImportError:  # hypothesis missing: test_fuzz.py fails on its own import
    pass


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    """``btfbench ARGV`` in this process: (exit code, stdout, stderr); argparse errors give their SystemExit code."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_error(err: str, command: str, *fragments: str) -> None:
    """``err`` is exactly one line ``btfbench COMMAND: error: ...`` holding every fragment, no traceback."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"btfbench {command}: error: "), err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, err)


def leftovers(folder) -> list[str]:
    """Hidden temporaries of the atomic writers under ``folder`` (recursively)."""
    return sorted(p.name for p in Path(folder).rglob(".*") if ".partial-" in p.name or ".old-" in p.name)


def child_env(**extra) -> dict:
    env = dict(os.environ, BTFBENCH_JAX_CACHE="off", PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


def spawn(*argv, **popen) -> subprocess.Popen:
    """A real ``python -m btfbench.cli ARGV`` child process."""
    return subprocess.Popen([sys.executable, "-m", "btfbench.cli", *map(str, argv)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=popen.pop("env", child_env()), **popen)


@pytest.fixture
def tiny_native(tmp_path, rng):
    """A 3-view x 81-light x 2x3-texel native store."""
    s = ubo2003()
    views = s.__class__(name="ubo2003[3]", theta=s.theta[[0, 4, 20]], phi=s.phi[[0, 4, 20]])
    shade = 0.1 + 0.8 * s.vectors[:, 2]
    data = shade[None, :, None, None, None] * rng.uniform(0.3, 1.0, size=(3, 1, 2, 3, 3))
    path = tmp_path / "tiny.btfn"
    save_native(BTF(data.astype(np.float32), views, s, name="tiny"), path)
    return path


def tamper(store: Path, nbytes: int = 64) -> None:
    """Flip ``nbytes`` bytes at the end of a native store's data file (as a disk or a user might)."""
    f = store / "data.npy"
    blob = bytearray(f.read_bytes())
    for i in range(1, nbytes + 1):
        blob[-i] ^= 0xFF
    f.write_bytes(bytes(blob))
