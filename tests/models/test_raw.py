"""raw: the data itself, exact at measured lights, 4-nearest interpolation elsewhere, memory = the data."""

from __future__ import annotations

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.container import BTF
from btfbench.data.directions import nearest4, sph_to_vec, ubo2003
from btfbench.fitting.evaluation import reconstruct
from btfbench.models import get_model
from btfbench.models.raw import light_sampling_of
from btfbench.fitting.driver import fit_btf


def _btf(rng, n=3):
    s = ubo2003()
    return BTF(rng.uniform(size=(81, 81, n, n, 3)).astype(np.float32), s, s, name="noise")


def test_exact_at_measured_pairs(rng):
    btf = _btf(rng)
    fit = fit_btf(get_model("raw"), btf)
    assert fit.colour is None
    rgb = reconstruct(fit, btf, views=[0, 30, 80], kind="rgb")
    np.testing.assert_array_equal(rgb, btf.data[[0, 30, 80]])


def test_interpolates_with_nearest4(rng):
    btf = _btf(rng, n=2)
    model = get_model("raw")
    fit = fit_btf(model, btf)
    light = sph_to_vec(37.0, 101.0)
    ids, w = nearest4(btf.light_sampling, light)
    expect = np.einsum("k,kc->c", w, btf.data[5, ids, 1, 0].astype(np.float64))
    params = {k: v[5] for k, v in fit.params.items()}
    got = np.asarray(model.evaluate_rgb({"rgb": params["rgb"][1, 0], "light_dirs": params["light_dirs"]}, None,
                                        light, None))
    np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-6)
    y = np.asarray(model.evaluate({"rgb": params["rgb"][1, 0], "light_dirs": params["light_dirs"]}, light, None))
    np.testing.assert_allclose(y, luminance(expect), rtol=1e-5, atol=1e-6)


def test_light_set_recognised_as_ring_sampling():
    assert light_sampling_of(ubo2003().vectors.astype(np.float32)).is_ring


def test_memory_is_the_data():
    model = get_model("raw")
    data_bytes = 81 * 81 * 256 * 256 * 3 * 4
    light_dirs = 81 * 81 * 3 * 4  # shared measured light set, one copy per view
    assert model.memory_bytes(256, 256, 81, 81) == data_bytes + light_dirs


def test_large_samples_are_file_backed_and_equal(rng, monkeypatch):
    """Above FILE_BACKED_BYTES the samples live in a memory-mapped temporary file, with the same values; where
    the file's space cannot be reserved (a full disk), in memory."""
    import errno

    from btfbench.models import raw

    btf = _btf(rng)
    in_memory = fit_btf(get_model("raw"), btf)
    assert not isinstance(in_memory.params["rgb"], np.memmap)
    monkeypatch.setattr(raw, "FILE_BACKED_BYTES", 0)
    mapped = fit_btf(get_model("raw"), btf)
    assert isinstance(mapped.params["rgb"], np.memmap)
    np.testing.assert_array_equal(mapped.params["rgb"], in_memory.params["rgb"])
    np.testing.assert_array_equal(reconstruct(mapped, btf, views=[3], kind="rgb"), btf.data[[3]])

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(raw.os, "posix_fallocate", full)
    fallback = fit_btf(get_model("raw"), btf)
    assert not isinstance(fallback.params["rgb"], np.memmap)
    np.testing.assert_array_equal(fallback.params["rgb"], in_memory.params["rgb"])
