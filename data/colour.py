"""Colour: the one luminance function and the exact sRGB transfer, both via colour-science.

All BTF values in btfbench are linear RGB with Rec.709/sRGB primaries and a D65 white point.
"""

from __future__ import annotations

import colour
import numpy as np

__all__ = ["LUMINANCE_WEIGHTS", "luminance", "srgb_decode", "srgb_encode", "delta_e2000"]

_SRGB = colour.RGB_COLOURSPACES["sRGB"]

#: Y row of the Rec.709 (D65) RGB -> XYZ matrix from colour-science: Y = w . rgb.  Exported for jax and
#: GLSL code, which cannot call colour-science; ``luminance`` is the function every score uses.
LUMINANCE_WEIGHTS = np.asarray(_SRGB.matrix_RGB_to_XYZ[1], dtype=np.float64)


def luminance(rgb) -> np.ndarray:
    """Relative luminance Y ``[...]`` of linear Rec.709 RGB ``[..., 3]`` (matches ``colour.RGB_to_XYZ``'s Y).

    Computed as a dot product with the colour-science matrix row so it also works on memory-mapped arrays
    without materialising XYZ.
    """
    rgb = np.asarray(rgb)
    if rgb.shape[-1] != 3:
        raise ValueError(f"luminance needs [..., 3] RGB, got shape {rgb.shape}")
    return rgb.astype(np.float32, copy=False) @ LUMINANCE_WEIGHTS.astype(np.float32)


def srgb_decode(encoded) -> np.ndarray:
    """Exact sRGB EOTF (IEC 61966-2-1, piecewise, not a 2.2 power): encoded [0, 1] -> linear."""
    return np.asarray(colour.cctf_decoding(np.asarray(encoded, dtype=np.float64), function="sRGB"))


def srgb_encode(linear) -> np.ndarray:
    """Exact inverse sRGB transfer: linear -> encoded [0, 1] (values are clipped to [0, 1] first)."""
    lin = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.asarray(colour.cctf_encoding(lin, function="sRGB"))


def delta_e2000(rgb_a, rgb_b) -> np.ndarray:
    """CIE Delta E 2000 between two linear Rec.709 RGB arrays ``[..., 3]`` (via colour-science, D65 Lab)."""
    def to_lab(rgb):
        xyz = colour.RGB_to_XYZ(np.maximum(np.asarray(rgb, dtype=np.float64), 0.0), _SRGB,
                                apply_cctf_decoding=False)
        return colour.XYZ_to_Lab(xyz, _SRGB.whitepoint)

    return np.asarray(colour.delta_E(to_lab(rgb_a), to_lab(rgb_b), method="CIE 2000"))
