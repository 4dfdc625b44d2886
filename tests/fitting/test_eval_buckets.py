"""Scoring compiles one evaluator per model and shape bucket (``btfbench.fitting.evaluation.EVAL_LIGHT_BUCKET``):
held-out light sets of different sizes reuse it, and the padding does not change a value."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.fitting.compile_clock import compile_clock
from btfbench.fitting.evaluation import EVAL_LIGHT_BUCKET, field_prediction
from btfbench.models import get_model
from btfbench.models.testing import random_fit


@pytest.mark.parametrize("model_id, opts", [("klobe", {"lobes": 3}), ("ptm", {})])
def test_padded_evaluation_is_exact_and_compiles_once_per_bucket(rng, model_id, opts):
    sampling = ubo2003()
    fit = random_fit(model_id, sampling, 5, 3, rng, **opts)  # 15 texels: padded to 16
    model = get_model(model_id, **opts)
    view = sampling.vectors[7]
    lights_9, lights_10 = sampling.vectors[:9], sampling.vectors[20:30]
    assert EVAL_LIGHT_BUCKET >= 10
    lum_9, rgb_9 = field_prediction(fit, model, 7, view, lights_9)
    with compile_clock() as clock:
        lum_10, rgb_10 = field_prediction(fit, model, 7, view, lights_10)
    assert clock.compiles == 0  # 10 lights reuse the compile of 9 (both padded to one bucket)
    assert lum_9.shape == (9, 5, 3) and rgb_10.shape == (10, 5, 3, 3)
    # The values are those of the model's own evaluate, texel by texel (no padding).
    params = {k: np.asarray(v)[7].reshape((15,) + v.shape[3:]) for k, v in fit.params.items()}
    for t in (0, 14):
        direct = model.evaluate({k: jnp.asarray(v[t]) for k, v in params.items()}, jnp.asarray(lights_10),
                                jnp.asarray(view))
        np.testing.assert_allclose(lum_10.reshape(10, 15)[:, t], np.asarray(direct), rtol=1e-6, atol=1e-7)
