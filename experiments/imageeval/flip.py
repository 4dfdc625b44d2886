"""FLIP (Andersson et al. 2020) of one reference frame against many test frames, the reference's half done once.

The protocol's FLIP is the ``flip-evaluator`` package's (LDR-FLIP and HDR-FLIP, CPU implementation, version 1.6 or
later).  That package evaluates one (reference, test) pair per call, so scoring every model of a material against
the same truth frame filters the truth again for every model, and HDR-FLIP does it once per exposure.  This module
computes the same error maps in numpy and scipy, in float32 as the package does, with the reference's work
(colour transform, spatial filter, feature filters, and for HDR the exposure range and every exposure) done once per
reference:

>>> ref = FlipReference(truth_srgb, hdr=False)          # [S, S, 3], sRGB in [0, 1]
>>> ref.error_map(test_srgb)                             # [S, S] float32 in [0, 1], as flip_evaluator.evaluate(..., "LDR")

The steps, per image (linear RGB in [0, 1], ``[..., H, W, 3]``): linear RGB -> XYZ (D65) -> YCxCz; the separable
contrast-sensitivity filters of Y, Cx and Cz (Cz as the sum of two Gaussians) with clamp-to-edge borders, back to
linear RGB clamped to [0, 1], CIELab, Hunt-adjusted chroma; the edge and point detectors (first and second
derivatives of a Gaussian of standard deviation ``0.5 * 0.082 * ppd`` pixels) on the unfiltered luminance.  Per pair:
the HyAB distance of the filtered colours raised to 0.7 and compressed above 0.4 of its maximum, the feature
difference ``sqrt(max(|d edge|, |d point|) / sqrt 2)``, and the error ``colour ** (1 - feature)``.  HDR-FLIP
exposes both images at ``numExposures`` exposures from ``startExposure`` to ``stopExposure`` (from the reference:
the ACES tone mapper's 0.85 point over the maximum and over the median luminance, the median at least float32
epsilon), tone-maps them with ACES, clamps them to [0, 1] and keeps the per-pixel maximum of the LDR-FLIP maps.

Agreement with ``flip-evaluator``: float32 rounding only (``tests/experiments/test_imageeval_flip.py`` bounds the
per-pixel difference of the error maps by :data:`MAP_ATOL` and the exposure parameters must be equal).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import correlate1d

__all__ = ["FlipReference", "flip_error", "hdr_exposures", "DEFAULT_PPD", "MAP_ATOL"]

F = np.float32
#: The package's default pixels per degree (0.7 m from a 0.7 m wide 3840-pixel monitor).
DEFAULT_PPD = float(F(0.7) * (F(3840.0) / F(0.7)) * (F(3.14159265358979) / F(180.0)))
#: Largest per-pixel difference of an error map from ``flip-evaluator``'s that the tests accept (float32 rounding:
#: the feature term takes a square root of a difference, which amplifies rounding where edges nearly agree).
MAP_ATOL = 2e-4

_PI = F(3.14159265358979)
_PI_SQ = _PI * _PI
_GQC, _GPC, _GPT, _GW, _GQF = F(0.7), F(0.4), F(0.95), F(0.082), F(0.5)
_ILLUM = (F(0.950428545), F(1.0), F(1.088900371))
_INV_ILLUM = (F(1.052156925), F(1.0), F(0.918357670))
_RGB_TO_XYZ = ((F(10135552.0) / F(24577794.0), F(8788810.0) / F(24577794.0), F(4435075.0) / F(24577794.0)),
               (F(2613072.0) / F(12288897.0), F(8788810.0) / F(12288897.0), F(887015.0) / F(12288897.0)),
               (F(1425312.0) / F(73733382.0), F(8788810.0) / F(73733382.0), F(70074185.0) / F(73733382.0)))
_XYZ_TO_RGB = ((F(3.241003275), F(-1.537398934), F(-0.498615861)),
               (F(-0.969224334), F(1.875930071), F(0.041554224)),
               (F(0.055639423), F(-0.204011202), F(1.057148933)))
#: ACES (with the 0.6 pre-exposure cancelled): ``(x^2 c0 + x c1 + c2) / (x^2 c3 + x c4 + c5)``.
_ACES = (F(0.6) * F(0.6) * F(2.51), F(0.6) * F(0.03), F(0.0), F(0.6) * F(0.6) * F(2.43), F(0.6) * F(0.59), F(0.14))
# Gaussian constants of the contrast sensitivity functions (a1, b1 per Y, Cx, Cz; a2, b2 of Cz's second Gaussian).
_A1, _B1 = (F(1.0), F(1.0), F(34.1)), (F(0.0047), F(0.0053), F(0.04))
_A2, _B2 = (F(0.0), F(0.0), F(13.5)), (F(1.0e-5), F(1.0e-5), F(0.025))


def _clamp01(v):
    """``min(max(v, 0), 1)`` as the package evaluates it (``x > y ? x : y``): NaN becomes 0."""
    v = np.where(v > F(0.0), v, F(0.0))
    return np.where(v > F(1.0), F(1.0), v).astype(F, copy=False)


def _mat(m, c0, c1, c2):
    """``m @ (c0, c1, c2)`` channel by channel, float32, summed left to right as the package does."""
    return tuple(m[i][0] * c0 + m[i][1] * c1 + m[i][2] * c2 for i in range(3))


def _gauss(x2, a, b):
    return a * np.sqrt(_PI / b) * np.exp(-_PI_SQ * x2 / b)


def _gauss_sqrt(x2, a, b):
    return np.sqrt(a * np.sqrt(_PI / b)) * np.exp(-_PI_SQ * x2 / b)


def _spatial_filters(ppd: float):
    """The four 1-D contrast-sensitivity kernels ``(Y, Cx, Cz first, Cz second)``, each ``[2 r + 1]`` float32."""
    ppd = F(ppd)
    b_max = max(float(v) for v in _B1 + _B2)
    radius = int(math.ceil(F(3.0) * np.sqrt(F(b_max) / (F(2.0) * _PI_SQ)) * ppd))
    x = (np.arange(2 * radius + 1, dtype=F) - F(radius)) * (F(1.0) / ppd)
    x2 = x * x
    g_y, g_cx = _gauss(x2, _A1[0], _B1[0]), _gauss(x2, _A1[1], _B1[1])
    g_cz1, g_cz2 = _gauss_sqrt(x2, _A1[2], _B1[2]), _gauss_sqrt(x2, _A2[2], _B2[2])
    s_cz1, s_cz2 = np.cumsum(g_cz1)[-1], np.cumsum(g_cz2)[-1]
    norm_cz = F(1.0) / np.sqrt(s_cz1 * s_cz1 + s_cz2 * s_cz2)
    return (g_y * (F(1.0) / np.cumsum(g_y)[-1]), g_cx * (F(1.0) / np.cumsum(g_cx)[-1]), g_cz1 * norm_cz,
            g_cz2 * norm_cz)


def _feature_filters(ppd: float):
    """``(gaussian, first derivative, second derivative)`` 1-D kernels ``[2 r + 1]`` float32, normalised as the
    package does (the Gaussian to sum 1, each derivative's positive and negative parts to +1 and -1)."""
    sd = F(0.5) * _GW * F(ppd)
    radius = int(math.ceil(F(3.0) * sd))
    x = np.arange(-radius, radius + 1).astype(F)
    g = np.exp(-(x * x) / (F(2.0) * sd * sd))
    dg = -x * g
    ddg = (x * x / (sd * sd) - F(1.0)) * g
    g_n = g / np.cumsum(g)[-1]
    dg_n = np.where(dg > 0, dg / np.cumsum(np.where(dg > 0, dg, F(0)))[-1],
                    dg / np.cumsum(np.where(dg > 0, F(0), -dg))[-1])
    ddg_n = np.where(ddg > 0, ddg / np.cumsum(np.where(ddg > 0, ddg, F(0)))[-1],
                     ddg / np.cumsum(np.where(ddg > 0, F(0), -ddg))[-1])
    return g_n.astype(F), dg_n.astype(F), ddg_n.astype(F)


def _lab_f(t):
    delta = F(6.0) / F(29.0)
    delta_cube = delta * delta * delta
    factor = F(1.0) / (F(3.0) * delta * delta)
    return np.where(t > delta_cube, np.power(np.maximum(t, F(0)), F(1.0) / F(3.0)), factor * t + F(4.0) / F(29.0))


def _max_distance() -> F:
    """The package's ``cmax``: the Hunt-adjusted HyAB distance of linear green and blue, raised to 0.7."""
    def lab_hunt(rgb):
        x, y, z = _mat(_RGB_TO_XYZ, *(F(c) for c in rgb))
        fx, fy, fz = (_lab_f(np.asarray(v * i, F)) for v, i in zip((x, y, z), _INV_ILLUM))
        lum = F(116.0) * fy - F(16.0)
        return lum, F(0.01) * lum * (F(500.0) * (fx - fy)), F(0.01) * lum * (F(200.0) * (fy - fz))

    g, b = lab_hunt((0, 1, 0)), lab_hunt((0, 0, 1))
    hy = np.abs(g[0] - b[0]) + np.sqrt((g[1] - b[1]) ** 2 + (g[2] - b[2]) ** 2)
    return F(np.power(F(hy), _GQC))


class _Kernels:
    """The kernels and constants of one viewing condition (``ppd``)."""

    def __init__(self, ppd: float):
        self.ppd = float(ppd)
        self.spatial = _spatial_filters(ppd)
        self.feature = _feature_filters(ppd)
        self.cmax = _max_distance()
        self.pccmax = _GPC * self.cmax


_KERNELS: dict[float, _Kernels] = {}


def _kernels(ppd: float) -> _Kernels:
    key = float(F(ppd))
    if key not in _KERNELS:
        _KERNELS[key] = _Kernels(key)
    return _KERNELS[key]


def _prepare(linear, k: _Kernels):
    """The per-image half of LDR-FLIP of linear RGB ``[..., H, W, 3]`` float32 in [0, 1]: ``(L, a, b, edge,
    point)``, each ``[..., H, W]`` float32 (filtered CIELab with Hunt-adjusted a and b; edge and point strengths)."""
    r, g, b = linear[..., 0], linear[..., 1], linear[..., 2]
    x, y, z = _mat(_RGB_TO_XYZ, r, g, b)
    x, y, z = x * _INV_ILLUM[0], y * _INV_ILLUM[1], z * _INV_ILLUM[2]
    big_y = F(116.0) * y - F(16.0)
    cx = F(500.0) * (x - y)
    cz = F(200.0) * (y - z)
    ax_w, ax_h = linear.ndim - 2, linear.ndim - 3

    def sep(img, w):
        return correlate1d(correlate1d(img, w, axis=ax_w, mode="nearest"), w, axis=ax_h, mode="nearest")

    k_y, k_cx, k_cz1, k_cz2 = k.spatial
    fy_, fcx, fcz = sep(big_y, k_y), sep(cx, k_cx), sep(cz, k_cz1) + sep(cz, k_cz2)
    yn = (fy_ + F(16.0)) / F(116.0)
    x, y, z = (yn + fcx / F(500.0)) * _ILLUM[0], yn * _ILLUM[1], (yn - fcz / F(200.0)) * _ILLUM[2]
    rgb = [_clamp01(c) for c in _mat(_XYZ_TO_RGB, x, y, z)]
    x, y, z = _mat(_RGB_TO_XYZ, *rgb)
    fx, fy, fz = _lab_f(x * _INV_ILLUM[0]), _lab_f(y * _INV_ILLUM[1]), _lab_f(z * _INV_ILLUM[2])
    lum = F(116.0) * fy - F(16.0)
    a = F(0.01) * lum * (F(500.0) * (fx - fy))
    bb = F(0.01) * lum * (F(200.0) * (fy - fz))

    g, dg, ddg = k.feature
    ynorm = big_y * (F(1.0) / F(116.0)) + F(16.0) / F(116.0)
    dx = correlate1d(ynorm, dg, axis=ax_w, mode="nearest")
    ddx = correlate1d(ynorm, ddg, axis=ax_w, mode="nearest")
    gx = correlate1d(ynorm, g, axis=ax_w, mode="nearest")
    dx = correlate1d(dx, g, axis=ax_h, mode="nearest")
    ddx = correlate1d(ddx, g, axis=ax_h, mode="nearest")
    dy = correlate1d(gx, dg, axis=ax_h, mode="nearest")
    ddy = correlate1d(gx, ddg, axis=ax_h, mode="nearest")
    edge = np.sqrt(dx * dx + dy * dy)
    point = np.sqrt(ddx * ddx + ddy * ddy)
    return lum, a, bb, edge, point


def _combine(ref, test, k: _Kernels):
    """The LDR-FLIP error map ``[..., H, W]`` float32 of two :func:`_prepare` results."""
    hy = np.abs(ref[0] - test[0]) + np.sqrt((ref[1] - test[1]) ** 2 + (ref[2] - test[2]) ** 2)
    cd = np.power(hy, _GQC)
    cd = np.where(cd < k.pccmax, cd * (_GPT / k.pccmax),
                  _GPT + ((cd - k.pccmax) / (k.cmax - k.pccmax)) * (F(1.0) - _GPT))
    fd = np.power(F(1.0) / F(math.sqrt(2.0)) * np.maximum(np.abs(ref[3] - test[3]), np.abs(ref[4] - test[4])), _GQF)
    return np.power(cd, F(1.0) - fd).astype(F)


def _srgb_to_linear(s):
    return np.where(s <= F(0.04045), s / F(12.92), np.power((s + F(0.055)) / F(1.055), F(2.4))).astype(F)


def _aces(x):
    c = _ACES
    return ((x * x) * c[0] + x * c[1] + c[2]) / (x * x * c[3] + x * c[4] + c[5])


def hdr_exposures(reference) -> tuple[float, float, int]:
    """HDR-FLIP's ``(startExposure, stopExposure, numExposures)`` for a linear reference ``[H, W, 3]``, as the
    package computes them (ACES)."""
    ref = np.asarray(reference, F)
    t = F(0.85)
    c = _ACES
    a, b, cc = c[0] - t * c[3], c[1] - t * c[4], c[2] - t * c[5]
    d1 = F(-0.5) * (b / a)
    x_max = d1 + np.sqrt(d1 * d1 - cc / a)
    lum = (F(0.2126) * ref[..., 0] + F(0.7152) * ref[..., 1] + F(0.0722) * ref[..., 2]).ravel()
    y_max = lum.max()
    mid = lum.size // 2
    y_median = max(np.partition(lum, mid)[mid], np.finfo(F).eps)
    start = F(math.log2(float(x_max / y_max))) if y_max > 0 else F(math.inf)
    stop = F(math.log2(float(x_max / F(y_median))))
    if not (math.isfinite(start) and start <= stop):
        raise ValueError("HDR-FLIP needs a reference with some light (its maximum luminance is 0)")
    return float(start), float(stop), int(max(2.0, math.ceil(F(stop - start))))


class FlipReference:
    """One reference image's half of FLIP; :meth:`error_map` scores any number of test images against it.

    ``reference``: ``[H, W, 3]``; ``hdr=False``: sRGB-encoded values in [0, 1] (LDR-FLIP, the package's
    ``evaluate(ref, test, "LDR")``); ``hdr=True``: non-negative linear values (HDR-FLIP with the exposure range
    computed from the reference and the ACES tone mapper, ``evaluate(ref, test, "HDR")``).  ``ppd``: pixels per
    degree.  ``exposures`` (HDR, read-only): ``(start, stop, count)``.
    """

    def __init__(self, reference, hdr: bool = False, ppd: float = DEFAULT_PPD):
        ref = np.ascontiguousarray(reference, F)
        if ref.ndim != 3 or ref.shape[-1] != 3:
            raise ValueError(f"FLIP needs [H, W, 3] images, got shape {ref.shape}")
        self.shape, self.hdr, self._k = ref.shape, bool(hdr), _kernels(ppd)
        if self.hdr:
            start, stop, count = hdr_exposures(ref)
            self.exposures = (start, stop, count)
            step = (F(stop) - F(start)) / F(count - 1)
            self._scales = np.array([np.power(F(2.0), F(start) + F(i) * step) for i in range(count)], F)
            self._ref = _prepare(self._ldr(ref), self._k)
        else:
            self.exposures = None
            self._ref = _prepare(self._ldr(ref), self._k)

    def _ldr(self, img):
        """The linear [0, 1] images FLIP compares: ``[H, W, 3]`` (LDR) or ``[E, H, W, 3]`` (HDR, one per exposure)."""
        if not self.hdr:
            return _clamp01(_srgb_to_linear(img))
        with np.errstate(over="ignore", invalid="ignore"):     # inf / inf -> NaN -> 0, as the package clamps it
            return _clamp01(_aces(img[None] * self._scales[:, None, None, None]))

    def error_map(self, test) -> np.ndarray:
        """The FLIP error map ``[H, W]`` float32 in [0, 1] of ``test`` (same shape and encoding as the reference)."""
        tst = np.ascontiguousarray(test, F)
        if tst.shape != self.shape:
            raise ValueError(f"FLIP: test shape {tst.shape} differs from the reference's {self.shape}")
        err = _combine(self._ref, _prepare(self._ldr(tst), self._k), self._k)
        return np.maximum(err.max(axis=0), F(0.0)) if self.hdr else err


def flip_error(reference, test, hdr: bool = False, ppd: float = DEFAULT_PPD) -> np.ndarray:
    """FLIP error map ``[H, W]`` float32 of one pair (:class:`FlipReference` of ``reference``, then ``test``)."""
    return FlipReference(reference, hdr=hdr, ppd=ppd).error_map(test)
