"""Shared fixtures: seeded RNG, paths to ../shared data (skipping cleanly when absent), small synthetic BTFs."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BTFBENCH_SHARED", REPO.parent / "shared"))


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
