"""Rate-distortion arithmetic: storage bytes per precision, Pareto and hull points, Bjontegaard delta rate."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.experiments.ratedistortion import bd_rate, pareto_mask, rd_hull, storage_bytes
from btfbench.models import get_model

# A curve of the usual shape: quality grows with the log of the bytes, with diminishing returns.
RATE = np.array([20.0, 45.0, 100.0, 300.0, 900.0])
PSNR = np.array([22.0, 25.5, 28.0, 30.5, 32.0])


def test_bd_rate_of_a_curve_against_itself_is_zero():
    assert bd_rate(RATE, PSNR, RATE, PSNR) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("factor, expected", [(2.0, 100.0), (0.5, -50.0), (1.1, 10.0)])
def test_bd_rate_of_a_uniformly_scaled_copy(factor, expected):
    assert bd_rate(RATE, PSNR, factor * RATE, PSNR) == pytest.approx(expected, rel=1e-9)


def test_bd_rate_with_two_point_curves_and_a_single_point():
    # two points: linear in log-rate; the copy 4x larger costs +300 %
    assert bd_rate(RATE[:2], PSNR[:2], 4 * RATE[:2], PSNR[:2]) == pytest.approx(300.0, rel=1e-9)
    # a single-point reference inside the test curve's range: the test curve evaluated at its quality
    one = bd_rate([45.0], [25.5], 2 * RATE, PSNR)
    assert one == pytest.approx(100.0, rel=1e-9)


def test_bd_rate_is_nan_without_overlap_and_uses_only_the_common_range():
    assert np.isnan(bd_rate(RATE, PSNR, RATE, PSNR + 20.0))
    # PSNR linear in log-bytes (every interpolation reproduces it): a test curve 2x larger over the common range,
    # reaching beyond it on both sides, gives exactly +100 %
    ref_rate = np.array([50.0, 100.0, 200.0])
    test_rate = 2 * np.array([10.0, 50.0, 100.0, 200.0, 5000.0])
    assert bd_rate(ref_rate, 6 * np.log2(ref_rate), test_rate, 6 * np.log2(test_rate / 2)) == pytest.approx(100.0)


def test_bd_rate_ignores_dominated_points():
    # an extra operating point that is worse than another on both axes changes nothing
    rate = np.append(RATE, 400.0)
    psnr = np.append(PSNR, 24.0)
    assert bd_rate(RATE, PSNR, 2 * rate, psnr) == pytest.approx(100.0, rel=1e-9)


def test_pareto_and_hull():
    rate = np.array([10.0, 20.0, 40.0, 80.0, 30.0, np.nan])
    q = np.array([20.0, 24.0, 25.0, 30.0, 22.0, 40.0])
    assert pareto_mask(rate, q).tolist() == [True, True, True, True, False, False]
    # (40, 25) lies below the segment from (20, 24) to (80, 30) on the log-bytes axis: not on the hull
    assert rd_hull(rate, q).tolist() == [True, True, False, True, False, False]


@pytest.mark.parametrize("model_id, options", [("ptm", {}), ("klobe", {"lobes": 2}), ("pca", {"components": 8}),
                                               ("lafortune", {"lobes": 2})])
def test_storage_bytes_precisions_and_amortisation(model_id, options):
    model = get_model(model_id, **options)
    f32 = storage_bytes(model, 64, 64, 81, 81, "float32")
    f16 = storage_bytes(model, 64, 64, 81, 81, "float16")
    u8 = storage_bytes(model, 64, 64, 81, 81, "uint8")
    # the declared total (models.base.Model.memory_bytes) is the float32 figure
    assert f32.per_texel * 64 * 64 + f32.shared == model.memory_bytes(64, 64, 81, 81)
    assert f16.per_texel == f32.per_texel / 2
    assert u8.per_texel == f32.per_texel / 4  # a quarter of float32 per parameter
    assert u8.shared > f32.shared / 4  # the quantisation tables cost extra
    # shared bytes amortise: fewer bytes per texel on a larger texture, never below the per-texel part
    amort = f32.per_texel_amortised
    assert f32.bytes_per_texel == amort[64 * 64] >= amort[256 * 256] >= amort[1024 * 1024] >= f32.per_texel


def test_bytes_grow_with_each_size_knob():
    for model_id, knob, values in [("klobe", "lobes", [1, 2, 3, 4]), ("pca", "components", [1, 4, 8, 16, 32]),
                                   ("lafortune", "lobes", [1, 2, 3])]:
        sizes = [storage_bytes(get_model(model_id, **{knob: v}), 32, 32, 81, 81).bytes_per_texel for v in values]
        assert all(a < b for a, b in zip(sizes, sizes[1:])), (model_id, sizes)


def test_storage_bytes_refuses_bad_input():
    with pytest.raises(ValueError, match="unknown storage precision 'int4'"):
        storage_bytes(get_model("ptm"), 8, 8, 81, 81, "int4")
    with pytest.raises(ValueError, match="texture size 0 x 8"):
        storage_bytes(get_model("ptm"), 0, 8, 81, 81)
