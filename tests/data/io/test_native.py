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


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_slices_of_a_memmapped_store_equal_the_arrays(tmp_path, rng, dtype):
    """Every slice helper and ``subset`` of a memory-mapped store (read with ``preadv``) equals the same slice of
    the array in memory: float32 whatever is stored, negative indices as numpy reads them, out of range refused."""
    s = ubo2003()
    data = rng.uniform(0, 1, (81, 81, 12, 10, 3)).astype(dtype).astype(np.float32)
    out = save_native(BTF(data=data, view_sampling=s, light_sampling=s, name="d"), tmp_path / "d.btfn", dtype=dtype)
    back = load_native(out)
    assert isinstance(back.data, np.memmap) and back.data.dtype == np.dtype(dtype)
    mem = BTF(data=data, view_sampling=s, light_sampling=s, name="m")
    for name, args in [("texels", (3, 7)), ("texels", (0, 12)), ("texels", (10, 20)), ("texel_brdf", (5, 9)),
                       ("texel_brdf", (-1, -2)), ("reflectance_field", (-1,)), ("light_field", (3,))]:
        got, want = getattr(back, name)(*args), getattr(mem, name)(*args)
        assert got.dtype == np.float32 and got.shape == want.shape, (name, args)
        np.testing.assert_array_equal(got, want, err_msg=f"{name}{args}")
    for kw in [dict(views=[2, 0], lights=[5, 1], y=slice(3, 9), x=slice(2, 5)), dict(y=slice(-4, None)),
               dict(views=[-1], x=slice(0, 1))]:
        np.testing.assert_array_equal(back.subset(**kw).data, mem.subset(**kw).data, err_msg=str(kw))
    with pytest.raises(IndexError, match="row 12"):
        back.texel_brdf(12, 0)
    with pytest.raises(IndexError, match="view 81"):
        back.reflectance_field(81)
    with pytest.raises(IndexError, match="light -82"):
        back.subset(lights=[0, -82])


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="needs Linux's /proc RSS")
def test_rows_and_texels_read_across_every_image_keep_no_file_pages(tmp_path, rng):
    """A chunk of texel rows or one texel's 4D BRDF cuts across all V x L images of the file; read through the
    mapping, the kernel would map whole page-cache folios around every piece (most of the file for one chunk)."""
    s = ubo2003()
    data = rng.uniform(0, 1, (81, 81, 32, 32, 3)).astype(np.float32)  # 75.7 MiB, 12 KiB per image
    out = save_native(BTF(data=data, view_sampling=s, light_sampling=s, name="big"), tmp_path / "big.btfn")
    back = load_native(out)
    for read in (lambda: back.texels(8, 10), lambda: back.texel_brdf(20, 3)):  # 1/16 of the file, 1/1024
        before = _rss_kib()
        got = read()
        total = float(got.sum())  # the values used, as a fit uses them
        grown = (_rss_kib() - before) * 1024 - got.nbytes
        assert grown < data.nbytes / 16, f"RSS grew by {grown / 2**20:.1f} MiB beyond the {got.nbytes} bytes read"
        assert np.isfinite(total)
    np.testing.assert_array_equal(back.texels(8, 10), data[:, :, 8:10])
    np.testing.assert_array_equal(back.texel_brdf(20, 3), data[:, :, 20, 3])

@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="needs Linux's /proc RSS")
def test_the_non_finite_scan_of_a_memmap_does_not_stay_resident(tmp_path, rng):
    """The scan every command makes before its work (``--no-verify`` included) holds one view's pages."""
    from btfbench.data.container import NonFiniteScan

    s = ubo2003()
    data = rng.uniform(0, 1, (81, 81, 32, 32, 3)).astype(np.float32)  # 75.7 MiB
    data[40, 3, 5, 6, 1] = np.nan
    out = save_native(BTF(data=data, view_sampling=s, light_sampling=s, name="big"), tmp_path / "big.btfn")
    back = load_native(out)
    before = _rss_kib()
    scan = NonFiniteScan(back.data.shape).scan_all(back.data)
    grown = (_rss_kib() - before) * 1024
    assert grown < data.nbytes / 4, f"RSS grew by {grown / 2**20:.1f} MiB over a {data.nbytes / 2**20:.1f} MiB file"
    assert scan.count == 1 and scan.first == (40, 3, 5, 6, 1)
