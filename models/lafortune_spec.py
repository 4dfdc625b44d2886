"""The spec of ``lafortune`` (:mod:`btfbench.models.lafortune`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import PRECISIONS, ModelSpec, Option

__all__ = ["SPEC", "MAX_LOBES"]

#: Most lobes: one start lobe each (``btfbench.models.lafortune.STANDARD_LOBES``).
MAX_LOBES = 7

SPEC = ModelSpec(
    id="lafortune",
    precisions=PRECISIONS,  # f32, f16 and u8 (btfbench.gpu.storage)
    # u8: each lobe rewritten with max |C_i| = 1 (rho_s then its largest value over the hemisphere), rho_s and the
    # exponents n stored as log2 (btfbench.gpu.storage)
    log_storage={"lobes": (0, 4)},
    unit_lobes={"lobes": (0, (1, 2, 3), 4)},
    summary="generalized cosine lobes plus a diffuse term, one set per texel for all views and lights",
    citation=("D. K. McAllister, A. Lastra, W. Heidrich, 'Efficient Rendering of Spatial Bi-directional "
              "Reflectance Distribution Functions', Graphics Hardware 2002; E. P. F. Lafortune, S.-C. Foo, "
              "K. E. Torrance, D. P. Greenberg, 'Non-linear Approximation of Reflectance Functions', SIGGRAPH 1997"),
    class_path="btfbench.models.lafortune:Lafortune",
    per_view=False,
    layout="rho_d [1]; lobes [k, 5]: (rho_s, Cx, Cy, Cz, n) per lobe; per texel",
    options=(
        Option("lobes", "int", 2, "lobes k", range=(1, MAX_LOBES), knob=True, sweep=(1, 3), flag=True),
        Option("starts", "int", 2, "LM starts per texel, the best kept", range=(1, None)),
        Option("nested", "bool", True, "each k starts from the fit of k - 1 lobes"),
        Option("cosine", "bool", True, "the model is multiplied by the light's cosine"),
    ),
    # The batched LM backend with Marquardt's scaling (mu diag(J^T J), as MINPACK): the parameters have very
    # different units (rho_s ~ 0.05, C ~ 1, n ~ 20) and rho_s |C|^n is degenerate.
    lm_defaults={"solver": "batched", "tol": 1e-6, "damping": 1e-3, "scaling": "marquardt"},
)
