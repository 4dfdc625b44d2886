"""Image metrics of one rendered frame against its truth, over the pixels the surface covers.

Every metric takes the linear truth and test frames ``[S, S, 3]`` (float, linear Rec.709 RGB), the coverage
mask ``[S, S]`` and the material's exposure (:func:`btfbench.experiments.imageeval.protocol.exposure_of`):

``flip``        LDR-FLIP (``flip-evaluator``, Andersson et al. 2020) of the tone-mapped sRGB frames
                (:func:`~btfbench.experiments.imageeval.protocol.tone_map`), 67 pixels per degree (the
                package's default viewing condition), mean of the error map over the covered pixels; 0 = identical,
                1 = maximal.
``flip_hdr``    HDR-FLIP of the exposure-scaled linear frames (the package's exposure range, computed from the
                truth, ACES tone mapper), the same mean; only where the data are HDR (else NaN).
``ssim``        SSIM (scikit-image ``structural_similarity``, 7 x 7 uniform window, data range 1, K1 0.01,
                K2 0.03) of the sRGB-encoded luminance ``srgb_encode(clip(exposure Y, 0, 1))``, mean of its map over
                the covered pixels; 1 = identical.  Frames smaller than 7 pixels use the largest odd window that fits;
                below 3 pixels it is NaN.
``psnr``        ``10 log10(1 / MSE)`` dB of the tone-mapped sRGB values over the covered pixels and 3 channels;
                ``inf`` for identical frames.
``abs_dy``      mean ``|Y_test - Y_truth|`` of the linear luminance (data units, 1.0 = white, no exposure).
``delta_e2000`` mean CIE Delta E 2000 (:func:`btfbench.data.colour.delta_e2000`, colour-science's formula) of
                the exposure-scaled linear colours clipped to [0, 1].
"""

from __future__ import annotations

import numpy as np

from btfbench.data.colour import delta_e2000, luminance, srgb_encode
from btfbench.experiments.imageeval.protocol import tone_map

__all__ = ["METRICS", "LOWER_IS_BETTER", "frame_metrics", "flip_map", "FLIP_PPD"]

#: Metric names in table order.
METRICS = ("flip", "flip_hdr", "ssim", "psnr", "abs_dy", "delta_e2000")
#: Metrics for which a smaller value is better (``ssim`` and ``psnr``: larger is better).
LOWER_IS_BETTER = {"flip": True, "flip_hdr": True, "ssim": False, "psnr": False, "abs_dy": True,
                   "delta_e2000": True}
#: FLIP's viewing condition, pixels per degree of visual angle (the package default, about 67).
FLIP_PPD = 67.02064514160156
#: OpenMP threads of FLIP (``flip-evaluator``) unless ``OMP_NUM_THREADS`` says otherwise: its default team spins
#: against the renderer's and jax's threads on a busy machine.  On a loaded 2-core machine one 64^2 LDR-FLIP took
#: 0.115 s with 2 threads and 0.017 s with 1; ``btfbench evaluate`` of 5 fits on 12 frames of 64^2 spent 115 s in
#: its metrics with 2 threads and 18 s with 1 (``info["timings"]["metrics_s"]``).
FLIP_THREADS = 1


def _flip_threads():
    """The thread limit FLIP runs under (a context manager)."""
    import contextlib
    import os

    if os.environ.get("OMP_NUM_THREADS"):
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=FLIP_THREADS, user_api="openmp")


def flip_map(reference, test, hdr: bool = False, exposure: float = 1.0) -> np.ndarray:
    """FLIP error map ``[S, S]`` float32 in [0, 1].  ``hdr=False``: LDR-FLIP of the tone-mapped frames;
    ``hdr=True``: HDR-FLIP of ``exposure * linear`` (non-negative)."""
    import flip_evaluator

    if hdr:
        ref = np.clip(np.nan_to_num(np.asarray(reference, np.float32) * exposure), 0, None)
        tst = np.clip(np.nan_to_num(np.asarray(test, np.float32) * exposure), 0, None)
        mode = "HDR"
    else:
        ref, tst, mode = tone_map(reference, exposure), tone_map(test, exposure), "LDR"
    with _flip_threads():
        error, _mean, _params = flip_evaluator.evaluate(np.ascontiguousarray(ref, np.float32),
                                                        np.ascontiguousarray(tst, np.float32), mode,
                                                        applyMagma=False, computeMeanError=False,
                                                        parameters={"ppd": FLIP_PPD})
    return np.asarray(error, np.float32).reshape(np.shape(reference)[:2])


def _ssim(truth_y, test_y, mask) -> float:
    from skimage.metrics import structural_similarity

    side = min(truth_y.shape)
    win = min(7, side if side % 2 else side - 1)
    if win < 3 or not mask.any():
        return float("nan")
    _, full = structural_similarity(truth_y, test_y, win_size=win, data_range=1.0, full=True)
    return float(full[mask].mean())


def frame_metrics(truth, test, mask, exposure: float, hdr: bool = False) -> tuple[dict, np.ndarray]:
    """``(metrics, flip map [S, S])`` of ``test`` against ``truth`` (see the module docstring for each metric);
    every metric is NaN when no pixel is covered."""
    truth = np.asarray(truth, np.float64)
    test = np.nan_to_num(np.asarray(test, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mask = np.asarray(mask, bool)
    fmap = flip_map(truth, test, hdr=False, exposure=exposure)
    if not mask.any():
        return {name: float("nan") for name in METRICS}, fmap
    out = {"flip": float(fmap[mask].mean())}
    out["flip_hdr"] = float(flip_map(truth, test, hdr=True, exposure=exposure)[mask].mean()) if hdr else float("nan")
    y_truth, y_test = luminance(truth).astype(np.float64), luminance(test).astype(np.float64)
    enc = lambda y: np.asarray(srgb_encode(np.clip(y * exposure, 0.0, 1.0)), np.float64)  # noqa: E731
    out["ssim"] = _ssim(enc(y_truth), enc(y_test), mask)
    mse = float(np.mean((tone_map(truth, exposure)[mask].astype(np.float64)
                         - tone_map(test, exposure)[mask].astype(np.float64)) ** 2))
    out["psnr"] = float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))
    out["abs_dy"] = float(np.abs(y_test - y_truth)[mask].mean())
    clip = lambda a: np.clip(a[mask] * exposure, 0.0, 1.0).astype(np.float32)  # noqa: E731
    out["delta_e2000"] = float(np.mean(delta_e2000(clip(truth), clip(test))))
    return out, fmap
