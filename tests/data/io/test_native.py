import json

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import detect_layout, load_native, open_btf, save_native


def small_btf(rng, views=None, lights=None):
    s = ubo2003()
    data = rng.uniform(0, 1, (81, 81, 4, 5, 3)).astype(np.float32)
    return BTF(data=data, view_sampling=s, light_sampling=s, name="noise", meta={"source": "test"},
               truth={"k": np.arange(3)})


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_round_trip_memmap(tmp_path, rng, dtype):
    btf = small_btf(rng)
    out = save_native(btf, tmp_path / "a.btfn", dtype=dtype)
    assert detect_layout(out) == "native"
    back = load_native(out)
    assert isinstance(back.data, np.memmap)
    assert back.data.dtype == np.dtype(dtype)
    tol = 0 if dtype == "float32" else 1e-3
    np.testing.assert_allclose(back.reflectance_field(3), btf.data[3], atol=tol)
    np.testing.assert_allclose(back.light_field(7), btf.data[:, 7], atol=tol)
    np.testing.assert_allclose(back.texel_brdf(1, 2), btf.data[:, :, 1, 2], atol=tol)
    assert back.truth["k"].tolist() == [0, 1, 2]
    assert open_btf(out).content_hash == back.content_hash
    if dtype == "float32":
        assert back.content_hash == btf.content_hash
    meta = json.loads((out / "meta.json").read_text())
    assert meta["view_sampling"] == {"name": "ubo2003"}


def test_refuses_overwrite_and_leaves_no_partial(tmp_path, rng):
    btf = small_btf(rng)
    out = save_native(btf, tmp_path / "a.btfn")
    with pytest.raises(FileExistsError):
        save_native(btf, out)
    bad = BTF(data=np.full((81, 81, 1, 1, 3), np.nan, np.float32), view_sampling=ubo2003(),
              light_sampling=ubo2003())
    with pytest.raises(BTFFormatError, match="non-finite"):
        save_native(bad, tmp_path / "b.btfn")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.btfn"]


def test_bad_sidecar_names_file(tmp_path):
    d = tmp_path / "x"
    d.mkdir()
    (d / "meta.json").write_text("{not json")
    with pytest.raises(BTFFormatError, match="meta.json"):
        load_native(d)


def _rss_kib() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="needs Linux's /proc RSS")
def test_streamed_slices_of_a_memmap_do_not_stay_resident(tmp_path, rng):
    """A pass over a memory-mapped store through the slice helpers keeps one slice resident, not the file, and
    reads the same values as the array."""
    s = ubo2003()
    data = rng.uniform(0, 1, (81, 81, 32, 32, 3)).astype(np.float32)  # 75.7 MiB
    out = save_native(BTF(data=data, view_sampling=s, light_sampling=s, name="big"), tmp_path / "big.btfn")
    back = load_native(out)
    before = _rss_kib()
    for y in range(0, 32, 4):
        np.testing.assert_array_equal(back.texels(y, y + 4), data[:, :, y:y + 4])
    for v in range(0, 81, 10):
        np.testing.assert_array_equal(back.reflectance_field(v), data[v])
    grown = (_rss_kib() - before) * 1024
    assert grown < data.nbytes / 4, f"RSS grew by {grown / 2**20:.1f} MiB over a {data.nbytes / 2**20:.1f} MiB file"
    assert back.content_hash == load_native(out, verify=True).content_hash
