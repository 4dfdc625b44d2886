"""The spec of ``neural`` (:mod:`btfbench.models.neural`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import PRECISIONS, ModelSpec, Option

__all__ = ["SPEC"]

SPEC = ModelSpec(
    id="neural",
    precisions=PRECISIONS,  # f32, f16 and u8 (btfbench.gpu.storage)
    summary="per-texel latent codes and one ReLU decoder shared by the material",
    citation=("G. Rainer, W. Jakob, A. Ghosh, T. Weyrich, 'Neural BTF Compression and Interpolation', Computer "
              "Graphics Forum (Eurographics) 38(2), 2019 (per-texel latent code, one decoder MLP shared by the "
              "material)"),
    class_path="btfbench.models.neural:Neural",
    per_view=False,
    layout=("latent [latent] per texel; shared decoder: w0 [latent + 6, hidden], b0 [hidden], then per further "
            "layer wK [hidden, hidden], bK [hidden]; w_out [hidden], b_out [1]"),
    options=(
        Option("latent", "int", 8, "latent floats per texel", range=(1, None), knob=True, sweep=(1, 32), flag=True),
        Option("hidden", "int", 32, "decoder width", range=(1, None), knob=True, sweep=(4, 128), flag=True),
        Option("layers", "int", 2, "decoder depth (hidden layers)", range=(1, None), knob=True, sweep=(1, 4),
               flag=True),
        Option("steps", "int", 2000, "Adam steps", range=(1, None)),
        Option("batch", "int", 4096, "samples per minibatch", range=(1, None)),
        Option("learning_rate", "float", 1e-2, "Adam's peak learning rate", positive=True),
        Option("epochs", "int", 4, "passes over the texel chunks (a texture of several chunks)", range=(1, None)),
    ),
    couples_texels=True,
)
