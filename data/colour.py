"""Colour: the one luminance function, the exact sRGB transfer and CIE Delta E 2000, all defined by colour-science.

Delta E 2000 is the one exception to calling colour-science directly: scoring evaluates it on millions of
samples, so :func:`delta_e2000` runs colour-science's formula as a jitted float32 kernel (tested against
:func:`delta_e2000_reference`, which is colour-science itself, and Sharma et al.'s published pairs).

All BTF values in btfbench are linear RGB with Rec.709/sRGB primaries and a D65 white point.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import numpy as np

# colour-science (1.1 s to import) and jax are imported inside the functions that need them: importing the data
# core loads neither.

__all__ = ["LUMINANCE_WEIGHTS", "luminance_weights", "luminance", "srgb_decode", "srgb_encode", "delta_e2000",
           "delta_e2000_sum", "delta_e2000_lab", "delta_e2000_reference", "lab_reference", "DELTA_E_BLOCK"]


@functools.lru_cache(maxsize=1)
def _srgb():
    """colour-science's sRGB colourspace (Rec.709 primaries, D65), imported on first use."""
    import colour

    return colour.RGB_COLOURSPACES["sRGB"]


@functools.lru_cache(maxsize=1)
def luminance_weights() -> np.ndarray:
    """Y row ``[3]`` float64 of the Rec.709 (D65) RGB -> XYZ matrix from colour-science: Y = w . rgb.

    For jax and GLSL code, which cannot call colour-science (also as :data:`LUMINANCE_WEIGHTS`);
    :func:`luminance` is the function every score uses.
    """
    return np.asarray(_srgb().matrix_RGB_to_XYZ[1], dtype=np.float64)


def __getattr__(name):
    """``LUMINANCE_WEIGHTS``: :func:`luminance_weights`, computed on first use."""
    if name == "LUMINANCE_WEIGHTS":
        return luminance_weights()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def luminance(rgb) -> np.ndarray:
    """Relative luminance Y of linear Rec.709 RGB (matches ``colour.RGB_to_XYZ``'s Y, D65): the one luminance
    every fit and score uses.

    Computed as a dot product with the colour-science matrix row so it also works on memory-mapped arrays
    without materialising XYZ.

    Arguments:
        rgb: linear RGB ``[..., 3]`` (any array-like, a memory map included).

    Returns:
        Y ``[...]`` float32 (1.0 = white).
    """
    rgb = np.asarray(rgb)
    if rgb.shape[-1] != 3:
        raise ValueError(f"luminance needs [..., 3] RGB, got shape {rgb.shape}")
    return rgb.astype(np.float32, copy=False) @ luminance_weights().astype(np.float32)


def srgb_decode(encoded) -> np.ndarray:
    """Exact sRGB EOTF (IEC 61966-2-1, piecewise, not a 2.2 power): encoded [0, 1] -> linear."""
    import colour

    return np.asarray(colour.cctf_decoding(np.asarray(encoded, dtype=np.float64), function="sRGB"))


def srgb_encode(linear) -> np.ndarray:
    """Exact inverse sRGB transfer: linear -> encoded [0, 1] (values are clipped to [0, 1] first)."""
    import colour

    lin = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.asarray(colour.cctf_encoding(lin, function="sRGB"))


#: Samples per jitted Delta E 2000 call: every call has this size (the last one zero-padded), so one program
#: serves every array size.
DELTA_E_BLOCK = 1 << 13

def _rgb_to_xyz_and_white() -> tuple[np.ndarray, np.ndarray]:
    """colour-science's Rec.709 RGB -> XYZ matrix ``[3, 3]`` and its D65 white XYZ ``[3]`` (Y = 1), float64."""
    import colour

    srgb = _srgb()
    white = colour.xyY_to_XYZ(colour.xy_to_xyY(srgb.whitepoint))
    return np.asarray(srgb.matrix_RGB_to_XYZ, dtype=np.float64), np.asarray(white, dtype=np.float64)


