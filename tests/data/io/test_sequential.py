"""SequentialWriter (O_DIRECT blocks, ordinary head and tail) and NativeWriter.write_view (hash on the way)."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.container import content_hash
from btfbench.data.directions import Sampling, ubo2003
from btfbench.data.io import load_native
from btfbench.data.io import sequential
from btfbench.data.io.native import NativeWriter, verify_content
from btfbench.data.io.sequential import BLOCK, SequentialWriter


@pytest.mark.parametrize("direct", [True, False])
def test_sequential_writer_writes_the_bytes_at_any_offset(tmp_path, rng, monkeypatch, direct):
    monkeypatch.setattr(sequential, "CHUNK", 2 * BLOCK)  # several direct writes per call
    size = 9 * BLOCK + 123
    path = tmp_path / "f.bin"
    path.write_bytes(b"\xee" * size)
    offset = 77
    parts = [rng.integers(0, 256, n, dtype=np.uint8) for n in (5, 3 * BLOCK + 1, 2 * BLOCK - 7, 0, 3000, 11)]
    w = SequentialWriter(path, offset, direct=direct)
    for p in parts:
        w.write(p)
    w.close()
    w.close()
    want = b"\xee" * offset + b"".join(p.tobytes() for p in parts)
    got = path.read_bytes()
    assert got[:len(want)] == want and got[len(want):] == b"\xee" * (size - len(want))
    assert not direct or hasattr(sequential.os, "O_DIRECT")


def _sampling(n, name):
    s = ubo2003()
    return Sampling(name, s.theta[:n], s.phi[:n])


@pytest.mark.parametrize("dtype", ["float32", "float16"])
@pytest.mark.parametrize("order", ["in order", "out of order", "data then write_view"])
def test_write_view_store_equals_memmap_writes(tmp_path, rng, dtype, order):
    data = rng.uniform(0, 2, (5, 6, 7, 9, 3)).astype(np.float32)  # views of 4536 bytes: unaligned offsets
    views, lights = _sampling(5, "v"), _sampling(6, "l")
    with NativeWriter(tmp_path / "a", data.shape, views, lights, "a", dtype=dtype) as w:
        seq = {"in order": range(5), "out of order": [0, 1, 3, 2, 4], "data then write_view": range(5)}[order]
        for v in seq:
            if order == "data then write_view" and v < 2:
                w.data[v] = data[v]
            else:
                w.write_view(v, data[v])
    btf = load_native(tmp_path / "a")
    np.testing.assert_array_equal(np.asarray(btf.data), data.astype(dtype))
    assert btf.content_hash == content_hash(data.astype(dtype), views.vectors, lights.vectors)
    verify_content(btf)  # the recorded hash is the data's


def test_write_view_refuses_a_wrong_shape(tmp_path):
    views, lights = _sampling(2, "v"), _sampling(3, "l")
    with pytest.raises(ValueError, match="shape"):
        with NativeWriter(tmp_path / "b", (2, 3, 4, 4, 3), views, lights, "b") as w:
            w.write_view(0, np.zeros((3, 4, 5, 3), np.float32))
    assert not (tmp_path / "b").exists()


def test_aligned_array_writes_without_the_bounce_buffer(tmp_path, rng):
    """An array placed by aligned_array for its file offset goes to the disk as it is; another through the bounce
    buffer; both write the same bytes."""
    import mmap

    offset, shape = 128 + 3 * BLOCK, (3, BLOCK // 4 + 5)
    raw = mmap.mmap(-1, 3 * BLOCK + 60 + 2 * BLOCK)
    arr = sequential.aligned_array(raw, shape, np.float32, offset)
    arr[...] = rng.uniform(size=shape)
    for placed in (True, False):
        src = arr if placed else np.concatenate([np.zeros(1, np.float32), arr.reshape(-1)])[1:]
        path = tmp_path / f"g{placed}.bin"
        path.write_bytes(bytes(offset + arr.nbytes))
        w = SequentialWriter(path, offset)
        if not w.direct:
            pytest.skip("this file system takes no O_DIRECT writes")
        bounce = np.frombuffer(w._buf, np.uint8)
        bounce[:] = 0xAB
        w.write(src)
        assert bool((bounce == 0xAB).all()) is placed
        del bounce
        w.close()
        assert path.read_bytes()[offset:] == arr.tobytes()
    with pytest.raises(ValueError, match="do not fit"):
        sequential.aligned_array(raw, (10 * BLOCK,), np.float32, offset)


def test_an_interrupted_direct_write_still_closes_and_the_store_is_discarded(tmp_path, rng, monkeypatch):
    """Ctrl-C inside a direct write leaves a view of the bounce buffer in the traceback's frame: closing the
    writer (and so discarding the store's temporary) must not fail on it."""
    real_pwrite = sequential.os.pwrite
    calls = []

    def interrupted(fd, data, pos):
        calls.append(pos)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_pwrite(fd, data, pos)

    monkeypatch.setattr(sequential.os, "pwrite", interrupted)
    views, lights = _sampling(3, "v3"), _sampling(4, "l4")
    out = tmp_path / "s.btfn"
    with pytest.raises(KeyboardInterrupt):
        with NativeWriter(out, (3, 4, 64, 64, 3), views, lights, "x") as w:
            for v in range(3):
                w.write_view(v, rng.uniform(0, 1, (4, 64, 64, 3)))
    assert len(calls) == 2 and not out.exists() and list(tmp_path.iterdir()) == []
