"""The spec of ``ptm`` (:mod:`btfbench.models.ptm`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import PRECISIONS, ModelSpec, Option

__all__ = ["SPEC", "MAX_ORDER", "term_count", "ptm_exponents", "ptm_terms"]

#: Highest polynomial degree of a PTM (15 coefficients per view and texel).
MAX_ORDER = 4


def term_count(order: int) -> int:
    """Coefficients of a PTM of degree ``order`` in (u, v): every monomial u^i v^j with i + j <= order."""
    return (int(order) + 1) * (int(order) + 2) // 2


def ptm_exponents(order: int = 2) -> list[tuple[int, int]]:
    """The ``(i, j)`` of the monomials ``u^i v^j`` of a PTM of degree ``order``, in coefficient order
    (:mod:`btfbench.models.ptm`): order 2 gives (2, 0), (0, 2), (1, 1), (1, 0), (0, 1), (0, 0)."""
    out = []
    for d in range(int(order), 0, -1):
        out += [(d, 0), (0, d)] + [(d - j, j) for j in range(1, d)]
    return out + [(0, 0)]



def ptm_terms(u, v, order: int = 2) -> list:
    """The monomials ``u^i v^j`` of :func:`ptm_exponents` for arrays ``u``, ``v`` (numpy or jax, any shape), in
    coefficient order: order 2 gives u^2, v^2, uv, u, v, 1 (the constant as ``u ** 0``, u's shape)."""
    return [u ** i * v ** j for i, j in ptm_exponents(order)]


SPEC = ModelSpec(
    id="ptm",
    precisions=PRECISIONS,  # f32, f16 and u8 (btfbench.gpu.storage)
    summary="polynomial texture map per view: a polynomial in the projected light direction (order 2: the "
            "biquadratic of Malzbender et al.)",
    citation="T. Malzbender, D. Gelb, H. Wolters, 'Polynomial Texture Maps', SIGGRAPH 2001, pp. 519-528",
    class_path="btfbench.models.ptm:PTM",
    per_view=True,
    layout="coeffs [(order + 1)(order + 2) / 2], highest degree first; order 2: (u^2, v^2, uv, u, v, 1) of the "
           "projected light, per view and texel",
    options=(Option("order", "int", 2, "polynomial degree in the projected light (u, v): "
                    "(order + 1)(order + 2) / 2 coefficients per view and texel", range=(1, MAX_ORDER), knob=True,
                    sweep=(1, MAX_ORDER), flag=True, label_omits=(2,)),),
)