def lab_reference(rgb) -> np.ndarray:
    """CIE L*a*b* ``[..., 3]`` (D65, L in [0, 100]) of linear Rec.709 RGB via colour-science, float64.

    Negative RGB is clipped to 0 first, as in :func:`delta_e2000`.
    """
    import colour

    xyz = colour.RGB_to_XYZ(np.maximum(np.asarray(rgb, dtype=np.float64), 0.0), _srgb(), apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(xyz, _srgb().whitepoint)


def delta_e2000_reference(rgb_a, rgb_b) -> np.ndarray:
    """CIE Delta E 2000 ``[...]`` of two linear Rec.709 RGB arrays ``[..., 3]``, all in colour-science, float64.

    The definition :func:`delta_e2000` is tested against; about 1.5e6 samples/s here, which made it the
    largest single cost of scoring (1.1 s of 1.4 s for a 16^2 x 81 x 81 BTF).
    """
    import colour

    return np.asarray(colour.delta_E(lab_reference(rgb_a), lab_reference(rgb_b), method="CIE 2000"))


class _Kernels(NamedTuple):
    """The jitted Delta E 2000 functions, on float32 channel-major ``[3, n]`` pairs."""

    rgb: Callable      # (rgb_a, rgb_b) -> [n]
    rgb_sum: Callable  # (rgb_a, rgb_b, count) -> sum over the first ``count`` pairs
    lab: Callable      # (lab_a, lab_b) -> [n]


@functools.lru_cache(maxsize=1)
def _delta_e2000_kernel() -> _Kernels:
    """jits of Delta E 2000 (Sharma, Wu & Dalal 2005, k_L = k_C = k_H = 1) on float32 channel-major ``[3, n]``
    pairs (:class:`_Kernels`).

    The same steps as ``colour.difference.delta_E_CIE2000`` after the same RGB -> XYZ -> Lab conversion
    (colour-science's matrix and D65 white; CIE 1976 lightness function with its linear part below
    (24/116)^3), fused by XLA.
    """
    import jax
    import jax.numpy as jnp

    # XYZ / white as three linear combinations of R, G, B (colour-science's matrix and D65 white).
    rgb_to_xyz, white = _rgb_to_xyz_and_white()
    rows = [[float(v) for v in rgb_to_xyz[i] / white[i]] for i in range(3)]
    eps = (24.0 / 116.0) ** 3

    def lab(rgb):  # [3, n] -> L, a, b, each [n]
        c = jnp.maximum(rgb, 0.0)
        f = []
        for row in rows:
            t = row[0] * c[0] + row[1] * c[1] + row[2] * c[2]
            # t^(1/3) as exp(log(t) / 3): a few ulp in float32, and much faster than XLA's cbrt on CPU.
            f.append(jnp.where(t > eps, jnp.exp(jnp.log(jnp.maximum(t, eps)) * (1.0 / 3.0)),
                               (841.0 / 108.0) * t + 16.0 / 116.0))
        return 116.0 * f[1] - 16.0, 500.0 * (f[0] - f[1]), 200.0 * (f[1] - f[2])

    def hue(b, a):
        return jnp.where((b == 0) & (a == 0), 0.0, jnp.mod(jnp.degrees(jnp.arctan2(b, a)), 360.0))

    def kernel(rgb_a, rgb_b):
        return from_lab(*lab(rgb_a), *lab(rgb_b))

    def from_lab(l1, a1, b1, l2, a2, b2):
        c_bar7 = (0.5 * (jnp.hypot(a1, b1) + jnp.hypot(a2, b2))) ** 7
        g = 0.5 * (1.0 - jnp.sqrt(c_bar7 / (c_bar7 + 25.0 ** 7)))
        a1p, a2p = (1.0 + g) * a1, (1.0 + g) * a2
        c1p, c2p = jnp.hypot(a1p, b1), jnp.hypot(a2p, b2)
        h1p, h2p = hue(b1, a1p), hue(b2, a2p)
        cc = c1p * c2p
        dh = h2p - h1p
        dhp = jnp.where(cc == 0, 0.0, jnp.where(jnp.abs(dh) <= 180.0, dh,
                                                jnp.where(dh > 180.0, dh - 360.0, dh + 360.0)))
        d_h = 2.0 * jnp.sqrt(cc) * jnp.sin(jnp.radians(dhp / 2.0))
        hs = h1p + h2p
        h_bar = jnp.where(cc == 0, hs, jnp.where(jnp.abs(dh) <= 180.0, hs / 2.0,
                                                 jnp.where(hs < 360.0, (hs + 360.0) / 2.0, (hs - 360.0) / 2.0)))
        t = (1.0 - 0.17 * jnp.cos(jnp.radians(h_bar - 30.0)) + 0.24 * jnp.cos(jnp.radians(2.0 * h_bar))
             + 0.32 * jnp.cos(jnp.radians(3.0 * h_bar + 6.0)) - 0.20 * jnp.cos(jnp.radians(4.0 * h_bar - 63.0)))
        d_theta = 30.0 * jnp.exp(-(((h_bar - 275.0) / 25.0) ** 2))
        c_barp7 = (0.5 * (c1p + c2p)) ** 7
        r_t = -jnp.sin(jnp.radians(2.0 * d_theta)) * 2.0 * jnp.sqrt(c_barp7 / (c_barp7 + 25.0 ** 7))
        l_bar2 = (0.5 * (l1 + l2) - 50.0) ** 2
        s_l = 1.0 + 0.015 * l_bar2 / jnp.sqrt(20.0 + l_bar2)
        s_c = 1.0 + 0.045 * 0.5 * (c1p + c2p)
        s_h = 1.0 + 0.015 * 0.5 * (c1p + c2p) * t
        dl, dc, dhh = (l2 - l1) / s_l, (c2p - c1p) / s_c, d_h / s_h
        # Rounding can take the sum a hair below 0 for identical colours; the exact value is >= 0.
        return jnp.sqrt(jnp.maximum(dl * dl + dc * dc + dhh * dhh + r_t * dc * dhh, 0.0))

    def total(rgb_a, rgb_b, n):
        de = kernel(rgb_a, rgb_b)
        return jnp.sum(jnp.where(jnp.arange(de.shape[0]) < n, de, 0.0))

    return _Kernels(rgb=jax.jit(kernel), rgb_sum=jax.jit(total), lab=jax.jit(lambda x, y: from_lab(*x, *y)))


def _padded_pairs(a: np.ndarray, b: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``[n, 3]`` pairs as channel-major ``[3, size]`` arrays, zero-padded (Delta E of black to black: 0)."""
    pa = np.zeros((3, size), np.float32)
    pb = np.zeros((3, size), np.float32)
    pa[:, :a.shape[0]], pb[:, :b.shape[0]] = a.T, b.T
    return pa, pb


def _as_pairs(rgb_a, rgb_b) -> tuple[np.ndarray, np.ndarray, tuple]:
    a = np.asarray(rgb_a, dtype=np.float32)
    b = np.asarray(rgb_b, dtype=np.float32)
    if a.shape != b.shape or a.shape[-1:] != (3,):
        raise ValueError(f"delta_e2000 needs two RGB arrays [..., 3] of one shape, got {a.shape} and {b.shape}")
    return a.reshape(-1, 3), b.reshape(-1, 3), a.shape[:-1]


def _blocks(a: np.ndarray, b: np.ndarray):
    """``(count, [3, DELTA_E_BLOCK] a, same b)`` for consecutive blocks of ``[n, 3]`` pairs, zero-padded."""
    for s0 in range(0, a.shape[0], DELTA_E_BLOCK):
        s1 = min(a.shape[0], s0 + DELTA_E_BLOCK)
        yield (s1 - s0, *_padded_pairs(a[s0:s1], b[s0:s1], DELTA_E_BLOCK))


def delta_e2000(rgb_a, rgb_b) -> np.ndarray:
    """CIE Delta E 2000 between two linear Rec.709 RGB arrays, through CIE L*a*b* with the D65 white (Y = 1).

    colour-science's definition (:func:`delta_e2000_reference`) evaluated in float32 by one jitted kernel, several
    times faster than colour-science's numpy on the millions of samples of a score; tested against it within 1e-3
    Delta E on random colours, greys and the hue wrap-around.  Evaluated in blocks of :data:`DELTA_E_BLOCK`
    samples, so memory stays bounded whatever the input size.

    Arguments:
        rgb_a: linear RGB ``[..., 3]``; negative values count as 0.
        rgb_b: linear RGB of the same shape.

    Returns:
        Delta E 2000 ``[...]`` float32.
    """
    a, b, shape = _as_pairs(rgb_a, rgb_b)
    kernel = _delta_e2000_kernel().rgb
    parts = [np.asarray(kernel(pa, pb))[:n] for n, pa, pb in _blocks(a, b)]
    return (np.concatenate(parts) if parts else np.empty(0, np.float32)).reshape(shape)


def delta_e2000_lab(lab_a, lab_b) -> np.ndarray:
    """The kernel's CIE Delta E 2000 ``[n]`` of two CIE L*a*b* arrays ``[n, 3]`` (float32), for tests against
    colour-science and Sharma et al.'s published pairs."""
    fn = _delta_e2000_kernel().lab
    return np.asarray(fn(np.asarray(lab_a, np.float32).T, np.asarray(lab_b, np.float32).T))


def delta_e2000_sum(rgb_a, rgb_b):
    """Sum of :func:`delta_e2000` over all samples, as a jax scalar that may still be being computed.

    jax dispatches it asynchronously: the caller can go on (the next view of a score) while it runs, and reads
    it with ``float()`` at the end.  The padding of the last block is masked out of the sum.
    """
    a, b, _ = _as_pairs(rgb_a, rgb_b)
    total_fn = _delta_e2000_kernel().rgb_sum
    parts = [total_fn(pa, pb, n) for n, pa, pb in _blocks(a, b)]
    return sum(parts[1:], parts[0]) if parts else 0.0
