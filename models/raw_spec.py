"""The spec of ``raw`` (:mod:`btfbench.models.raw`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import ModelSpec

__all__ = ["SPEC"]

SPEC = ModelSpec(
    id="raw",
    summary="the measured RGB samples, interpolated over lights with the 4-nearest rule (the reference; no fit)",
    citation=("Measured data as the reference; light interpolation of Meseth, Mueller, Klein, 'Preserving "
              "Realism in Real-Time Rendering of Bidirectional Texture Functions', OpenSG Symposium 2003, "
              "section 5.4"),
    class_path="btfbench.models.raw:Raw",
    per_view=True,
    layout="rgb [L, 3] per view and texel; per view: light_dirs [L, 3]",
    couples_texels=True,
)
