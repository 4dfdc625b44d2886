"""Image-space evaluation of the path-traced yarn materials: truth kind, the path tracer's truth at the frames'
exact directions, plane-only frames, and `evaluate` end to end.  Every test that needs Mitsuba skips with the
reason when it is not installed."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import get_sampling
from btfbench.data.synthetic import generate, mitsuba_backend
from btfbench.experiments.imageeval import evaluate
from btfbench.experiments.imageeval.evaluate import frames_of, split_record, training_data
from btfbench.experiments.imageeval.protocol import SCENES, Frame, frame_set
from btfbench.experiments.imageeval.truth import PathTracedTruth, truth_kind, truth_stream
from btfbench.gpu.reference import raycast_gbuffer
from btfbench.gpu.render import raw_fit_from_btf

REASON = mitsuba_backend.mitsuba_reason()
needs_mitsuba = pytest.mark.skipif(REASON is not None, reason=REASON or "")

TEXELS, SPP = 8, 4


@pytest.fixture(scope="module")
def twill(tmp_path_factory):
    """yarn_twill, 8 x 8 texels, 4 spp, the Bonn sampling, rendered once (its own cache folder)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("BTFBENCH_PATHTRACED_CACHE", str(tmp_path_factory.mktemp("pathtraced-cache")))
    try:
        yield generate("yarn_twill", TEXELS, seed=0, spp=SPP)
    finally:
        mp.undo()


@needs_mitsuba
def test_a_clean_pathtraced_rendering_has_its_own_truth_kind_and_holds_nothing_out(twill):
    assert truth_kind(twill) == "pathtraced"
    assert training_data(twill) == (twill, None)
    record = split_record(twill)
    assert record["truth"] == "pathtraced" and record["heldout_views"] == [] and record["heldout_lights"] == []
    # A crop or a capture of it is measured data again.
    crop = BTF(data=twill.data[:, :, :4, :4], view_sampling=twill.view_sampling,
               light_sampling=twill.light_sampling, name="crop", meta=twill.meta)
    assert truth_kind(crop) == "measured"


@needs_mitsuba
def test_truth_at_a_grid_pair_with_the_view_stream_is_the_stored_btf(twill):
    """The same geometry, settings, seed and stream give the stored values: at (view i, light j), stream i."""
    truth = PathTracedTruth(twill)
    assert truth.info["spp"] == SPP and truth.info["seed"] == 0
    vs, ls = twill.view_sampling.vectors, twill.light_sampling.vectors
    for view, light in [(0, 0), (40, 10), (75, 80)]:
        field = truth.texel_field(vs[view], ls[light], view)
        np.testing.assert_array_equal(field, twill.data[view, light])


@needs_mitsuba
def test_truth_frame_at_a_grid_pair_agrees_with_the_stored_btf_within_noise(twill):
    """A plane frame at a grid pair, one pixel per texel, nearest filter: the frame's own stream gives other paths,
    so the truth and the stored image differ by path-tracing noise only (a 4-spp estimate per texel)."""
    truth = PathTracedTruth(twill)
    vs, ls = twill.view_sampling, twill.light_sampling
    view, light = 40, 10
    frame = Frame(3, "plane", (float(vs.theta[view]), float(vs.phi[view])),
                  (float(ls.theta[light]), float(ls.phi[light])), TEXELS, (1.0, 1.0), "nearest")
    image = truth.render(frame, raycast_gbuffer("plane", frame.camera, TEXELS))
    stored = twill.data[view, light]
    assert not np.array_equal(image, stored)                           # another stream: other paths
    np.testing.assert_allclose(image.mean(), stored.mean(), rtol=0.1)
    assert np.abs(image - stored).mean() < 0.5 * stored.mean()
    assert truth_stream(frame) not in range(twill.n_views)
    with pytest.raises(ValueError, match="orthographic plane only"):
        sphere = dataclasses.replace(frame, scene="sphere")
        truth.render(sphere, raycast_gbuffer("sphere", sphere.camera, TEXELS))


@needs_mitsuba
def test_frames_are_planes_off_the_grid_and_a_pure_function_of_the_data(twill):
    frames = frames_of(twill, 8, 16)
    assert frames == frames_of(twill, 8, 16) and frames[:3] == frames_of(twill, 3, 16)
    assert {f.scene for f in frames} == {"plane"}
    # The synthetic rule's directions, on the plane: the same seeded draws as frame_set's.
    drawn = frame_set(twill.content_hash, 8, 16, SCENES, texels=(TEXELS, TEXELS))
    assert [(f.view, f.light) for f in frames] == [(f.view, f.light) for f in drawn]
    grid_v = {(round(t, 3), round(p, 3)) for t, p in zip(twill.view_sampling.theta, twill.view_sampling.phi)}
    assert not any((round(f.view[0], 3), round(f.view[1], 3)) in grid_v for f in frames)
    assert sum(f.light[0] >= 70 for f in frames) >= 2 and sum(f.view[0] >= 60 for f in frames) >= 2


@needs_mitsuba
def test_evaluate_end_to_end_raw_errs_off_the_grid(twill, tmp_path):
    result = evaluate(twill, [raw_fit_from_btf(twill)], frames=2, size=16, device="cpu")
    assert result.info["data"]["truth"] == "pathtraced" and result.info["data"]["hdr"] is True
    assert result.info["data"]["truth_renderer"]["spp"] == SPP
    assert [f.scene for f in result.frames] == ["plane", "plane"]
    for truth, mask in zip(result.truth, result.masks):
        assert truth.dtype == np.float32 and mask.all() and truth[mask].mean() > 0
    flip = float(result.summary.flip_mean.iloc[0])
    assert 0.0 < flip < 1.0
    result.save(tmp_path / "eval")
    frames = json.loads((tmp_path / "eval" / "frames.json").read_text())
    assert frames["data"]["truth"] == "pathtraced"
    record = result.records()[0]
    assert record["data"]["truth"] == "pathtraced" and record["data"]["truth_renderer"]["seed"] == 0


@needs_mitsuba
def test_provenance_that_does_not_regenerate_the_tile_is_refused(twill):
    meta = json.loads(json.dumps(twill.meta))
    meta["pathtrace"]["scene"]["geometry_hash"] = "0" * 16
    other = BTF(data=twill.data, view_sampling=twill.view_sampling, light_sampling=twill.light_sampling,
                name="tampered", meta=meta)
    with pytest.raises(ValueError, match="tampered: its recorded yarn geometry"):
        PathTracedTruth(other)


def test_without_mitsuba_evaluate_stops_before_rendering(monkeypatch):
    """A path-traced store's truth needs Mitsuba: without it, the one-line reason naming the extra, before any
    frame is rendered."""
    monkeypatch.setitem(sys.modules, "mitsuba", None)                  # import mitsuba raises ImportError
    monkeypatch.setattr(mitsuba_backend, "_chosen", {})                # no variant chosen yet in this process
    bonn = get_sampling("ubo2003")
    meta = {"generator": "btfbench.data.synthetic", "material": "yarn_twill", "texels": 4, "seed": 0,
            "pathtrace": {"settings": {"spp": 2}, "seed": 0}}
    btf = BTF(data=np.full((len(bonn), len(bonn), 4, 4, 3), 0.2, np.float32), view_sampling=bonn,
              light_sampling=bonn, name="fake-twill", meta=meta)
    assert truth_kind(btf) == "pathtraced"
    with pytest.raises(mitsuba_backend.MitsubaUnavailable, match=r"mitsuba is not importable.*\.\[mitsuba\]"):
        evaluate(btf, [raw_fit_from_btf(btf)], frames=1, size=8, device="cpu")
