"""klobe fits that generalise: bounded lobes do not blow up between sparse lights, and the per-field
choice of k by cross-validation inside the fitted lights (``select="cv"``).

The failure these tests catch: with the old bounds (a lobe peak up to e^4 ~ 55x the field maximum, exponents up
to 256; ``LEGACY_BOUNDS``) LM parks a tall, narrow lobe between sparse fitted lights, and k = 3 scores far worse
than k = 1 on held-out lights.  Each generalisation test first shows the old bounds failing on its data.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.data.directions import Sampling, sph_to_vec, ubo2003
from btfbench.data.fit import Fit
from btfbench.fitting.driver import fit_btf, resolved_fit_options
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models.klobe import (LEGACY_BOUNDS, PEAK_MAX, KLobe, cv_folds, fit_fields, internal_to_pinned,
                                   klobe_luminance, lobe_exponent_bound, lobe_residual, lobes_used,
                                   peak_kappa)
from btfbench.models.lafortune import exponent_bound

#: The stated bound: k = 3's held-out RMSE is at most this multiple of k = 1's, i.e. its held-out PSNR at most
#: 1 dB below (the generalisation criterion of ``btfbench.experiments.studies.LOBE_TOLERANCE_DB``).
HELDOUT_RATIO = 10 ** (1 / 20)


def _lm(**kw) -> LMOptions:
    return resolved_fit_options(KLobe(), FitOptions(lm=LMOptions(**kw))).lm


OPTIONS = _lm(max_iter=50, compact_every=0)  # one while loop per solve: fewer compiled shapes


def _axes(rng, n, theta_lo, theta_hi):
    t = np.deg2rad(rng.uniform(theta_lo, theta_hi, n))
    p = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)


def _fields(lights, n, seed, exponents=(20.0, 60.0), two=True, noise=0.01):
    """Luminance fields ``[n, L]``: a broad lobe (n 1..3, peak 0.3..0.6, <= 20 deg off the normal) plus, with
    ``two``, a glossy one (exponent in ``exponents``, peak 0.3..0.8, 20..50 deg off), Gaussian noise of ``noise``
    x the field maximum, clipped at 0."""
    rng = np.random.default_rng(seed)
    amplitude = rng.uniform(0.3, 0.6, n)[:, None]
    y = amplitude * np.clip(_axes(rng, n, 0, 20) @ lights.T, 0, None) ** rng.uniform(1, 3, n)[:, None]
    if two:
        glossy = np.clip(_axes(rng, n, 20, 50) @ lights.T, 0, None) ** rng.uniform(*exponents, n)[:, None]
        y = y + rng.uniform(0.3, 0.8, n)[:, None] * glossy
    y = y + rng.normal(0, noise, y.shape) * y.max(axis=1, keepdims=True)
    return np.clip(y, 0, None).astype(np.float32)


def _dome():
    """48 lights like a hand-built RTI dome: 4 rings x 12 azimuths (theta 15, 35, 55, 72 deg), jittered."""
    rng = np.random.default_rng(0)
    theta = np.repeat([15.0, 35.0, 55.0, 72.0], 12) + rng.uniform(-4, 4, 48)
    phi = np.tile(np.arange(12) * 30.0, 4) + np.repeat([0, 15, 0, 15], 12) + rng.uniform(-6, 6, 48)
    return sph_to_vec(theta, phi).astype(np.float32)


def _heldout_rmse(fields, lights, held, k, **bounds):
    lobes, _ = fit_fields(fields[:, ~held], lights[~held], k, OPTIONS, **bounds)
    pred = np.asarray(klobe_luminance(jnp.asarray(lobes)[:, None], jnp.asarray(lights[held])[None]))
    return float(np.sqrt(np.mean((pred - fields[:, held]) ** 2))), lobes


@pytest.mark.parametrize("k", [1, 3])
def test_half_spacing_parametrisation_pinned_form(rng, k):
    """With ``kappa`` (the half-spacing peak bound) the pinned lobes evaluate to the internal model:
    ``h = g - n kappa`` (its Jacobian is checked in test_klobe.py's forward-mode test)."""
    lights = ubo2003().vectors.astype(np.float32)
    shared = (jnp.asarray(lights), jnp.asarray(0.05, jnp.float32))
    theta = np.concatenate([[rng.normal(0, 0.4), rng.normal(0, 0.4), np.log(rng.uniform(0.2, 0.8)),
                             rng.uniform(1, 30)] for _ in range(k)]).astype(np.float32)
    internal = 2.0 * np.asarray(lobe_residual(jnp.asarray(theta), np.zeros(len(lights), np.float32), shared))
    pinned = np.asarray(internal_to_pinned(jnp.asarray(theta[None]), jnp.asarray([2.0]), 0.05))
    got = np.asarray(klobe_luminance(jnp.asarray(pinned)[:, None], jnp.asarray(lights)[None]))[0]
    np.testing.assert_allclose(got, internal, rtol=1e-4, atol=1e-6)


def test_exponent_bound_is_lafortunes_and_the_fit_keeps_both_bounds():
    """klobe's exponent bound is Lafortune's light-spacing bound (same cos^n lobe shape); fitted lobes respect
    it and the peak bound: a lobe's value half a light spacing off its axis, ``peak cos(d / 2)^n``, is at most
    peak_max x the field's largest fitted sample, so its peak is at most twice that."""
    bonn = ubo2003().vectors
    assert lobe_exponent_bound(bonn) == pytest.approx(exponent_bound(bonn))
    lights = _dome()
    fields = _fields(lights, 64, seed=3, exponents=(100.0, 400.0))
    lobes, stats = fit_fields(fields, lights, 2, OPTIONS)
    n_max = lobe_exponent_bound(lights)
    assert 40 < n_max < 120  # a 48-light dome resolves far less than the old 256
    assert lobes[..., 3].max() <= n_max * (1 + 1e-5)
    peaks = np.linalg.norm(lobes[..., :3], axis=-1).astype(np.float64) ** lobes[..., 3]
    field_max = fields.max(axis=1, keepdims=True)
    kappa = peak_kappa(lights)
    assert kappa == pytest.approx(np.log(2) / exponent_bound(lights))
    assert np.all(peaks * np.exp(-lobes[..., 3] * kappa) <= PEAK_MAX * field_max * (1 + 1e-3))
    assert np.all(peaks <= 2 * PEAK_MAX * field_max * (1 + 1e-3))
    assert np.any(lobes[..., 3] > 0.99 * n_max)  # the true exponents (100-400) are beyond it: the bound acts
    np.testing.assert_array_equal(stats["lobes_used"], lobes_used(lobes))


@pytest.mark.slow  # 14 s: `pytest -m slow` and CI; the real sparse captures below check the same bound by default
def test_sparse_lights_k3_stays_within_bound_of_k1_and_old_bounds_do_not():
    """Synthetic sparse-light capture (48-light dome, 10 lights held out, a broad and a glossy lobe per field):
    k = 3's held-out RMSE stays within HELDOUT_RATIO x k = 1's; with the old bounds it does not."""
    lights = _dome()
    held = np.zeros(len(lights), bool)
    held[np.random.default_rng(1).choice(len(lights), 10, replace=False)] = True
    fields = _fields(lights, 512, seed=2)
    k1, _ = _heldout_rmse(fields, lights, held, 1)
    k3, _ = _heldout_rmse(fields, lights, held, 3)
    old_k1, _ = _heldout_rmse(fields, lights, held, 1, **LEGACY_BOUNDS)
    old_k3, old_lobes = _heldout_rmse(fields, lights, held, 3, **LEGACY_BOUNDS)
    assert old_k3 > 2 * old_k1, (old_k3, old_k1)  # the real failure, reproduced
    assert old_lobes[..., 3].max() > 2 * lobe_exponent_bound(lights[~held])
    assert k3 <= HELDOUT_RATIO * k1, (k3, k1)


def _rti(data: Path, name: str):
    folder = data / name
    if not (folder / "dirs.lp").is_file():
        pytest.skip(f"real capture {folder} not present")
    from btfbench.data.io.rti import read_rti

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_rti(folder, max_size=16)


@pytest.mark.parametrize("capture, legacy_fails", [("rti-realrti/item9", False), ("rti-realrti/item10", True)])
def test_real_sparse_capture_k3_stays_within_bound_of_k1(shared_data, capture, legacy_fails):
    """Two sparse real captures (48 lights, the real-data study's held-out 20 %, 16 px): k = 3 keeps its
    held-out RMSE within HELDOUT_RATIO x k = 1's; with the old bounds item10 does not (k = 3 is several times
    k = 1).  item9's old-bounds fit is chaotic (it may or may not overfit, depending on round-off of the
    machine), so only item10 checks that the test can fail."""
    from btfbench.fitting.evaluation import score

    btf = _rti(shared_data, capture)
    rng = np.random.default_rng(0)  # as btfbench.experiments.studies.real_data draws the held-out lights
    mask = np.ones(btf.n_lights, dtype=bool)
    mask[rng.choice(btf.n_lights, size=max(1, int(round(0.2 * btf.n_lights))), replace=False)] = False
    options = FitOptions(lm=LMOptions(max_iter=50, compact_every=0), light_mask=tuple(bool(b) for b in mask))

    def rmse(**kw):
        return score(btf, fit_btf(KLobe(select="fixed", **kw), btf, options), lights="heldout")["rmse"]

    k1, k3 = rmse(lobes=1), rmse(lobes=3)
    if legacy_fails:
        old_k1, old_k3 = rmse(lobes=1, **LEGACY_BOUNDS), rmse(lobes=3, **LEGACY_BOUNDS)
        assert old_k3 > 1.5 * old_k1, (old_k3, old_k1)
    assert k3 <= HELDOUT_RATIO * k1, (k3, k1)


@pytest.mark.slow  # about 17 s of CPU (45 s wall on the shared 2-core machine), most of it compiling the CV solves
def test_real_capture_default_lobe_choice_keeps_k1_where_fixed_k_loses(shared_data):
    """rti-realrti/item7 (47 lights, the real-data study's held-out 20 %, 16 px): fixed k = 3 loses more than
    1 dB of held-out PSNR against k = 1 (36.10 against 38.99 dB in benchmarks/bench_generalisation.py), the
    default per-field choice of at most 3 lobes keeps k = 1's within 0.1 dB."""
    from btfbench.fitting.evaluation import score

    btf = _rti(shared_data, "rti-realrti/item7")
    rng = np.random.default_rng(0)  # as btfbench.experiments.studies.real_data draws the held-out lights
    mask = np.ones(btf.n_lights, dtype=bool)
    mask[rng.choice(btf.n_lights, size=max(1, int(round(0.2 * btf.n_lights))), replace=False)] = False
    options = FitOptions(lm=LMOptions(max_iter=50), light_mask=tuple(bool(b) for b in mask))

    def psnr(model):
        return score(btf, fit_btf(model, btf, options), lights="heldout")["psnr"]

    k1, fixed3, default3 = psnr(KLobe(1)), psnr(KLobe(3, select="fixed")), psnr(KLobe(3))
    assert fixed3 < k1 - 1.0, (fixed3, k1)
    assert default3 >= k1 - 0.1, (default3, k1)


def test_cv_folds_are_seeded_and_balanced():
    a, b = cv_folds(38, 4, seed=0), cv_folds(38, 4, seed=0)
    np.testing.assert_array_equal(a, b)
    assert sorted(np.bincount(a).tolist()) == [9, 9, 10, 10]
    assert not np.array_equal(a, cv_folds(38, 4, seed=1))
    with pytest.raises(ValueError, match="folds"):
        cv_folds(3, 4)


@pytest.mark.slow  # about 45 s on the shared 2-core machine (CV: 3 folds + the final fit, 3 stages each)
def test_cv_picks_one_lobe_for_one_lobe_fields_and_two_for_two():
    """``select="cv"`` with up to 3 lobes on the Bonn lights: one-lobe fields get k = 1, two-lobe fields (a
    broad and a glossy lobe) k = 2; the unused lobes are null lobes, so the fit equals the chosen k's (to
    round-off, which can move where LM stops on a few fields)."""
    lights = ubo2003().vectors.astype(np.float32)
    one = _fields(lights, 64, seed=5, two=False, noise=0.005)
    two = _fields(lights, 64, seed=6, noise=0.005)
    lobes, stats = fit_fields(np.concatenate([one, two]), lights, 3, OPTIONS, select="cv", folds=3, seed=0)
    used = stats["lobes_used"]
    assert np.mean(used[:64] == 1) >= 0.9, np.bincount(used[:64], minlength=4)
    assert np.mean(used[64:] == 2) >= 0.8 and np.mean(used[64:] >= 2) >= 0.85, np.bincount(used[64:], minlength=4)
    fixed2, _ = fit_fields(two, lights, 2, OPTIONS)
    picked = used[64:] == 2
    y_cv = np.asarray(klobe_luminance(lobes[64:][picked][:, None], lights[None]))
    y_fixed = np.asarray(klobe_luminance(fixed2[picked][:, None], lights[None]))
    # The two fits solve batches of different widths (128 and 64 fields), which round differently; that can move
    # where LM stops (relative tolerance 1e-4): on an AMD EPYC host one field of 56 differed by up to 1e-4.
    close = np.all(np.abs(y_cv - y_fixed) <= 1e-5, axis=1)
    assert close.mean() >= 0.95, np.flatnonzero(~close)
    np.testing.assert_allclose(y_cv, y_fixed, atol=1e-3)


@pytest.mark.slow  # about 22 s on the shared 2-core machine, nearly all of it XLA compiling the fold solves
def test_cv_choice_is_recorded_in_the_fit():
    """The chosen-k histogram of a ``select="cv"`` fit is in its record (``lobes_used``), layout unchanged."""
    from btfbench.data.container import BTF

    bonn = ubo2003()
    lum = np.concatenate([_fields(bonn.vectors, 16, seed=7, two=False), _fields(bonn.vectors, 16, seed=8)])
    grey = np.repeat(lum.reshape(2, 4, 4, -1).transpose(0, 3, 1, 2)[..., None], 3, axis=-1)  # [2 views, L, 4, 4, 3]
    views = Sampling(name="two", theta=bonn.theta[[0, 20]], phi=bonn.phi[[0, 20]])
    btf = BTF(data=np.ascontiguousarray(grey), view_sampling=views, light_sampling=bonn)
    fit = fit_btf(KLobe(lobes=2, select="cv", folds=3), btf, FitOptions(lm=LMOptions(max_iter=30, compact_every=0)))
    assert fit.params["lobes"].shape == (2, 4, 4, 2, 4)
    used = fit.record["lobes_used"]
    assert set(used) == {"0", "1", "2"} and sum(used.values()) == 2 * 4 * 4
    counts = np.bincount(lobes_used(fit.params["lobes"]).ravel(), minlength=3)
    assert [used[str(i)] for i in range(3)] == counts.tolist()
    assert used["1"] >= 12 and used["2"] >= 12  # view 0: one-lobe fields, view 1: two-lobe fields


def test_options_are_checked():
    # the default is the per-field choice; the paper's fixed k keeps its label, and the options are all recorded
    assert KLobe(2).select == "cv" and KLobe(2).label == "klobe(lobes=2,select=cv)"
    assert KLobe(2, select="fixed").label == "klobe(lobes=2)"
    assert KLobe(3, select="cv", folds=5).label == "klobe(lobes=3,folds=5,select=cv)"
    assert KLobe(2).options()["select"] == "cv"
    assert KLobe(2).options()["peak_max"] == PEAK_MAX
    for bad in ({"peak_max": 0.0}, {"exponent_max": 0.1}, {"select": "aic"}, {"folds": 1}):
        with pytest.raises(ValueError):
            KLobe(**bad)
    with pytest.raises(ValueError, match="init='principal'"):
        fit_fields(np.ones((2, 81), np.float32), ubo2003().vectors, 2, OPTIONS, init="fixed", select="cv")


def test_default_is_the_per_field_choice_everywhere_a_user_asks_for_k_lobes():
    """get_model, the spec (CLI flags, ``btfbench models``) and the command line's ``--lobes K`` give
    ``select="cv"`` with its staged principal-direction start; ``--select fixed`` the paper's fixed k; a fit
    stored before ``select`` existed reads as fixed k."""
    import argparse

    from btfbench.cli.fit import add_arguments, model_from_args
    from btfbench.models import get_model, spec_of
    from btfbench.models.registry import model_of

    assert get_model("klobe", lobes=3).select == "cv"
    assert spec_of("klobe").option("select").default == "cv" and spec_of("klobe").option("select").flag
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    model = model_from_args(parser.parse_args(["data", "--model", "klobe", "--lobes", "3", "-o", "x.fit"]))
    assert (model.lobes, model.select) == (3, "cv")
    fixed = model_from_args(parser.parse_args(["data", "--model", "klobe", "--lobes", "3", "--select", "fixed",
                                               "-o", "x.fit"]))
    assert (fixed.lobes, fixed.select, fixed.label) == (3, "fixed", "klobe(lobes=3)")
    # the default combination is valid: cv scores the stages of the staged (principal-direction) fit
    lights = ubo2003().vectors
    lobes, stats = fit_fields(np.ones((2, 81), np.float32), lights, 2, OPTIONS, select=model.select)
    assert lobes.shape == (2, 2, 4) and np.all(np.isfinite(lobes))
    old = Fit("klobe", {"lobes": 2, "peak_max": PEAK_MAX}, {}, None, ubo2003(), ubo2003(), True)
    assert model_of(old).select == "fixed"
