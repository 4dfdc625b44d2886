"""Image-space evaluation protocol: metrics, frames, truth, evaluate, result files and the leaderboard."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from btfbench.data.errors import BTFFormatError
from btfbench.data.synthetic import generate
from btfbench.experiments.imageeval import (PROTOCOL, Frame, evaluate, fit_for_protocol, frame_metrics, frame_set,
                                            heldout_split, load_result, measured_frame_set)
from btfbench.experiments.imageeval.leaderboard import leaderboard_tables, read_results, render_markdown
from btfbench.experiments.imageeval.metrics import METRICS
from btfbench.experiments.imageeval.truth import SyntheticTruth, truth_kind
from btfbench.gpu.reference import raycast_gbuffer
from btfbench.gpu.render import raw_fit_from_btf
from btfbench.models import get_model

#: Truth against the sampled BTF at grid directions on the orthographic plane, linear RGB (values up to ~1.2):
#: the generator's own field at that pair, so float32 rounding only.
GRID_ATOL = 1e-6


# --- metrics ---------------------------------------------------------------------------------------------

def _test_image(n=48):
    y, x = np.mgrid[0:n, 0:n] / n
    base = (0.25 + 0.15 * np.sin(2 * np.pi * 4 * x))[..., None] * np.array([1.0, 0.7, 0.5])

    def highlight(dx):
        return np.exp(-((x - 0.5 - dx / n) ** 2 + (y - 0.45) ** 2) / 0.004)[..., None] * 0.8

    return base, highlight


def test_identical_frames_score_perfectly():
    rng = np.random.default_rng(1)
    img = rng.uniform(0.0, 0.6, (32, 32, 3))
    mask = np.ones((32, 32), bool)
    mask[:4] = False
    values, fmap = frame_metrics(img, img.copy(), mask, exposure=1.5, hdr=True)
    assert values["flip"] == 0.0 and values["flip_hdr"] == 0.0 and float(fmap.max()) == 0.0
    assert values["ssim"] == pytest.approx(1.0, abs=1e-12)
    assert values["psnr"] == float("inf")
    assert values["abs_dy"] == 0.0 and values["delta_e2000"] == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("kind", ["blur", "noise", "highlight shift"])
def test_metrics_rank_degradations_in_order(kind):
    base, highlight = _test_image()
    img = base + highlight(0)
    mask = np.ones(img.shape[:2], bool)
    rng = np.random.default_rng(0)
    make = {"blur": lambda s: gaussian_filter(img, (s, s, 0), mode="wrap"),
            "noise": lambda s: np.clip(img + s * rng.standard_normal(img.shape), 0, None),
            "highlight shift": lambda d: base + highlight(d)}[kind]
    levels = {"blur": [0.5, 1.0, 2.0], "noise": [0.01, 0.03, 0.1], "highlight shift": [1, 3, 6]}[kind]
    scores = [frame_metrics(img, make(level), mask, exposure=1.0, hdr=True)[0] for level in levels]
    for metric in METRICS:
        series = [s[metric] for s in scores]
        worse_is_larger = metric not in ("ssim", "psnr")
        assert series == sorted(series, reverse=not worse_is_larger), (metric, series)
        assert len(set(series)) == len(series), (metric, series)


def test_only_covered_pixels_count():
    rng = np.random.default_rng(2)
    truth = rng.uniform(0.1, 0.5, (24, 24, 3))
    test = truth.copy()
    mask = np.zeros((24, 24), bool)
    mask[8:16, 8:16] = True
    test[~mask] = 0.0                                       # garbage outside the surface
    values, _ = frame_metrics(truth, test, mask, exposure=1.0)
    assert values["abs_dy"] == 0.0 and values["psnr"] == float("inf")


# --- frames ------------------------------------------------------------------------------------------

def test_frame_set_is_a_pure_function_of_the_data_hash_and_protocol():
    a = frame_set("sha256:abc", 12, 64)
    assert a == frame_set("sha256:abc", 12, 64)
    assert a[:5] == frame_set("sha256:abc", 5, 64)           # frame i depends on i, not on the count
    other = frame_set("sha256:abd", 12, 64)
    assert [f.view for f in other] != [f.view for f in a]
    assert [Frame.from_json(json.loads(json.dumps(f.to_json()))) for f in a] == a
    with pytest.raises(ValueError, match="protocol"):
        frame_set("sha256:abc", 12, 64, protocol="btfbench-eval/0")


def test_frame_set_quotas_and_scenes():
    frames = frame_set("sha256:0123", 12, 32)
    assert sum(f.light[0] >= 70 for f in frames) >= 3 and sum(f.view[0] >= 60 for f in frames) >= 3
    assert {f.scene for f in frames} == {"plane", "sphere", "torus"}
    assert all(0 <= f.view[0] < 90 and 0 <= f.light[0] < 90 for f in frames)
    from btfbench.gpu.scene import material_tiling

    assert all(f.tiling == material_tiling(f.scene, (64, 64)) for f in frames)
    assert frame_set("sha256:0123", 3, 32, texels=(16, 16))[1].tiling == material_tiling("sphere", (16, 16))


@pytest.mark.parametrize("n, size", [(0, 32), (4, 0)])
def test_frame_set_refuses_empty(n, size):
    with pytest.raises(ValueError, match="at least 1"):
        frame_set("sha256:0", n, size)


# --- truth -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def corduroy():
    return generate("corduroy", 16, seed=0)


@pytest.mark.parametrize("material", ["corduroy", "proposte", "flat", "lafortune"])
@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
def test_truth_equals_sampled_btf_at_grid_directions(material, filter, corduroy):
    btf = corduroy if material == "corduroy" else generate(material, 16, seed=1)
    assert truth_kind(btf) == "synthetic"
    truth = SyntheticTruth(btf)
    vs, ls = btf.view_sampling, btf.light_sampling
    for view, light in [(40, 10), (75, 80), (0, 0), (62, 33)]:
        frame = Frame(0, "plane", (float(vs.theta[view]), float(vs.phi[view])),
                      (float(ls.theta[light]), float(ls.phi[light])), 16, (1.0, 1.0), filter)
        image = truth.render(frame, raycast_gbuffer("plane", frame.camera, 16))
        np.testing.assert_allclose(image, btf.data[view, light], rtol=0, atol=GRID_ATOL)


def test_curved_truth_is_the_generator_per_pixel(corduroy):
    """On the sphere every pixel has its own directions: the truth at a pixel equals the generator's value at
    that pixel's texel, view and light (per-point renderer, exact light)."""
    from btfbench.data.synthetic.pointwise import PointwiseRenderer
    from btfbench.data.synthetic.surfaces import surface
    from btfbench.experiments.imageeval.truth import pixel_directions

    frame = Frame(0, "sphere", (50.0, 20.0), (40.0, 200.0), 24, (2.0, 1.0), "nearest")
    gb = raycast_gbuffer("sphere", frame.camera, 24)
    image = SyntheticTruth(corduroy).render(frame, gb)
    v, l, uv = pixel_directions(gb, frame.camera, frame.lights[0])
    from btfbench.experiments.imageeval.truth import texel_stencil

    rows, cols, _ = texel_stencil(uv, (2.0, 1.0), (16, 16), "nearest")
    renderer = PointwiseRenderer(surface("corduroy", 16, 0), base_lights=corduroy.light_sampling)
    for p in (0, len(v) // 3, len(v) // 2, len(v) - 1):
        expect = renderer.radiance(cols[p:p + 1, 0].astype(float), rows[p:p + 1, 0].astype(float), v[p], l[p])
        np.testing.assert_allclose(image[gb["mask"]][p], expect[0], atol=1e-6)
    assert image[gb["mask"]].max() > 0.05 and np.all(image[~gb["mask"]] == 0)


# --- evaluate and result files -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def flat_result():
    btf = generate("flat", 8, seed=0)
    return btf, evaluate(btf, [raw_fit_from_btf(btf)], frames=3, size=16, device="cpu")


def test_evaluate_tables_and_arrays(flat_result):
    btf, result = flat_result
    assert result.info["protocol"] == PROTOCOL and result.info["data"]["hash"] == btf.content_hash
    assert list(result.summary.model) == ["raw"] and len(result.per_frame) == 3
    assert [f.index for f in result.frames] == [0, 1, 2]
    for truth, mask, rgb, fmap in zip(result.truth, result.masks, result.renders["raw"], result.flip_maps["raw"]):
        assert truth.shape == rgb.shape == (16, 16, 3) and mask.shape == fmap.shape == (16, 16) and mask.any()
    # flat is view independent: away from grazing lights the raw model errs by its light interpolation only
    assert (result.per_frame.flip[result.per_frame.light_theta < 70] < 0.1).all()
    assert (result.per_frame.flip > 0).all()


def test_result_files_and_leaderboard(flat_result, tmp_path):
    _, result = flat_result
    out = result.save(tmp_path / "eval")
    names = sorted(p.name for p in (out / "frames").iterdir())
    assert "frame00-truth.npy" in names and "frame02-raw-flip.png" in names and "frame01-raw.png" in names
    assert np.load(out / "frames" / "frame01-raw.npy").dtype == np.float32
    frames = json.loads((out / "frames.json").read_text())["frames_list"]
    assert [Frame.from_json(f) for f in frames] == result.frames
    (result_file,) = sorted((out / "results").glob("*.json"))
    record = load_result(result_file)
    assert record["protocol"] == PROTOCOL and record["model"]["label"] == "raw"
    assert {"flip", "ssim", "psnr", "abs_dy", "delta_e2000"} <= set(record["metrics"])
    assert record["versions"]["flip-evaluator"] and record["bytes_per_texel"] > 0
    tables = leaderboard_tables(read_results([out]))
    assert len(tables) == 1 and tables[0]["rows"][0][0] == "raw"
    assert "| raw |" in render_markdown(tables)


def _copy_result(src, dst, **changes):
    record = json.loads(src.read_text())
    for path, value in changes.items():
        node = record
        keys = path.split(".")
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
    dst.write_text(json.dumps(record))
    return dst


def test_leaderboard_refuses_mixed_protocols_and_hashes(flat_result, tmp_path):
    _, result = flat_result
    out = result.save(tmp_path / "eval")
    (src,) = sorted((out / "results").glob("*.json"))
    other_protocol = _copy_result(src, tmp_path / "v2.json", protocol="btfbench-eval/2")
    with pytest.raises(ValueError, match="different protocol versions"):
        read_results([src, other_protocol])
    with pytest.raises(BTFFormatError, match="protocol 'btfbench-eval/2'"):
        read_results([other_protocol])
    other_hash = _copy_result(src, tmp_path / "h.json", **{"data.hash": "sha256:" + "0" * 64})
    with pytest.raises(ValueError, match="one data hash"):
        leaderboard_tables(read_results([src, other_hash]))
    other_truth = _copy_result(src, tmp_path / "t.json", **{"data.truth": "measured"})
    with pytest.raises(ValueError, match="one kind of truth"):
        leaderboard_tables(read_results([src, other_truth]))


# --- measured data -----------------------------------------------------------------------------------

def test_measured_frames_are_heldout_pairs_and_truth_is_the_measured_image():
    btf = generate("klobe", 8, seed=0)                      # per-view analytic material: no off-grid truth
    assert truth_kind(btf) == "measured"
    _, hv, _, hl = heldout_split(btf.view_sampling, btf.light_sampling)
    frames = measured_frame_set(btf.content_hash, btf.view_sampling, btf.light_sampling, 8, 8)
    assert all(f.view_index in hv and f.light_index in hl and f.scene == "plane" for f in frames)
    assert sum(f.light[0] >= 70 for f in frames) >= 1
    raw = fit_for_protocol(btf, get_model("raw"))
    assert len(raw.view_sampling) < btf.n_views and set(hl) <= set(raw.record["heldout_lights"])
    result = evaluate(btf, [raw], frames=4, size=8, device="cpu")
    for f, truth in zip(result.frames, result.truth):
        np.testing.assert_allclose(truth, btf.data[f.view_index, f.light_index], atol=1e-6)
    assert result.summary.flip_mean[0] > 0                  # the held-out samples are not in the fit
    with pytest.raises(ValueError, match="held-out"):
        evaluate(btf, [raw_fit_from_btf(btf)], frames=2, size=8, device="cpu")


# --- the paper's ordering in image space -------------------------------------------------------------

@pytest.mark.slow
def test_corduroy_raw_above_zero_and_klobe_below_lafortune(corduroy):
    from btfbench.fitting.driver import fit_btf

    fits = [raw_fit_from_btf(corduroy), fit_btf(get_model("klobe", lobes=2, select="fixed"), corduroy),
            fit_btf(get_model("lafortune", lobes=2), corduroy)]
    result = evaluate(corduroy, fits, frames=4, size=32, device="cpu")
    flip = dict(zip(result.summary.model, result.summary.flip_mean))
    assert flip["raw"] > 0.01
    assert flip["klobe(lobes=2)"] < min(v for k, v in flip.items() if k.startswith("lafortune"))
