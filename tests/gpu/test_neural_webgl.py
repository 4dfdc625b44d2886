"""The neural hook in the browser viewer: the WebGL2 page (its GLSL ES variant, derived from the same hook with
the decoder written out as literals, or with the texture loops) draws the frame ``btfbench render`` draws.

Headless Chromium (skipped, with the install command, when there is none) against the desktop GL context
(skipped without EGL); 8-bit sRGB in [0, 1], mean |diff| <= 0.01, the viewer's stated bound
(``tests/cli/test_view.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.gpu.packing import pack_fit
from btfbench.models import neural_glsl
from tests.gpu.browser_fixtures import chromium_exe, save_failure, srgb_of  # noqa: F401

FRAME = ["--scene", "sphere", "--view", "60,30", "--light", "40,120;20,300", "--size", "48"]


@pytest.mark.gl
@pytest.mark.parametrize("path", ["written", "loops"])
def test_the_page_draws_the_desktop_frame(tmp_path, fit_factory, gl, chromium_exe, monkeypatch, path):
    if path == "loops":
        monkeypatch.setattr(neural_glsl, "MAX_WRITTEN_WEIGHTS", 0)
    fit = fit_factory("neural", smooth=True)
    assert ("NN_DECODE" in pack_fit(fit).defines) == (path == "written")
    fit.save(tmp_path / "fit")
    ref, shot = tmp_path / "ref.png", tmp_path / "shot.png"
    assert main(["render", str(tmp_path / "fit"), *FRAME, "-o", str(ref)]) == 0
    assert main(["view", str(tmp_path / "fit"), *FRAME, "--screenshot", str(shot)]) == 0
    a, b = srgb_of(shot), srgb_of(ref)
    assert a.shape == b.shape and (b.max(-1) > 0).mean() > 0.2 and b[b.max(-1) > 0].mean() > 0.05
    err = np.abs(a - b).mean()
    assert err <= 0.01, f"mean |diff| {err:.4f} ({save_failure(tmp_path, path, a, b)})"
