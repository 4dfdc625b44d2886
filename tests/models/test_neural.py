"""``neural``: recovery of a BTF made by a known decoder, latent-size ordering, bad texels, held-out lights,
seeding, streaming over several chunks, memory accounting and the fit record.

Data: 8 x 8 texels, every third UBO2003 view (27) x all 81 lights, luminance from a known decoder
(``Neural(latent=4, hidden=16)``, :meth:`Neural.random_params` with smooth latents, seed 5) times a known
per-texel colour; 16 lights (seeded) are held out of every fit.  Sizes keep each test to a few seconds on 2
cores: the jit compilation of a training visit (about a second) is most of it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, ubo2003
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.evaluation import reconstruct, score
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model
from btfbench.models.neural import Neural
from btfbench.models.testing import random_fit

TRUE_MODEL = Neural(latent=4, hidden=16)
#: Small, fast settings used by most tests here (one compilation shared by the tests that use them).
FAST = Neural(latent=4, hidden=16, steps=800, batch=2048)


def _views() -> Sampling:
    s = ubo2003()
    idx = np.arange(0, 81, 3)
    return Sampling("ubo2003[::3]", s.theta[idx], s.phi[idx])


@pytest.fixture(scope="module")
def known():
    """``(btf, truth fit, light mask)``: luminance of a known decoder times a known colour."""
    views, lights = _views(), ubo2003()
    truth = random_fit(TRUE_MODEL, (views, lights), 8, 8, np.random.default_rng(5), smooth=True)
    y = reconstruct(truth, (views, lights))                                  # [V, L, H, W]
    btf = BTF((y[..., None] * truth.colour[None, None]).astype(np.float32), views, lights, name="known-decoder")
    mask = np.ones(lights.__len__(), bool)
    mask[np.random.default_rng(1).choice(len(lights), 16, replace=False)] = False
    return btf, truth, tuple(bool(m) for m in mask)


def _fit(model, btf, mask, **kw):
    return fit_btf(model, btf, FitOptions(light_mask=mask, **kw))


def test_recovers_a_btf_made_by_a_known_decoder(known):
    """Function error (mean |dY|) below 0.015 -- under 4 % of the mean luminance 0.40 -- on the fitted and on the
    held-out lights; measured 0.0085 / 0.0087 (2 % of the mean).  The colour is recovered exactly."""
    btf, truth, mask = known
    fit = _fit(dataclasses.replace(TRUE_MODEL, steps=1500), btf, mask)
    mean_y = float(np.mean(np.abs(reconstruct(truth, btf))))
    fitted = score(btf, fit, lights="fitted")["mean_abs_luminance_error"]
    heldout = score(btf, fit, lights="heldout")["mean_abs_luminance_error"]
    assert 0.3 < mean_y < 0.5
    assert fitted < 0.015 and heldout < 0.015, (fitted, heldout)
    np.testing.assert_allclose(fit.colour, truth.colour, atol=1e-5)
    assert fit.record["heldout_lights"] == [i for i, m in enumerate(mask) if not m]
    assert np.all(fit.stats["converged"]) and not np.any(fit.stats["fallback"])


def test_more_latent_dimensions_never_fit_worse_on_the_training_lights(known):
    """Final training MSE (every fitted sample) for latent = 1, 2, 4, 8 at the same steps and seed: non-increasing
    (measured 6.6e-4, 3.3e-4, 1.8e-4, 1.3e-4 at 800 steps of 2048 samples)."""
    btf, _, mask = known
    mse = []
    for c in (1, 2, 4, 8):
        fit = _fit(dataclasses.replace(FAST, latent=c), btf, mask)
        mse.append(fit.record["training"]["final_train_mse"])
        assert mse[-1] == pytest.approx(float(np.mean(fit.stats["loss"])), rel=1e-6)
    assert all(b <= a for a, b in zip(mse, mse[1:])), mse


def test_one_bad_texel_does_not_spoil_the_batch(known):
    """Half the samples of texel (2, 3) NaN, texel (5, 6) all +Inf: both flagged as fallback, every parameter
    finite, no optimiser step skipped, the other texels fitted as well as without them, and texel (2, 3) fitted
    on its finite half."""
    btf, _, mask = known
    clean = _fit(FAST, btf, mask)
    data = np.array(btf.data)
    data[::2, :, 2, 3] = np.nan
    data[:, :, 5, 6] = np.inf
    dirty_btf = BTF(data, btf.view_sampling, btf.light_sampling, name="dirty")
    dirty = _fit(FAST, dirty_btf, mask)
    for name, arr in dirty.params.items():
        assert np.all(np.isfinite(arr)), name
    expect = np.zeros((8, 8), bool)
    expect[2, 3] = expect[5, 6] = True
    np.testing.assert_array_equal(dirty.stats["fallback"], expect)
    n_fit = sum(mask)
    assert dirty.record["nonfinite_samples"] == 3 * (14 * n_fit + 27 * n_fit)
    assert dirty.record["training"]["skipped_steps"] == 0
    good = ~expect
    assert np.mean(dirty.stats["loss"][good]) < 1.5 * np.mean(clean.stats["loss"][good])
    assert dirty.stats["loss"][2, 3] < 5 * np.mean(clean.stats["loss"][good])   # its finite samples only
    assert np.all(np.isfinite(reconstruct(dirty, btf)))


def test_trains_on_the_fitted_lights_only_and_is_seeded(known):
    """Held-out lights set to NaN change nothing, bit for bit (they are never read); another seed gives
    another fit."""
    btf, _, mask = known
    data = np.array(btf.data)
    data[:, ~np.asarray(mask)] = np.nan
    poisoned = BTF(data, btf.view_sampling, btf.light_sampling, name="poisoned")
    a = _fit(FAST, btf, mask)
    b = _fit(FAST, poisoned, mask)
    assert b.record["nonfinite_samples"] == 0 and not np.any(b.stats["fallback"])
    for name in a.params:
        np.testing.assert_array_equal(a.params[name], b.params[name], err_msg=name)
    other = _fit(FAST, btf, mask, seed=1)
    assert not np.array_equal(other.params["latent"], a.params["latent"])
    assert a.record["training"]["seed"] == 0 and other.record["training"]["seed"] == 1


def test_streams_several_chunks(known):
    """chunk_texels=16: 4 chunks of 2 rows, visited in 4 epochs, then each chunk's latents refitted to the final
    decoder: every chunk's mean loss within 3.5x that of the one-chunk fit (measured 1.9x to 2.8x; without the
    refit the first chunks were 15x worse, the decoder having moved on to the later ones)."""
    btf, _, mask = known
    one = _fit(FAST, btf, mask)
    many = _fit(FAST, btf, mask, chunk_texels=16)
    tr = many.record["training"]
    assert (tr["chunks"], tr["epochs"]) == (4, FAST.epochs)
    assert tr["steps"] == tr["steps_per_visit"] * 4 * FAST.epochs >= FAST.steps
    assert tr["latent_refit_steps_per_chunk"] == FAST.steps // 4
    per_chunk = many.stats["loss"].reshape(4, 16).mean(axis=1)
    assert np.all(per_chunk < 3.5 * float(np.mean(one.stats["loss"]))), per_chunk


def test_record_has_the_loss_curve_fit_time_and_throughput(known):
    btf, _, mask = known
    fit = _fit(FAST, btf, mask)
    tr = fit.record["training"]
    assert tr["steps"] == FAST.steps and tr["batch"] == FAST.batch and tr["optimizer"].startswith("optax")
    curve = np.asarray(tr["loss_curve"])
    assert 1 < len(curve) <= 200 and np.all(np.isfinite(curve))
    assert curve[-1] < 0.2 * curve[0]
    assert tr["samples"] == FAST.steps * FAST.batch and tr["samples_per_s"] > 0
    assert tr["latent_refit_steps_per_chunk"] == 0                      # one chunk: nothing to refit
    assert 0 < tr["train_seconds"] <= fit.record["fit_wall_s"]


def test_memory_is_latents_and_colour_per_texel_plus_the_decoder_once():
    model = get_model("neural")
    decoder = (8 + 6) * 32 + 32 + 32 * 32 + 32 + 32 + 1
    assert sum(int(np.prod(s)) for s in model.shared_shapes(81).values()) == decoder == 1569
    assert model.memory_bytes(16, 16, 81, 81) == (16 * 16 * (8 + 3) + decoder) * 4
    # amortised: the decoder's share of a texel falls with the texture size, views and lights do not matter
    assert model.memory_bytes(256, 256, 151, 151) == (256 * 256 * 11 + decoder) * 4


@pytest.mark.parametrize("bad", [{"latent": 0}, {"hidden": 0}, {"layers": 0}, {"steps": 0}, {"batch": 0},
                                 {"learning_rate": 0.0}, {"learning_rate": float("nan")}, {"latent": 2.5}])
def test_bad_options_are_refused(bad):
    with pytest.raises(ValueError, match="neural needs"):
        Neural(**bad)


def test_block_rates_are_the_schedule_at_the_blocks_steps_then_zeros():
    """A block's learning rates are the schedule's own values at its steps, bit for bit (the schedule is evaluated
    on the whole block, one shape for every block, and cut), and 0 on the padded steps of a short last block."""
    from btfbench.models import neural

    total = 3 * neural.BLOCK_STEPS + 11  # a short last block
    schedule = neural._schedule(0.03, total)
    for first in range(0, total, neural.BLOCK_STEPS):
        active = min(neural.BLOCK_STEPS, total - first)
        lr = neural._block_rates(schedule, first, active)
        assert lr.shape == (neural.BLOCK_STEPS,) and lr.dtype == np.float32
        np.testing.assert_array_equal(lr[:active], np.asarray(schedule(np.arange(first, first + active)), np.float32))
        assert not lr[active:].any()
    assert active == 11 and lr[:active].min() > 0
