"""``btfbench view`` (:mod:`btfbench.cli.view`): the Chromium screenshot of every model matches ``btfbench render`` of
the same frame, the static page and the server, and one clear error line for bad input.

The screenshot tests run headless Chromium (skipped, with the install command, when there is none) and compare
with ``btfbench render`` on the desktop GL context (skipped without EGL): mean |diff| of 8-bit sRGB in [0, 1]
<= 0.01 (the viewer's stated bound); on failure actual / reference / difference PNGs are written to the test's tmp folder.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.gpu.browser import find_chromium
from tests.gpu.browser_fixtures import chromium_exe, save_failure, srgb_of  # noqa: F401

FRAME = ["--scene", "sphere", "--view", "60,30", "--light", "40,120", "--size", "64"]


def _one_error_line(capsys, *needles) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("btfbench view: error: ")
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.gl
@pytest.mark.parametrize("model_id, frame", [
    ("klobe", FRAME), ("ptm", FRAME), ("lafortune", FRAME), ("pca", FRAME), ("raw", FRAME),
    ("hsh", FRAME),                                      # a plugin model: its own hook, derived the same way
    ("raw", ["--scene", "torus", "--view", "35,200", "--light", "50,30;20,300", "--size", "64"]),
    ("klobe", ["--scene", "plane", "--view", "45,100", "--light", "60,18", "--size", "8"]),
])
def test_screenshot_matches_render(tmp_path, fit_factory, gl, chromium_exe, capsys, model_id, frame):
    fit_factory(model_id, smooth=True).save(tmp_path / "fit")
    ref, shot = tmp_path / "ref.png", tmp_path / "shot.png"
    assert main(["render", str(tmp_path / "fit"), *frame, "-o", str(ref)]) == 0
    assert main(["view", str(tmp_path / "fit"), *frame, "--screenshot", str(shot)]) == 0
    assert "render target float32" in capsys.readouterr().out
    a, b = srgb_of(shot), srgb_of(ref)
    assert a.shape == b.shape
    covered = (b.max(-1) > 0).mean()
    assert covered > (0.99 if "plane" in frame else 0.2) and b[b.max(-1) > 0].mean() > 0.05
    err = np.abs(a - b).mean()
    print(f"{model_id} {frame[1]}: mean |diff| {err:.6f}")
    assert err <= 0.01, f"mean |diff| {err:.4f} ({save_failure(tmp_path, model_id, a, b)})"


@pytest.mark.gl
def test_two_fits_side_by_side_and_a_page_on_disk(tmp_path, fit_factory, gl, chromium_exe):
    for m in ("klobe", "lafortune"):
        fit_factory(m, smooth=True).save(tmp_path / m)
    fits = [str(tmp_path / "klobe"), str(tmp_path / "lafortune")]
    page, shot = tmp_path / "page", tmp_path / "pair.png"
    assert main(["view", *fits, *FRAME, "--out", str(page), "--screenshot", str(shot)]) == 0
    assert (page / "index.html").is_file() and (page / "viewer.js").is_file()
    assert sorted(p.suffix for p in (page / "data").iterdir()) == [".js"] * len(list((page / "data").iterdir()))
    pair = srgb_of(shot)
    assert pair.shape == (64, 128, 3)
    for i, m in enumerate(("klobe", "lafortune")):
        assert main(["render", fits[i], *FRAME, "-o", str(tmp_path / f"{m}.png")]) == 0
        assert np.abs(pair[:, 64 * i:64 * (i + 1)] - srgb_of(tmp_path / f"{m}.png")).mean() <= 0.01
    # the page is not replaced without --force; with it, it is (atomically: no leftovers)
    assert main(["view", *fits, "--out", str(page)]) == 2
    assert main(["view", fits[0], "--out", str(page), "--force"]) == 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".page")] == []
    manifest = (page / "data" / "manifest.js").read_text()
    assert '"label":"klobe (klobe)"' in manifest and '"label":"lafortune' not in manifest


def test_bad_input_is_one_clear_line(tmp_path, fit_factory, capsys, monkeypatch):
    fit_factory("ptm").save(tmp_path / "fit")
    fit = str(tmp_path / "fit")
    assert main(["view", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    _one_error_line(capsys, "missing: does not exist")
    assert main(["view", fit, fit, "--diff", "3", "--out", str(tmp_path / "o")]) == 2
    _one_error_line(capsys, "--diff 3: there are only 2 FIT arguments")
    assert main(["view", *[fit] * 5, "--screenshot", str(tmp_path / "s.png")]) == 2
    _one_error_line(capsys, "at most 4 fits side by side, got 5")
    with pytest.raises(SystemExit) as usage:              # argparse: the same one line, exit code 2
        main(["view", fit, "--view", "95,0", "--out", str(tmp_path / "o")])
    assert usage.value.code == 2
    _one_error_line(capsys, "theta 95 lies outside [0, 90)")
    assert main(["view", fit, "--out", fit]) == 2
    _one_error_line(capsys, "would overwrite the input")
    assert main(["view", fit, "--screenshot", str(tmp_path / "no" / "such" / "s.png")]) == 2
    _one_error_line(capsys, "does not exist")
    (tmp_path / "bad.glsl").write_text("// not a fit\n")
    assert main(["view", str(tmp_path / "bad.glsl"), "--out", str(tmp_path / "o")]) == 2
    _one_error_line(capsys, "bad.glsl")
    if find_chromium() is not None:                       # beyond the browser's canvas limits: exit code 3
        assert main(["view", fit, fit, fit, "--size", "4096", "--screenshot", str(tmp_path / "s.png")]) == 3
        _one_error_line(capsys, "the browser cannot render this frame", "canvas exceeds this browser's limit")
    monkeypatch.setenv("BTFBENCH_CHROMIUM", str(tmp_path / "no-browser"))
    assert main(["view", fit, "--screenshot", str(tmp_path / "s.png")]) == 3
    _one_error_line(capsys, "chromium not found: apt-get install -y chromium")
    assert not (tmp_path / "o").exists() and not (tmp_path / "s.png").exists()


def test_serves_the_page_on_localhost_until_ctrl_c(tmp_path, fit_factory):
    fit_factory("pca").save(tmp_path / "fit")
    proc = subprocess.Popen([sys.executable, "-m", "btfbench.cli", "view", str(tmp_path / "fit"), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline, line = time.monotonic() + 120, ""
        while time.monotonic() < deadline and "serving" not in line:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                pytest.fail(f"btfbench view exited {proc.returncode}: {proc.stderr.read()}")
        url = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert url, line
        with urllib.request.urlopen(url.group(0), timeout=10) as resp:
            page = resp.read().decode()
        assert '<script src="data/manifest.js">' in page and 'src="viewer.js"' in page
        with urllib.request.urlopen(url.group(0) + "data/manifest.js", timeout=10) as resp:
            manifest = resp.read().decode()
        blob = re.search(r'"file":"(data/[^"]+\.bin)"', manifest)
        with urllib.request.urlopen(url.group(0) + blob.group(1), timeout=10) as resp:
            assert resp.headers["Content-Type"] == "application/octet-stream" and len(resp.read()) > 0
        with pytest.raises(urllib.error.HTTPError):      # nothing but the page's folder is served
            urllib.request.urlopen(url.group(0) + "../../etc/passwd", timeout=10)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert os.path.exists(tmp_path / "fit")
