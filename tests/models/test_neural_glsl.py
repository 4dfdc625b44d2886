"""The neural decoder written out as GLSL (``models/neural_glsl.py``): literals that read back as the stored
float32 weights, the size limits that fall back to the texture loops, and the packer handing the hook the
weights as stored (half at f16 and u8).  No GL here; ``tests/gpu/test_neural_gl.py`` renders both paths."""

from __future__ import annotations

import re

import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.gpu.packing import pack_fit
from btfbench.gpu.storage import half
from btfbench.models.neural import Neural
from btfbench.models import neural_glsl
from btfbench.models.neural_glsl import MAX_WRITTEN_LAYERS, MAX_WRITTEN_WEIGHTS, decoder_defines, glsl_float
from btfbench.models.testing import random_fit

_LITERAL = re.compile(r"-?\d\.\d*e[+-]\d+")


def _decoder(fit) -> dict:
    return {k: np.asarray(v, np.float32) for k, v in fit.params.items() if k != "latent"}


def test_literals_read_back_as_the_same_float32():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.standard_normal(2000) * 10.0 ** rng.integers(-8, 8, 2000),
                             [0.0, -0.0, 1.0, -1.0, 65504.0, 1e-38, np.finfo(np.float32).tiny,
                              np.finfo(np.float32).max]]).astype(np.float32)
    for x in values:
        text = glsl_float(x)
        assert _LITERAL.fullmatch(text), text                    # a GLSL (and GLSL ES) float literal
        assert np.float32(float(text)) == x or (x == 0 and float(text) == 0)
    with pytest.raises(ValueError, match="no GLSL literal"):
        glsl_float(np.inf)


def test_every_stored_weight_is_in_the_code_once():
    """Latent 5, 2 x 6 (zero-padded groups): each non-zero weight of the decoder appears as a literal; the code
    has one statement per (input, output group) multiply-add with a non-zero weight group."""
    model = Neural(latent=5, hidden=6, layers=2)
    fit = random_fit(model, ubo2003(), 4, 4, np.random.default_rng(1))
    p = _decoder(fit)
    code = decoder_defines(model, p)
    assert set(code) == {"NN_FIRST", "NN_DECODE"}
    literals = {np.float32(float(t)) for t in _LITERAL.findall(code["NN_FIRST"] + code["NN_DECODE"])}
    for name in ("w0", "b0", "w1", "b1", "w_out", "b_out"):
        assert set(p[name].ravel().tolist()) - {0.0} <= {float(x) for x in literals}, name
    groups = 2
    assert code["NN_FIRST"].count("+=") == 5 * groups              # latent rows x output groups
    assert code["NN_DECODE"].count("+=") == 6 * groups + 6 * groups + groups   # l, v rows; w1; w_out
    assert code["NN_DECODE"].endswith("return nn_y;")


def test_large_deep_or_non_finite_decoders_use_the_texture_loops():
    deep = Neural(latent=2, hidden=4, layers=MAX_WRITTEN_LAYERS + 1)
    fit = random_fit(deep, ubo2003(), 2, 2, np.random.default_rng(2))
    assert decoder_defines(deep, _decoder(fit)) == {}
    wide = Neural(latent=8, hidden=int(np.sqrt(MAX_WRITTEN_WEIGHTS)) + 1, layers=2)
    fit = random_fit(wide, ubo2003(), 2, 2, np.random.default_rng(2))
    assert decoder_defines(wide, _decoder(fit)) == {}
    model = Neural(latent=2, hidden=4, layers=2)
    fit = random_fit(model, ubo2003(), 2, 2, np.random.default_rng(2))
    p = _decoder(fit)
    assert decoder_defines(model, p)
    p["w1"][0, 0] = np.nan
    assert decoder_defines(model, p) == {}


@pytest.mark.parametrize("dtype", ["f32", "f16", "u8"])
def test_the_packer_writes_the_weights_as_stored(dtype):
    """f32: the fit's weights; f16 and u8: rounded to half, as the u_shared texture and the CPU reference hold
    them (gpu.storage.stored_fit)."""
    fit = random_fit("neural", ubo2003(), 4, 4, np.random.default_rng(3))
    packed = pack_fit(fit, dtype)
    model = Neural()
    p = _decoder(fit)
    stored = p if dtype == "f32" else {k: half(v).astype(np.float32) for k, v in p.items()}
    expect = decoder_defines(model, stored)
    assert expect and {k: packed.defines[k] for k in expect} == expect
    if dtype != "f32":
        assert decoder_defines(model, p) != expect                 # the rounding is visible in the literals
    np.testing.assert_array_equal(np.asarray(packed.shared, np.float32), model.decoder_rows(stored))


def test_the_limits_are_read_when_the_code_is_written(monkeypatch):
    """The renderer's choice follows the module's limits (the benchmark times both paths this way)."""
    fit = random_fit("neural", ubo2003(), 2, 2, np.random.default_rng(4))
    assert "NN_DECODE" in pack_fit(fit).defines
    monkeypatch.setattr(neural_glsl, "MAX_WRITTEN_WEIGHTS", 0)
    assert "NN_DECODE" not in pack_fit(fit).defines
