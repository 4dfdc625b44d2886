"""Image metrics of one rendered frame against its truth, over the pixels the surface covers.

Every metric takes the linear truth and test frames ``[S, S, 3]`` (float, linear Rec.709 RGB), the coverage
mask ``[S, S]`` and the material's exposure (:func:`btfbench.experiments.imageeval.protocol.exposure_of`):

``flip``        LDR-FLIP (``flip-evaluator``, Andersson et al. 2020) of the tone-mapped sRGB frames
                (:func:`~btfbench.experiments.imageeval.protocol.tone_map`), 67 pixels per degree (the
                package's default viewing condition), mean of the error map over the covered pixels; 0 = identical,
                1 = maximal.
``flip_hdr``    HDR-FLIP of the exposure-scaled linear frames (the package's exposure range, computed from the
                truth, ACES tone mapper), the same mean; only where the data are HDR (else NaN; NaN also for a
                black truth frame, which has no exposure range).

Both FLIP maps are the package's, computed by :mod:`btfbench.experiments.imageeval.flip` (the package's algorithm
in numpy, each truth frame's half once for every model and exposure; equal within float32 rounding) unless a
``backend="flip-evaluator"`` asks for the package itself.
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

import contextlib
import os

import numpy as np
from threadpoolctl import threadpool_limits

from btfbench.data.colour import delta_e2000, luminance, srgb_encode
from btfbench.experiments.imageeval.flip import FlipReference
from btfbench.experiments.imageeval.protocol import tone_map

# flip_evaluator (only the "flip-evaluator" backend) and skimage (only ssim) are imported inside the functions
# that use them: `import btfbench.experiments.imageeval.metrics` loads neither.

__all__ = ["METRICS", "LOWER_IS_BETTER", "frame_metrics", "FrameScorer", "flip_map", "FLIP_PPD", "FLIP_BACKENDS"]

#: Metric names in table order.
METRICS = ("flip", "flip_hdr", "ssim", "psnr", "abs_dy", "delta_e2000")
#: Metrics for which a smaller value is better (``ssim`` and ``psnr``: larger is better).
LOWER_IS_BETTER = {"flip": True, "flip_hdr": True, "ssim": False, "psnr": False, "abs_dy": True,
                   "delta_e2000": True}
#: FLIP's viewing condition, pixels per degree of visual angle (the package default, about 67).
FLIP_PPD = 67.02064514160156
#: How the FLIP maps are computed: ``"btfbench"`` (:mod:`btfbench.experiments.imageeval.flip`, the package's
#: algorithm with each truth frame's half done once for every model and exposure) or ``"flip-evaluator"`` (the
#: package itself, one call per pair).  Both give the same maps within float32 rounding
#: (:data:`btfbench.experiments.imageeval.flip.MAP_ATOL` per pixel; ``tests/experiments/test_imageeval_flip.py``).
FLIP_BACKENDS = ("btfbench", "flip-evaluator")
#: OpenMP threads of the ``flip-evaluator`` backend unless ``OMP_NUM_THREADS`` says otherwise: its default team
#: spins against the renderer's and jax's threads on a busy machine.
FLIP_THREADS = 1


def _flip_threads():
    """The thread limit the ``flip-evaluator`` backend runs under (a context manager)."""
    if os.environ.get("OMP_NUM_THREADS"):
        return contextlib.nullcontext()
    return threadpool_limits(limits=FLIP_THREADS, user_api="openmp")


def _flip_input(rgb, hdr: bool, exposure: float) -> np.ndarray:
    """The float32 ``[S, S, 3]`` image FLIP compares: tone-mapped sRGB (LDR) or ``exposure * linear`` >= 0 (HDR)."""
    if hdr:
        return np.ascontiguousarray(np.clip(np.nan_to_num(np.asarray(rgb, np.float32) * exposure), 0, None),
                                    np.float32)
    return np.ascontiguousarray(tone_map(rgb, exposure), np.float32)


def _check_backend(backend: str) -> None:
    if backend not in FLIP_BACKENDS:
        raise ValueError(f"unknown FLIP backend {backend!r}; use one of {', '.join(FLIP_BACKENDS)}")


def flip_map(reference, test, hdr: bool = False, exposure: float = 1.0, backend: str = "btfbench") -> np.ndarray:
    """FLIP error map ``[S, S]`` float32 in [0, 1].  ``hdr=False``: LDR-FLIP of the tone-mapped frames;
    ``hdr=True``: HDR-FLIP of ``exposure * linear`` (non-negative).  ``backend``: :data:`FLIP_BACKENDS`."""
    _check_backend(backend)
    ref, tst = _flip_input(reference, hdr, exposure), _flip_input(test, hdr, exposure)
    if backend == "btfbench":
        return FlipReference(ref, hdr=hdr, ppd=FLIP_PPD).error_map(tst)
    import flip_evaluator

    with _flip_threads():
        error, _mean, _params = flip_evaluator.evaluate(ref, tst, "HDR" if hdr else "LDR", applyMagma=False,
                                                        computeMeanError=False, parameters={"ppd": FLIP_PPD})
    return np.asarray(error, np.float32).reshape(np.shape(reference)[:2])


def _ssim_window(shape) -> int:
    side = min(shape)
    return min(7, side if side % 2 else side - 1)


class FrameScorer:
    """Scores any number of test frames against one truth frame; the truth's side of every metric (its tone
    mapping, luminance and FLIP filters, HDR-FLIP's exposures) is computed once.

    ``truth``: linear ``[S, S, 3]``; ``mask``: covered pixels ``[S, S]``; ``exposure``: the material's;
    ``hdr``: also HDR-FLIP; ``backend``: :data:`FLIP_BACKENDS`.  :meth:`score` gives what :func:`frame_metrics`
    gives.
    """

    def __init__(self, truth, mask, exposure: float, hdr: bool = False, backend: str = "btfbench"):
        _check_backend(backend)
        self.truth = np.asarray(truth, np.float64)
        self.mask = np.asarray(mask, bool)
        self.exposure, self.hdr, self.backend = float(exposure), bool(hdr), backend
        self.covered = bool(self.mask.any())
        self._ldr_truth = _flip_input(self.truth, False, self.exposure)
        self._tone = self._ldr_truth.astype(np.float64)[self.mask]
        self._y = luminance(self.truth).astype(np.float64)
        self._enc_y = self._encode(self._y)
        self._clip = self._clipped(self.truth)
        self._flip = self._flip_hdr = None
        if backend == "btfbench":
            self._flip = FlipReference(self._ldr_truth, hdr=False, ppd=FLIP_PPD)
            hdr_truth = _flip_input(self.truth, True, self.exposure)
            if self.hdr and self.covered and float(hdr_truth.max()) > 0:
                self._flip_hdr = FlipReference(hdr_truth, hdr=True, ppd=FLIP_PPD)

    def _encode(self, y):
        return np.asarray(srgb_encode(np.clip(y * self.exposure, 0.0, 1.0)), np.float64)

    def _clipped(self, rgb):
        return np.clip(rgb[self.mask] * self.exposure, 0.0, 1.0).astype(np.float32)

    def _flip_of(self, test, hdr: bool) -> np.ndarray:
        if self.backend == "flip-evaluator":
            return flip_map(self.truth, test, hdr=hdr, exposure=self.exposure, backend=self.backend)
        ref = self._flip_hdr if hdr else self._flip
        return ref.error_map(_flip_input(test, hdr, self.exposure))

    def score(self, test) -> tuple[dict, np.ndarray]:
        """``(metrics, LDR-FLIP map [S, S])`` of ``test`` (linear ``[S, S, 3]``; NaN and infinities count as 0)."""
        test = np.nan_to_num(np.asarray(test, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        if test.shape != self.truth.shape:
            raise ValueError(f"a frame of shape {test.shape}, its truth has {self.truth.shape}")
        fmap = self._flip_of(test, hdr=False)
        mask = self.mask
        if not self.covered:
            return {name: float("nan") for name in METRICS}, fmap
        out = {"flip": float(fmap[mask].mean())}
        out["flip_hdr"] = float("nan")
        if self.hdr and (self.backend == "flip-evaluator" or self._flip_hdr is not None):
            out["flip_hdr"] = float(self._flip_of(test, hdr=True)[mask].mean())
        y_test = luminance(test).astype(np.float64)
        out["ssim"] = _ssim(self._enc_y, self._encode(y_test), mask)
        mse = float(np.mean((self._tone - tone_map(test, self.exposure)[mask].astype(np.float64)) ** 2))
        out["psnr"] = float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))
        out["abs_dy"] = float(np.abs(y_test - self._y)[mask].mean())
        out["delta_e2000"] = float(np.mean(delta_e2000(self._clip, self._clipped(test))))
        return out, fmap


def _ssim(truth_y, test_y, mask) -> float:
    from skimage.metrics import structural_similarity

    win = _ssim_window(truth_y.shape)
    if win < 3 or not mask.any():
        return float("nan")
    _, full = structural_similarity(truth_y, test_y, win_size=win, data_range=1.0, full=True)
    return float(full[mask].mean())


def frame_metrics(truth, test, mask, exposure: float, hdr: bool = False,
                  backend: str = "btfbench") -> tuple[dict, np.ndarray]:
    """``(metrics, flip map [S, S])`` of ``test`` against ``truth`` (see the module docstring for each metric);
    every metric is NaN when no pixel is covered.  Scoring many frames against one truth:
    :class:`FrameScorer`."""
    return FrameScorer(truth, mask, exposure, hdr=hdr, backend=backend).score(test)
