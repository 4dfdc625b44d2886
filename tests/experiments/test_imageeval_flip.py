"""FLIP of btfbench.experiments.imageeval.flip against the flip-evaluator package, and the frame scorer against
the per-pair metrics it replaces."""

from __future__ import annotations

import flip_evaluator
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from btfbench.experiments.imageeval.flip import MAP_ATOL, FlipReference, hdr_exposures
from btfbench.experiments.imageeval.metrics import FLIP_PPD, METRICS, FrameScorer, frame_metrics

#: Per-frame metric values of the two FLIP backends: float32 rounding of a mean over at most a few thousand pixels.
METRIC_ATOL = 1e-6


def _scene(n=40, m=None, seed=0):
    """A linear HDR frame ``[n, m, 3]``: stripes, a highlight up to about 3, and a black border (no surface)."""
    m = m or n
    y, x = np.mgrid[0:n, 0:m] / max(n, m)
    rng = np.random.default_rng(seed)
    base = (0.2 + 0.15 * np.sin(2 * np.pi * 5 * x + 1.3 * y))[..., None] * np.array([1.0, 0.75, 0.5])
    spot = 3.0 * np.exp(-((x - 0.55) ** 2 + (y - 0.4) ** 2) / 0.003)[..., None]
    img = base + spot + 0.02 * rng.random((n, m, 3))
    return img


def _degraded(img, kind, seed=1):
    rng = np.random.default_rng(seed)
    if kind == "blur":
        return gaussian_filter(img, (1.0, 1.0, 0))
    if kind == "noise":
        return np.clip(img + 0.05 * rng.standard_normal(img.shape), 0, None)
    if kind == "shift":
        return np.roll(img, 3, axis=1)
    if kind == "tint":
        return img * np.array([1.1, 0.95, 0.8])
    raise AssertionError(kind)


def _package(ref, test, hdr):
    error, _, params = flip_evaluator.evaluate(np.ascontiguousarray(ref, np.float32),
                                               np.ascontiguousarray(test, np.float32), "HDR" if hdr else "LDR",
                                               applyMagma=False, computeMeanError=False,
                                               parameters={"ppd": FLIP_PPD})
    return np.asarray(error, np.float32).reshape(ref.shape[:2]), params


def _srgb(lin):
    lin = np.clip(lin, 0, 1)
    return np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055).astype(np.float32)


@pytest.mark.parametrize("hdr", [False, True], ids=["LDR", "HDR"])
@pytest.mark.parametrize("black", [0.0, 0.6], ids=["lit", "mostly-black"])
def test_flip_maps_equal_the_package_within_float32_rounding(hdr, black):
    img = _scene(40, 48)
    img[: int(black * 40)] = 0.0              # more than half black: HDR-FLIP's median floor (float32 epsilon)
    ref = img.astype(np.float32) if hdr else _srgb(img)
    flip = FlipReference(ref, hdr=hdr, ppd=FLIP_PPD)
    for kind in ("blur", "noise", "shift", "tint"):
        deg = _degraded(img, kind)
        test = deg.astype(np.float32) if hdr else _srgb(deg)
        mine = flip.error_map(test)
        theirs, params = _package(ref, test, hdr)
        assert mine.shape == theirs.shape and mine.dtype == np.float32
        assert float(np.abs(mine - theirs).max()) <= MAP_ATOL, kind
        assert abs(float(mine.mean()) - float(theirs.mean())) <= METRIC_ATOL, kind
        assert float(theirs.mean()) > 1e-3, kind                      # a real difference was measured
        if hdr:
            assert flip.exposures == (params["startExposure"], params["stopExposure"], params["numExposures"])
    assert float(np.abs(flip.error_map(ref)).max()) == 0.0            # identical images: exactly 0


def test_hdr_exposures_follow_the_reference():
    img = _scene(32).astype(np.float32)
    start, stop, count = hdr_exposures(img)
    _, params = _package(img, img, True)
    assert (start, stop, count) == (params["startExposure"], params["stopExposure"], params["numExposures"])
    assert hdr_exposures(img * 2)[0] == pytest.approx(start - 1, abs=1e-5)     # twice as bright: one stop less
    with pytest.raises(ValueError, match="maximum luminance is 0"):
        hdr_exposures(np.zeros((8, 8, 3), np.float32))


def test_frame_scorer_equals_the_package_backend_on_every_metric():
    truth = _scene(36, seed=3)
    mask = np.ones(truth.shape[:2], bool)
    mask[:, :9] = False                                                # uncovered columns do not count
    truth[~mask] = 0.0
    exposure = 0.8
    fast = FrameScorer(truth, mask, exposure, hdr=True)
    slow = FrameScorer(truth, mask, exposure, hdr=True, backend="flip-evaluator")
    for kind in ("blur", "noise", "shift", "tint"):
        test = _degraded(truth, kind)
        test[~mask] = 0.0
        (a, amap), (b, bmap) = fast.score(test), slow.score(test)
        for metric in METRICS:
            assert a[metric] == pytest.approx(b[metric], abs=METRIC_ATOL), (kind, metric)
        assert float(np.abs(amap - bmap).max()) <= MAP_ATOL
        one, _ = frame_metrics(truth, test, mask, exposure, hdr=True)
        assert one == a                                                # the one-pair function is the scorer


def test_overflowing_test_pixels_clamp_as_in_the_package():
    ref = _scene(24).astype(np.float32)
    test = ref.copy()
    test[5, 5] = np.finfo(np.float32).max                       # exposed to inf: ACES gives NaN, clamped to 0
    test[10, 10, 1] = 1e30
    mine = FlipReference(ref, hdr=True, ppd=FLIP_PPD).error_map(test)
    theirs, _ = _package(ref, test, True)
    assert np.isfinite(mine).all() and float(np.abs(mine - theirs).max()) <= MAP_ATOL


def test_black_truth_has_no_hdr_flip_and_no_exposure_range():
    truth = np.zeros((16, 16, 3))
    test = np.full((16, 16, 3), 0.2)
    values, fmap = FrameScorer(truth, np.ones((16, 16), bool), 1.0, hdr=True).score(test)
    assert np.isnan(values["flip_hdr"]) and values["flip"] > 0 and fmap.shape == (16, 16)


def test_unknown_backend_and_shape_mismatch_are_refused():
    with pytest.raises(ValueError, match="unknown FLIP backend"):
        FrameScorer(np.zeros((8, 8, 3)), np.ones((8, 8), bool), 1.0, backend="gpu")
    with pytest.raises(ValueError, match="differs from the reference"):
        FlipReference(np.zeros((8, 8, 3))).error_map(np.zeros((8, 9, 3)))


def test_metric_threads_do_not_change_the_values(monkeypatch):
    import importlib

    from btfbench.data.synthetic import generate
    from btfbench.experiments.imageeval import evaluate
    from btfbench.gpu.render import raw_fit_from_btf

    module = importlib.import_module("btfbench.experiments.imageeval.evaluate")
    btf = generate("flat", 8, seed=0)
    fits = [raw_fit_from_btf(btf)]
    tables = []
    for threads in (1, 2):
        monkeypatch.setattr(module, "METRIC_THREADS", threads)
        result = evaluate(btf, fits, frames=4, size=16, device="cpu")
        tables.append(result.per_frame)
    assert tables[0].equals(tables[1]) and len(tables[0]) == 4
