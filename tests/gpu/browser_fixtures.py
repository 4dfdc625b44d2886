"""Fixtures of the browser-viewer tests (``tests/gpu/test_webgl.py``, ``tests/cli/test_view.py``): Chromium, skipping
cleanly with the install command when there is none, and image helpers."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from btfbench.gpu.browser import INSTALL_HINT, Chromium, find_chromium


@pytest.fixture(scope="session")
def chromium_exe():
    """The Chromium executable, or skip: ``chromium not found: apt-get install -y chromium ...``."""
    exe = find_chromium()
    if exe is None:
        pytest.skip(f"chromium not found: {INSTALL_HINT}")
    return exe


@pytest.fixture(scope="session")
def chromium(chromium_exe):
    """One headless Chromium for the session's tests (each test opens its own tab)."""
    with Chromium(chromium_exe) as browser:
        yield browser


def srgb_of(png) -> np.ndarray:
    """An 8-bit PNG (bytes or a path) as sRGB ``[H, W, 3]`` floats in [0, 1]."""
    src = io.BytesIO(png) if isinstance(png, (bytes, bytearray)) else png
    with Image.open(src) as img:
        return np.asarray(img.convert("RGB"), np.float64) / 255.0


def save_failure(tmp_path, name: str, actual: np.ndarray, reference: np.ndarray) -> str:
    """Write actual / reference / difference PNGs next to the test output; the folder, for the message."""
    for tag, img in (("actual", actual), ("reference", reference),
                     ("difference", np.clip(np.abs(actual - reference) * 4.0, 0.0, 1.0))):
        Image.fromarray(np.round(img * 255.0).astype(np.uint8)).save(tmp_path / f"{name}-{tag}.png")
    return str(tmp_path)
