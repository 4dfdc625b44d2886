"""The spec of ``pca`` (:mod:`btfbench.models.pca`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import PRECISIONS, ModelSpec, Option

__all__ = ["SPEC"]

SPEC = ModelSpec(
    id="pca",
    precisions=PRECISIONS,  # f32, f16 and u8 (btfbench.gpu.storage)
    summary="per-view principal component basis of the luminance reflectance field",
    citation=("M. Sattler, R. Sarlette, R. Klein, 'Efficient and Realistic Visualization of Cloth', "
              "Eurographics Symposium on Rendering 2003 (per-view PCA of the BTF)"),
    class_path="btfbench.models.pca:PCA",
    per_view=True,
    layout="weights [c] per view and texel; per view, shared by its texels: basis [c, L], mean [L], light_dirs [L, 3]",
    options=(
        Option("components", "int", 8, "components c (at most the fitted lights)", range=(1, None), knob=True,
               sweep=(1, 32), flag=True),
    ),
    couples_texels=True,
)
