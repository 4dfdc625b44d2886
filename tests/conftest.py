"""Shared fixtures: seeded RNG, paths to ../shared data (skipping cleanly when absent), small synthetic BTFs.

The example plugin ``examples/hsh-plugin`` is registered here by its spec, before any test module is collected,
so every test parametrized over the registry (the model contract) covers a model from outside btfbench.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from btfbench.models.plugins import load_plugin

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BTFBENCH_SHARED", REPO.parent / "shared"))
EXAMPLE_PLUGIN = REPO / "examples" / "hsh-plugin"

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
