"""Scoring: the paper's mean absolute luminance error and friends, held-out lights, streaming reconstruction."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.colour import luminance
from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.fitting.evaluation import PSNR_PEAK, reconstruct, score, select_lights
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model
from btfbench.data.fit import Fit
from btfbench.fitting.driver import fit_btf

VIEWS = [0, 3, 12, 30]


def _btf(rng, h=2, w=3):
    s = ubo2003()
    views = s.__class__(name="ubo2003[4]", theta=s.theta[VIEWS], phi=s.phi[VIEWS])
    data = rng.uniform(0.1, 0.9, size=(len(VIEWS), 81, h, w, 3)).astype(np.float32)
    return BTF(data, views, s, name="noise")


def _constant_ptm_fit(btf, value):
    """A PTM fit whose luminance is ``value`` everywhere (only a5 set), neutral colour."""
    v, h, w = btf.n_views, btf.height, btf.width
    coeffs = np.zeros((v, h, w, 6), np.float32)
    coeffs[..., 5] = value
    return Fit(model_id="ptm", options={}, params={"coeffs": coeffs}, colour=np.ones((v, h, w, 3), np.float32),
               view_sampling=btf.view_sampling, light_sampling=btf.light_sampling, per_view=True)


def test_raw_scores_zero(rng):
    btf = _btf(rng)
    result = score(btf, fit_btf(get_model("raw"), btf))
    # Luminance of the same RGB in differently shaped arrays may differ in the last float32 bit, or not (it
    # depends on the CPU's vector width): the PSNR is then None, the documented value for an exact fit.
    assert result["mean_abs_luminance_error"] < 1e-7 and result["rmse"] < 1e-7
    assert (result["psnr"] is None if result["rmse"] == 0 else result["psnr"] > 130)
    assert result["nan_count"] == 0 and result["delta_e2000"] == pytest.approx(0, abs=1e-4)
    assert result["model"] == "raw"
    assert result["memory_bytes_per_texel"] == pytest.approx(81 * 3 * 4 * 4 + 4 * 81 * 3 * 4 / 6)


def test_constant_model_errors_by_hand(rng):
    btf = _btf(rng)
    y = btf.luminance()
    result = score(btf, _constant_ptm_fit(btf, 0.5))
    err = np.abs(y.astype(np.float64) - 0.5)
    assert result["mean_abs_luminance_error"] == pytest.approx(err.mean(), rel=1e-6)
    rmse = np.sqrt(np.mean(err ** 2))
    assert result["rmse"] == pytest.approx(rmse, rel=1e-6)
    assert result["psnr"] == pytest.approx(20 * np.log10(PSNR_PEAK / rmse), rel=1e-6)
    # Per ring: views 0 (pole), 3 (15 deg), 12 (30 deg), 30 (45 deg); lights over all six rings.
    assert set(result["view_theta_error"]) == {"0", "15", "30", "45"}
    assert result["view_theta_error"]["15"] == pytest.approx(err[1].mean(), rel=1e-6)
    assert result["light_theta_error"]["75"] == pytest.approx(err[:, 57:].mean(), rel=1e-6)
    assert result["delta_e2000"] > 0


def test_nonfinite_predictions_counted_as_black(rng):
    btf = _btf(rng)
    fit = _constant_ptm_fit(btf, 0.5)
    fit.params["coeffs"][1, 0, 2, 5] = np.nan
    result = score(btf, fit)
    assert result["nan_count"] == 81
    y = btf.luminance().astype(np.float64)
    pred = np.full_like(y, 0.5)
    pred[1, :, 0, 2] = 0.0
    assert result["mean_abs_luminance_error"] == pytest.approx(np.abs(y - pred).mean(), rel=1e-6)


def test_heldout_lights(rng):
    btf = _btf(rng)
    mask = np.ones(81, bool)
    mask[[2, 40, 77]] = False
    fit = fit_btf(get_model("ptm"), btf, FitOptions(light_mask=tuple(mask.tolist())))
    held = score(btf, fit, lights="heldout")
    fitted = score(btf, fit, lights="fitted")
    assert held["n_lights_scored"] == 3 and fitted["n_lights_scored"] == 78
    y_hat = reconstruct(fit, btf, lights=[2, 40, 77])
    expect = np.abs(y_hat - btf.luminance()[:, [2, 40, 77]]).mean()
    assert held["mean_abs_luminance_error"] == pytest.approx(expect, rel=1e-5)
    np.testing.assert_array_equal(select_lights(fit, 81, [5, 6])[0], [5, 6])
    with pytest.raises(ValueError, match="heldout"):
        select_lights(fit_btf(get_model("ptm"), btf), 81, "heldout")


def test_reconstruct_kinds_and_view_interpolation(rng):
    btf = _btf(rng)
    fit = fit_btf(get_model("ptm"), btf)
    y = reconstruct(fit, btf, views=[1, 2], lights=[0, 9])
    rgb = reconstruct(fit, btf, views=[1, 2], lights=[0, 9], kind="rgb")
    assert y.shape == (2, 2, 2, 3) and rgb.shape == (2, 2, 2, 3, 3)
    np.testing.assert_allclose(luminance(rgb), y, rtol=1e-5, atol=1e-6)
    # A view between the measured ones blends the neighbouring fields (weights sum to 1, so a texel-constant
    # model gives the same constant).
    const = _constant_ptm_fit(btf, 0.25)
    s = btf.view_sampling.__class__(name="between", theta=np.array([22.0]), phi=np.array([10.0]))
    y_mid = reconstruct(const, (s, btf.light_sampling), lights=[4])
    np.testing.assert_allclose(y_mid, 0.25, rtol=1e-6)
    assert np.all(np.isfinite(reconstruct(fit, (s, btf.light_sampling))))
    with pytest.raises(ValueError, match="kind"):
        reconstruct(fit, btf, kind="xyz")


def test_texel_size_mismatch_is_an_error(rng):
    fit = fit_btf(get_model("ptm"), _btf(rng))
    with pytest.raises(ValueError, match="texels"):
        score(_btf(rng, h=3, w=3), fit)


def test_delta_e_subsample_close_to_full(rng, monkeypatch):
    import btfbench.fitting.evaluation as metrics

    btf = _btf(rng, h=4, w=4)
    fit = fit_btf(get_model("ptm"), btf)
    full = score(btf, fit)["delta_e2000"]
    monkeypatch.setattr(metrics, "DELTA_E_SAMPLES", 200)  # every 7th of 1296 samples per view
    sub = score(btf, fit)["delta_e2000"]
    assert sub != full
    assert sub == pytest.approx(full, rel=0.1)


@pytest.mark.parametrize("n_lights, h, w, cap", [(81, 16, 16, 8192), (81, 4, 6, 100), (9, 64, 64, 4096),
                                                  (81, 3, 3, 1 << 13)])
def test_delta_e_subsample_strides_over_every_texel(n_lights, h, w, cap, monkeypatch):
    import btfbench.fitting.evaluation as metrics

    monkeypatch.setattr(metrics, "DELTA_E_SAMPLES", cap)
    n = n_lights * h * w
    seen = []
    for view in range(4):
        sub_l, sub_y, sub_x = metrics.delta_e_subsample(n_lights, h, w, view)
        flat = (sub_l * h + sub_y) * w + sub_x
        step = int(np.diff(flat)[0]) if flat.size > 1 else 1
        assert np.all(np.diff(flat) == step) and flat[0] == view % step and flat[-1] + step >= n
        assert flat.size <= cap and np.gcd(step, h * w) == 1 and step >= -(-n // cap)
        counts = np.bincount(sub_y * w + sub_x, minlength=h * w)
        assert counts.max() - counts.min() <= 1  # every texel equally often
        seen.append(set(flat.tolist()))
    if n <= cap:
        assert all(len(s) == n for s in seen)  # everything, every view
    else:
        assert seen[0] != seen[1]  # the next view samples other pairs


def test_delta_e_is_the_mean_over_views_of_the_subsample_mean(rng, monkeypatch):
    import btfbench.fitting.evaluation as metrics
    from btfbench.data.colour import delta_e2000

    btf = _btf(rng, h=4, w=4)
    fit = fit_btf(get_model("ptm"), btf)
    monkeypatch.setattr(metrics, "DELTA_E_SAMPLES", 300)  # step 5 (coprime with 16 texels)
    rgb = reconstruct(fit, btf, kind="rgb")  # [V, L, H, W, 3]
    per_view = [delta_e2000(np.asarray(btf.data[v])[idx], rgb[v][idx]).mean()
                for v in range(btf.n_views) for idx in [metrics.delta_e_subsample(btf.n_lights, 4, 4, v)]]
    assert score(btf, fit)["delta_e2000"] == pytest.approx(np.mean(per_view), rel=1e-5)


@pytest.mark.parametrize("n, parts", [(1, 1), (2, 2), (101, 3), (1000, 7), (4321, 5)])
def test_streamed_percentile_equals_numpy(n, parts):
    from btfbench.fitting.evaluation import _UpperTail

    rng = np.random.default_rng(n)
    values = rng.exponential(size=n)
    values[: n // 3] = np.round(values[: n // 3], 1)  # ties
    tail = _UpperTail(n, 99.0)
    for chunk in np.array_split(values, parts):
        tail.add(chunk)
    assert tail.value() == pytest.approx(np.percentile(values, 99), rel=1e-13, abs=0)


def test_tail_errors_by_hand(rng):
    """p99, max and the fraction over 0.1 of |dY| over every scored sample, all lights and held-out lights only."""
    btf = _btf(rng, h=3, w=4)
    fit = _constant_ptm_fit(btf, 0.5)
    err = np.abs(btf.luminance().astype(np.float64) - 0.5)  # [V, L, H, W]
    result = score(btf, fit)
    assert result["p99_abs_luminance_error"] == pytest.approx(np.percentile(err, 99), rel=1e-12)
    assert result["max_abs_luminance_error"] == pytest.approx(err.max(), rel=1e-12)
    assert result["frac_abs_luminance_error_over_0.1"] == pytest.approx((err > 0.1).mean(), rel=1e-12)
    assert 0 < result["frac_abs_luminance_error_over_0.1"] < 1
    # The p99 is not the mean nor the max here (a real tail statistic).
    assert result["mean_abs_luminance_error"] < result["p99_abs_luminance_error"] < result["max_abs_luminance_error"]
    held = [1, 30, 70]
    fit.record["heldout_lights"] = held
    sub = score(btf, fit, lights="heldout")
    e_held = err[:, held]
    assert sub["p99_abs_luminance_error"] == pytest.approx(np.percentile(e_held, 99), rel=1e-12)
    assert sub["max_abs_luminance_error"] == pytest.approx(e_held.max(), rel=1e-12)
    assert sub["frac_abs_luminance_error_over_0.1"] == pytest.approx((e_held > 0.1).mean(), rel=1e-12)
    assert sub["p99_abs_luminance_error"] != result["p99_abs_luminance_error"]


def test_rgb_is_luminance_times_colour_for_pca_at_full_size():
    """Regression: jit(vmap) of pca's evaluate_rgb returned other texels' luminance on CPU (jax 0.10.2) for 256
    texels x 81 lights (max |Y(RGB) - Y| 1.2, delta E 2000 7.8 instead of 2.1); RGB is now Y x colour."""
    from btfbench.data import synthetic
    from btfbench.data.colour import luminance as lum_of
    from btfbench.fitting.driver import fit_btf
    from btfbench.fitting.evaluation import field_prediction
    from btfbench.models import get_model, model_of

    btf = synthetic.generate("corduroy", texels=16, seed=0)
    fit = fit_btf(get_model("pca", components=8), btf)
    model = model_of(fit)
    for view in (0, 40):
        lum, rgb = field_prediction(fit, model, view, btf.views[view], btf.lights)
        np.testing.assert_allclose(lum_of(rgb), lum, atol=1e-5)
        np.testing.assert_allclose(rgb, lum[..., None] * fit.colour[view][None], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("model_id, opts, shape", [("klobe", {"lobes": 2}, (16, 16)), ("ptm", {}, (7, 9)),
                                                   ("lafortune", {"lobes": 1}, (16, 16)),
                                                   ("neural", {}, (9, 9)), ("pca", {"components": 4}, (16, 16)),
                                                   ("raw", {}, (7, 9))])
def test_fields_evaluated_together_equal_one_at_a_time(rng, model_id, opts, shape):
    """iter_reconstruction evaluates the fields (per-texel models: the views) of consecutive measured views in
    one call, padded to a full group; each view's values are those of its own call, measured or interpolated.
    pca and raw, whose fields have shared arrays of their own, stack them along a field axis."""
    from btfbench.data.directions import Sampling
    from btfbench.fitting import evaluation
    from btfbench.models import model_of
    from btfbench.models.testing import random_fit

    sampling = ubo2003()
    fit = random_fit(model_id, sampling, *shape, rng, **opts)
    model = model_of(fit)
    n = shape[0] * shape[1]
    group = evaluation.EVAL_TEXELS // n
    assert evaluation._stacks_fields(model, 81) != evaluation._shares_per_field(model, 81)
    assert 1 < group < 81  # several groups, the last one padded
    between = Sampling(name="between", theta=np.array([22.0, 50.0]), phi=np.array([10.0, 200.0]))
    # Measured views, two interpolated ones in the middle, then measured again.
    views = np.concatenate([sampling.vectors[:group + 3], between.vectors, sampling.vectors[40:]])
    lights = sampling.vectors[::7]
    got = list(evaluation.iter_reconstruction(fit, views, lights))
    assert len(got) == len(views)
    for i in [0, group - 1, group, group + 2, group + 3, group + 4, len(views) - 1]:
        view = views[i]
        if i in (group + 3, group + 4):  # interpolated: the blend of the 4 nearest fields, one at a time
            ids, wts = evaluation.light_weights_host(sampling, view)
            ref = [evaluation.field_prediction(fit, model, int(f) if model.per_view else None, view, lights)
                   for f, wt in zip(ids, wts) if wt > 0]
            ref_w = [float(wt) for wt in wts if wt > 0]
            want_y = evaluation._blend([r[0] for r in ref], ref_w)
            want_c = evaluation._blend([r[1] for r in ref], ref_w)
            if not model.per_view:
                want_y, want_c = evaluation.field_prediction(fit, model, None, view, lights)
        else:
            field = int(np.argmax(sampling.vectors @ view)) if model.per_view else None
            want_y, want_c = evaluation.field_prediction(fit, model, field, view, lights)
        np.testing.assert_allclose(got[i][0], want_y, rtol=2e-6, atol=1e-7)
        np.testing.assert_allclose(got[i][1], want_c, rtol=2e-6, atol=1e-7)


def test_rows_per_call_follow_the_model_width_and_leave_the_values_alone(rng, monkeypatch):
    """A wide decoder is evaluated in fewer rows per call (its intermediates within EVAL_CALL_BYTES), narrow
    models in EVAL_TEXELS; a neural fit's values are the same with any row count."""
    from btfbench.fitting import evaluation
    from btfbench.models import model_of
    from btfbench.models.testing import random_fit

    wide, narrow = get_model("neural", latent=32, hidden=64), get_model("ptm")
    assert evaluation.eval_rows(wide, 81) == 512  # 512 x 96 lights x 64 floats x 4 B = 12 MiB
    assert evaluation.eval_rows(get_model("neural", hidden=32), 81) == 1024
    assert evaluation.eval_rows(narrow, 81) == evaluation.EVAL_TEXELS
    assert evaluation.eval_rows(wide, 9) == 2048 and evaluation.eval_rows(get_model("neural", hidden=4096), 81) == 64
    sampling = ubo2003()
    fit = random_fit("neural", sampling, 24, 24, rng, latent=8, hidden=64)
    model = model_of(fit)
    lights = sampling.vectors[::5]
    monkeypatch.setattr(evaluation, "eval_rows", lambda m, n: 64)  # 9 calls of 64 rows
    got = evaluation.field_prediction(fit, model, None, sampling.vectors[7], lights)
    monkeypatch.setattr(evaluation, "eval_rows", lambda m, n: evaluation.EVAL_TEXELS)  # one call of 576 rows
    want = evaluation.field_prediction(fit, model, None, sampling.vectors[7], lights)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=2e-6, atol=1e-7)
