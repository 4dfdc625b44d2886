"""klobe compiles its LM solves once per shape bucket (``btfbench.models.klobe`` module docstring, "Compiled
shapes"): small fits pad the light axis with lights below every lobe's horizon, and the padded fit is the
unpadded one up to float round-off, with fewer compilations when light counts differ."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.fitting.compile_clock import compile_clock
from btfbench.models import klobe, klobe_fit
from btfbench.models.klobe import (LM_DEFAULTS, SMALL_FIELDS, PAD_LIGHT, SMALL_LIGHT_BUCKET, fit_fields,
                                   klobe_luminance, light_bucket, lobe_jacobian, lobe_residual)
from btfbench.fitting.options import LMOptions

OPTIONS = LMOptions(max_iter=50).resolved(**LM_DEFAULTS)
#: Fields of the small fits below (an RTI capture at 16 px has 256): under SMALL_FIELDS, batch SMALL_BATCH.
N_FIELDS = 200


def _hemisphere(rng, n: int) -> np.ndarray:
    """``n`` unit light directions ``[n, 3]`` with z >= 0.2 (an RTI dome's lights)."""
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.3
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def _fields(rng, lights: np.ndarray) -> np.ndarray:
    """Two-lobe luminance fields ``[N_FIELDS, L]`` at ``lights [L, 3]`` plus one dark and one NaN field."""
    axes = rng.normal(0.0, 0.2, (N_FIELDS, 2, 3)) + np.array([0.0, 0.0, 1.0])
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    exponents = rng.uniform([1.0, 8.0], [4.0, 30.0], (N_FIELDS, 2))
    peaks = rng.uniform([0.2, 0.1], [0.6, 0.5], (N_FIELDS, 2))  # a broad and a narrower lobe, peak values
    lobes = np.concatenate([axes * peaks[..., None] ** (1.0 / exponents[..., None]), exponents[..., None]],
                           axis=-1).astype(np.float32)
    fields = np.array(klobe_luminance(lobes[:, None], lights[None]), np.float32)
    fields[0] = 0.0
    fields[1, 3] = np.nan
    return fields


def _fit(fields, lights):
    return fit_fields(fields, lights, 2, OPTIONS)


def _unpadded(n_lights: int, small: bool = False) -> int:
    return int(n_lights)


def test_padded_lights_give_exactly_zero_residual_and_jacobian_rows(rng):
    theta = np.asarray(rng.normal(0.0, 1.0, (8, 16)), np.float32)  # [4k, B], k = 2, any axes and exponents
    lights = np.asarray([PAD_LIGHT] * 3, np.float32)
    y = np.zeros((3, 16), np.float32)
    assert np.all(np.asarray(lobe_residual(theta, y, (lights, 0.01))) == 0.0)
    assert np.all(np.asarray(lobe_jacobian(theta, y, (lights, 0.01))) == 0.0)


def test_light_bucket():
    assert light_bucket(38, small=True) == light_bucket(58, small=True) == SMALL_LIGHT_BUCKET == 64
    assert light_bucket(144, small=True) == light_bucket(192, small=True) == 256
    assert light_bucket(81, small=True) == 128 and light_bucket(64, small=True) == 64
    assert light_bucket(81) == 81 and light_bucket(38) == 38


@pytest.mark.slow  # 27 s: `pytest -m slow` and CI; the masked-light fit below checks the padding by default
def test_padded_fit_equals_unpadded_fit_and_compiles_less(rng, monkeypatch):
    """Padding 37 fitted lights to 64 changes the fit by float round-off only (lobes' luminance within 1e-4 of
    the field maximum and losses within 1e-3 relative + 1e-9 on at least 98 % of the fields; round-off may move
    where the LM stops on the others, every loss within 5e-3); a second capture with 35 lights then reuses the
    compiled solves (one per stage), while without buckets 33 lights compile them again."""
    assert N_FIELDS <= SMALL_FIELDS
    all_lights = _hemisphere(rng, 37)
    fields = _fields(rng, all_lights)

    padded_lobes, padded = _fit(fields, all_lights)
    with monkeypatch.context() as m:
        m.setattr(klobe_fit, "light_bucket", _unpadded)
        plain_lobes, plain = _fit(fields, all_lights)
    y_padded = np.asarray(klobe_luminance(padded_lobes[:, None], all_lights[None]))
    y_plain = np.asarray(klobe_luminance(plain_lobes[:, None], all_lights[None]))
    scale = np.nanmax(np.where(np.isfinite(fields), fields, np.nan), axis=1, keepdims=True)
    good = slice(2, None)
    # Round-off can move where the LM stops (its relative tolerance is 1e-4): on an AMD EPYC host one field of
    # 198 stopped 5 iterations later, at a 0.13 % lower loss, its lobes' luminance up to 4.4e-3 apart.  Every
    # other field agrees to round-off.
    close = np.all(np.abs(y_padded[good] - y_plain[good]) / scale[good] <= 1e-4, axis=1)
    assert close.mean() >= 0.98, np.flatnonzero(~close)
    np.testing.assert_allclose(padded["loss"][good][close], plain["loss"][good][close], rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(padded["loss"][good], plain["loss"][good], rtol=5e-3, atol=1e-9)
    for name in ("converged", "fallback"):
        np.testing.assert_array_equal(padded[name], plain[name])
    # The dark field gets null lobes, the NaN field null lobes and the fallback flag, padded or not.
    np.testing.assert_array_equal(padded_lobes[:2], np.tile([0.0, 0.0, 0.0, 1.0], (2, 2, 1)))
    assert padded["fallback"][1] and not padded["fallback"][0] and padded["iterations"][:2].tolist() == [0, 0]

    lights_35, lights_33 = _hemisphere(rng, 35), _hemisphere(rng, 33)
    fields_35, fields_33 = _fields(rng, lights_35), _fields(rng, lights_33)
    with compile_clock() as bucketed:
        _fit(fields_35, lights_35)
    with monkeypatch.context() as m:
        m.setattr(klobe_fit, "light_bucket", _unpadded)
        with compile_clock() as unbucketed:
            _fit(fields_33, lights_33)
    # Both compile the steps between the solves for their own light count; only the unbucketed one its two
    # LM solves (stage 1: 4 parameters, stage 2: 8).
    assert bucketed.compiles + 2 <= unbucketed.compiles, (bucketed.compiles, unbucketed.compiles)


@pytest.mark.slow  # 12 s: `pytest -m slow` and CI
@pytest.mark.parametrize("k", [2])
def test_small_fit_in_lanes_equals_one_loop(rng, k):
    """A small fit runs the refilled lanes (its batch padded to SMALL_BATCH); one while loop over the batch
    (``compact_every = 0``) gives the same fit to float round-off: luminance within 1e-4 of the field maximum,
    but for at most 3 % of the 198 fields, where round-off sends the LM down another path, and the same mean
    loss within 1 %.  Why not bit for bit: the lanes and the one loop are different compiled programs whose float
    round-off differs, and on a few fields that sends the LM down another path, to a loss of the same size
    (or, rarely, a lower one where the one loop stalls)."""
    import dataclasses

    lights = _hemisphere(rng, 30)
    fields = _fields(rng, lights)
    lanes, lane_stats = fit_fields(fields, lights, k, OPTIONS)
    one_loop, one_stats = fit_fields(fields, lights, k, dataclasses.replace(OPTIONS, compact_every=0))
    y_one = np.asarray(klobe_luminance(one_loop[2:, None], lights[None]))
    y_lanes = np.asarray(klobe_luminance(lanes[2:, None], lights[None]))
    off = np.abs(y_one - y_lanes).max(axis=1) / fields[2:].max(axis=1)
    assert np.count_nonzero(off > 1e-4) <= 0.03 * off.size, np.flatnonzero(off > 1e-4)
    np.testing.assert_allclose(np.mean(lane_stats["loss"]), np.mean(one_stats["loss"]), rtol=1e-2)
    np.testing.assert_array_equal(one_stats["fallback"], lane_stats["fallback"])


def test_small_fits_of_other_sizes_share_the_lm_programs(rng, monkeypatch):
    """Small fits of other field and light counts in one light bucket (RTI captures of other sizes) run the LM
    programs the first compiled: its batch is padded to SMALL_BATCH, the lanes' rounds do not depend on the
    batch (the preparation and finalisation run on the host), so the second compiles only the
    steps between the solves for its light count."""
    from btfbench.fitting.solvers import lanes

    assert klobe.SMALL_BATCH >= LMOptions().lanes  # every small fit runs its lanes at the default width
    widths = []
    solve = lanes._solve_lm_device  # klobe's lanes are refilled on the device (LM_DEFAULTS["refill"])
    monkeypatch.setattr(lanes, "_solve_lm_device", lambda *a, **kw: widths.append(a[4].shape) or solve(*a, **kw))
    lights_40 = _hemisphere(rng, 40)
    fit_fields(_fields(rng, lights_40)[:150], lights_40, 1, OPTIONS)
    assert widths and all(shape[0] >= klobe.SMALL_BATCH for shape in widths)  # the lanes, on the padded batch
    compiled = {name: getattr(lanes, name)._cache_size() for name in ("_device_lanes", "_lm_lanes", "_to_x_jit")}
    lights_45 = _hemisphere(rng, 45)
    lobes, stats = fit_fields(_fields(rng, lights_45)[:90], lights_45, 1, OPTIONS)
    assert {name: getattr(lanes, name)._cache_size() for name in compiled} == compiled
    assert lobes.shape == (90, 1, 4) and stats["iterations"][2:].min() > 0 and stats["converged"][2:].mean() > 0.9


def test_masked_light_fit_runs_the_full_fits_solves(monkeypatch):
    """A chunk of at most SHARED_SHAPE_FIELDS fields fitted on 27 of a BTF's 81 lights pads its light axis to
    81: after the full fit it compiles only the per-light-count steps, not the LM rounds; with the sharing off,
    29 lights compile those again.  The masked fit itself is
    the one of the 27 lights alone up to float round-off (losses within 1e-3 relative)."""
    from btfbench.data.synthetic import generate
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.options import FitOptions

    btf = generate("klobe", texels=8, seed=0)
    assert btf.height * btf.width * btf.n_views <= klobe.SHARED_SHAPE_FIELDS
    model = klobe.KLobe(lobes=1)
    lm = LMOptions(max_iter=30)

    def mask(n):
        return tuple(bool(b) for b in np.isin(np.arange(btf.n_lights), np.linspace(0, btf.n_lights - 1, n).astype(int)))

    from btfbench.fitting.solvers import lanes

    def lm_programs():  # klobe's device-refilled lanes and the host rounds of a narrow tail
        return lanes._device_lanes._cache_size() + lanes._lm_lanes._cache_size()

    fit_btf(model, btf, FitOptions(lm=lm, threads=1))
    rounds = lm_programs()
    with compile_clock() as shared:
        masked = fit_btf(model, btf, FitOptions(lm=lm, threads=1, light_mask=mask(27)))
    assert lm_programs() == rounds  # no LM program of its own
    with monkeypatch.context() as m:
        m.setattr(klobe_fit, "SHARED_SHAPE_FIELDS", 0)
        with compile_clock() as own:
            fit_btf(model, btf, FitOptions(lm=lm, threads=1, light_mask=mask(29)))
        alone = fit_btf(model, btf, FitOptions(lm=lm, threads=1, light_mask=mask(27)))
    assert lm_programs() > rounds
    assert shared.compiles + 1 <= own.compiles, (shared.compiles, own.compiles)
    np.testing.assert_allclose(masked.stats["loss"], alone.stats["loss"], rtol=1e-3, atol=1e-9)
