"""``hsh``: hemispherical harmonics per view and texel (Gautron, Krivanek, Pattanaik, Bouatouch, EGSR 2004).

An example of a btfbench plugin (this folder's README).  This module holds the model's spec, :data:`SPEC`, and
imports nothing heavy: ``btfbench models`` and the command line read the spec without jax.  The model class
(:class:`btfbench_hsh.model.HSH`) and its basis (:func:`btfbench_hsh.model.hsh_basis`) are imported the first
time they are asked for (``btfbench_hsh.HSH``, or the spec's class path).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from btfbench.models.spec import ModelSpec, Option

__all__ = ["SPEC", "HSH", "hsh_basis", "RCOND"]

SPEC = ModelSpec(
    id="hsh",
    summary="hemispherical harmonics of order 2 (4 coefficients) or 3 (9) per view and texel",
    citation=("P. Gautron, J. Krivanek, S. Pattanaik, K. Bouatouch, 'A Novel Hemispherical Basis for Accurate "
              "Modeling of BRDFs', EGSR 2004"),
    class_path="btfbench_hsh.model:HSH",
    per_view=True,
    layout="coeffs [order^2] per view and texel",
    options=(Option("order", "int", 3, "HSH order (order^2 coefficients)", choices=(2, 3), knob=True,
                    sweep=(2, 3)),),
    shader=Path(__file__).with_name("hsh.glsl"),
    precisions=("f32", "f16", "u8"),   # u8: the hook reads its coefficients through param_fetch
)


def __getattr__(name):
    """``HSH``, ``hsh_basis``, ``RCOND``: from :mod:`btfbench_hsh.model` (imported now: jax)."""
    if name in ("HSH", "hsh_basis", "RCOND"):
        return getattr(importlib.import_module("btfbench_hsh.model"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
