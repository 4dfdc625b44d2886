"""The paper's Table 1 ordering on the depth-varying synthetic materials (Meseth, Mueller, Klein 2003).

Mean absolute luminance error: non-linear klobe (k = 2) < PTM < Lafortune (2 lobes); more lobes never fit
worse (per field for klobe, per texel for lafortune: both fits start from the k - 1 solution).  The "fast"
variant checks the ordering on knitted_wool at 8^2 texels with all 81 views; it still takes ~20 s on 2 shared
cores (jit compilation of the klobe and lafortune solvers dominates and does not shrink with the data), so it
is marked slow as well: run ``pytest -m slow tests/models/test_ordering.py``.  The ordering is a claim about
the full view sampling and a representative patch: a per-texel Lafortune fit has an easier job on a handful of
views, and corduroy's 8 x 8 corner lies on one ridge (Lafortune 0.010 < PTM 0.017 there, 0.078 > 0.030 at
32^2), so neither a view subset nor that crop is used for the fast check.  The Table 1 one fits all three
materials at 16^2 texels, 11 views (all rings), k = 1, 2 (~1.5 min each; all 81 views take > 15 min).
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.fitting.evaluation import score
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models import MODELS, get_model
from btfbench.fitting.driver import fit_btf

TABLE1_VIEWS = [0, 3, 9, 14, 22, 31, 45, 55, 62, 70, 80]  # 11 views over all rings and azimuths


def _materials():
    from btfbench.data import synthetic as synthetic
    missing = {"corduroy", "knitted_wool", "proposte"} - set(getattr(synthetic, "MATERIALS", ()))
    if missing:
        pytest.skip(f"btfbench.data.synthetic lacks the materials {sorted(missing)}")
    if "klobe" not in MODELS:
        pytest.skip("klobe model not registered")
    return synthetic


def _check_ordering(btf, lobes=(1, 2)):
    options = FitOptions(lm=LMOptions(max_iter=50))
    errors = {}
    losses = {}
    # klobe at the paper's fixed k (select="fixed"): the ordering and "more lobes never fit worse" are its claims
    fixed = {"klobe": {"select": "fixed"}, "lafortune": {}}
    for model_id, opts in [("ptm", {})] + [(m, {"lobes": k, **fixed[m]}) for m in ("klobe", "lafortune")
                                           for k in lobes]:
        fit = fit_btf(get_model(model_id, **opts), btf, options)
        errors[(model_id, opts.get("lobes"))] = score(btf, fit)["mean_abs_luminance_error"]
        losses[(model_id, opts.get("lobes"))] = fit.stats["loss"]
    assert errors[("klobe", 2)] < errors[("ptm", None)] < errors[("lafortune", 2)], errors
    for model_id in ("klobe", "lafortune"):
        for k0, k1 in zip(lobes, lobes[1:]):
            fewer, more = losses[(model_id, k0)], losses[(model_id, k1)]
            assert np.all(more <= fewer * (1 + 1e-4) + 1e-9), (model_id, k0, k1)
    return errors


@pytest.mark.slow
def test_ordering_fast():
    synthetic = _materials()
    _check_ordering(synthetic.generate("knitted_wool", texels=8, seed=0), lobes=(2,))


@pytest.mark.slow
@pytest.mark.parametrize("material", ["corduroy", "knitted_wool", "proposte"])
def test_ordering_table1(material):
    synthetic = _materials()
    _check_ordering(synthetic.generate(material, texels=16, seed=0).subset(views=TABLE1_VIEWS), lobes=(1, 2))
