"""The spec of ``ptm`` (:mod:`btfbench.models.ptm`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import PRECISIONS, ModelSpec

__all__ = ["SPEC"]

SPEC = ModelSpec(
    id="ptm",
    precisions=PRECISIONS,  # f32, f16 and u8 (btfbench.gpu.storage)
    summary="polynomial texture map per view: biquadratic in the projected light direction (no size knob)",
    citation="T. Malzbender, D. Gelb, H. Wolters, 'Polynomial Texture Maps', SIGGRAPH 2001, pp. 519-528",
    class_path="btfbench.models.ptm:PTM",
    per_view=True,
    layout="coeffs [6]: (u^2, v^2, uv, u, v, 1) of the projected light, per view and texel",
)
