"""Native on-disk BTF format: a folder with a memory-mapped ``.npy`` array and a JSON sidecar.

Layout of ``PATH/``::

    data.npy     [V, L, H, W, 3] float32 or float16, linear RGB (Rec.709, D65); opened with mmap_mode="r"
    meta.json    {"format": "btfbench-native", "version": 1, "name", "shape", "dtype", "view_sampling",
                  "light_sampling", "colour_space", "source", "content_hash", "meta": {...}}
    truth.npz    optional known generating parameters (analytic synthetic materials)

Writing is atomic: everything goes to a hidden sibling folder that is renamed onto ``PATH`` at the end, so
an interrupted write never leaves a half BTF behind; the free space the array needs is checked and reserved
(``posix_fallocate``) before the memmap is created, so a full disk is one clear ``OSError(ENOSPC)`` up front,
never a bus error in a memory-mapped write.  Loading never copies ``data.npy`` into RAM.

Verification: ``content_hash`` in the sidecar is the SHA-256 of the data written (:func:`btfbench.data.container.
content_hash`).  :func:`load_native` trusts it unless ``verify=True``; :func:`verify_content` recomputes it and
raises :class:`BTFFormatError` on a mismatch (data changed after it was written).  Reading for a fit, a score or
an experiment run verifies; ``btfbench verify PATH`` does it on demand.  Cost: one SHA-256 pass over the data on
one core, on top of reading the file.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import threading
from pathlib import Path

import numpy as np

from btfbench.data.container import BTF, NonFiniteScan, content_hash, content_hasher
from btfbench.data.directions import Sampling
from btfbench.data.errors import BTFFormatError
from btfbench.data.files import check_readable, clean_stale, has_sidecar, read_sidecar, replace_path, tmp_sibling
from btfbench.data.io.sequential import SequentialWriter

__all__ = ["FORMAT", "is_native", "load_native", "save_native", "NativeWriter", "verify_content", "recorded_hash",
           "check_free_space", "reserve_blocks"]

#: Head-room kept free beyond the array itself (sidecar, truth.npz, the file system's own needs).
_FREE_MARGIN_BYTES = 16 << 20


def check_free_space(folder, nbytes: int, what) -> None:
    """Raise ``OSError(ENOSPC)`` naming ``what`` when ``folder``'s file system has less than ``nbytes`` free."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if free < nbytes + _FREE_MARGIN_BYTES:
        raise OSError(errno.ENOSPC, f"no space left on device: needs {nbytes / 1e6:.1f} MB, "
                                    f"{free / 1e6:.1f} MB free", str(what))

FORMAT = "btfbench-native"
COLOUR_SPACE = "linear Rec.709 (sRGB primaries), D65"


def is_native(path) -> bool:
    return has_sidecar(Path(path) / "meta.json", FORMAT)


class NativeWriter:
    """Streamed writer for BTFs larger than RAM: ``with NativeWriter(...) as w: w.data[v] = ...``.

    ``w.data`` is a writable memmap ``[V, L, H, W, 3]`` inside a temporary folder; on a clean exit the
    content hash is computed (streamed), the sidecar written and the folder renamed onto ``path``.  On an
    exception the temporary folder is removed.
    """

    def __init__(self, path, shape, view_sampling: Sampling, light_sampling: Sampling, name: str,
                 dtype="float32", source: str = "", meta: dict | None = None, truth: dict | None = None,
                 overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path}: already exists (pass overwrite=True / --force to replace it)")
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float16):
            raise ValueError(f"native BTF dtype must be float32 or float16, got {dtype}")
        self.shape = tuple(int(s) for s in shape)
        self.dtype = dtype
        self.view_sampling, self.light_sampling = view_sampling, light_sampling
        self.name, self.source, self.meta = name, source, dict(meta or {})
        self.truth = dict(truth or {})
        self.overwrite = overwrite
        self.path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(self.path)
        nbytes = int(np.prod(self.shape, dtype=np.int64)) * dtype.itemsize
        check_free_space(self.path.parent, nbytes, self.path)
        self._tmp = tmp_sibling(self.path)
        try:
            self._tmp.mkdir(parents=True)
            self.data = np.lib.format.open_memmap(self._tmp / "data.npy", mode="w+", dtype=dtype,
                                                  shape=self.shape)
            reserve_blocks(self._tmp / "data.npy")
            self._hasher = content_hasher(self.shape, dtype, view_sampling.vectors, light_sampling.vectors)
            self._hashed_views = 0
            self._sequential = None  # SequentialWriter of the views written in order (write_view)
        except BaseException:  # a Ctrl-C before ``with`` is entered: no __exit__ would remove the folder
            self._discard()
            raise

    def write_view(self, v: int, block) -> None:
        """``data[v] = block`` (``[L, H, W, 3]``).  While views arrive in order 0, 1, ... each is hashed on the way,
        so :meth:`close` needs no second pass over the data (at 43.8 GB, a re-read from disk), and written past
        the page cache (:class:`btfbench.data.io.sequential.SequentialWriter`, ``O_DIRECT`` where available:
        the kernel's write-back rate is a tenth of the disk's on the CI machine).  A view out of order ends both
        (later views go through the memory map, :meth:`close` hashes the whole array); so does writing into
        ``data`` directly, which this cannot see: mix the two only with ``data`` writes of views not yet written
        through this method, or none."""
        values = np.ascontiguousarray(block, dtype=self.dtype)
        if values.shape != self.shape[1:]:
            raise ValueError(f"write_view: view {v} has shape {values.shape}, the store's views are {self.shape[1:]}")
        if self._hasher is not None and int(v) == self._hashed_views:
            # the hash (one core) runs beside the write (the copy to the disk); hashlib releases the GIL
            hashing = threading.Thread(target=self._hasher.update, args=(memoryview(values.reshape(-1)).cast("B"),),
                                       name="btfbench-store-hash")
            hashing.start()
            try:
                if self._sequential is None and v == 0:
                    self._sequential = SequentialWriter(self._tmp / "data.npy", self.view_offset(0))
                if self._sequential is not None:
                    self._sequential.write(values)
                else:
                    self.data[v] = values
            finally:
                hashing.join()
            self._hashed_views += 1
            return
        self._hasher = None
        self._end_sequential()
        self.data[v] = values

    def view_offset(self, v: int) -> int:
        """Byte offset of view ``v`` in ``data.npy`` (for :func:`btfbench.data.io.sequential.aligned_array`)."""
        return int(self.data.offset) + int(v) * int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize

    def _end_sequential(self) -> None:
        seq, self._sequential = self.__dict__.get("_sequential"), None
        if seq is not None:
            seq.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self._discard()
            return False
        self.close()
        return False

    def _discard(self) -> None:
        """Drop the memmap (if open) and remove the temporary folder: every way out that is not a finished write."""
        self.__dict__.pop("data", None)
        try:
            self._end_sequential()
        except OSError:
            pass  # the folder goes anyway
        shutil.rmtree(self._tmp, ignore_errors=True)

    def close(self) -> Path:
        """Hash, write the sidecar and rename the folder onto ``path``.  An exception on the way (a full disk, the
        Ctrl-C or SIGTERM of a long hash) removes the temporary folder before it propagates."""
        try:
            self._end_sequential()  # its writes synced
            self.data.flush()
            if self._hasher is not None and self._hashed_views == self.shape[0]:
                digest = "sha256:" + self._hasher.hexdigest()
            else:
                digest = content_hash(self.data, self.view_sampling.vectors, self.light_sampling.vectors)
            del self.data
            sidecar = {
                "format": FORMAT,
                "version": 1,
                "name": self.name,
                "shape": list(self.shape),
                "dtype": str(self.dtype),
                "layout": "[view, light, y, x, channel]",
                "view_sampling": self.view_sampling.to_json(),
                "light_sampling": self.light_sampling.to_json(),
                "colour_space": COLOUR_SPACE,
                "source": self.source,
                "content_hash": digest,
                "meta": self.meta,
            }
            sidecar["meta_hash"] = metadata_hash(sidecar)
            with open(self._tmp / "meta.json", "w") as fh:
                fh.write(json.dumps(sidecar, indent=1))
                fh.flush()
                os.fsync(fh.fileno())
            if self.truth:
                np.savez(self._tmp / "truth.npz", **self.truth)
            if self.path.exists() and not self.overwrite:
                raise FileExistsError(f"{self.path}: already exists")
            replace_path(self._tmp, self.path)
        except BaseException:
            self._discard()
            raise
        return self.path


def reserve_blocks(file: Path) -> None:
    """Allocate the blocks of the (sparse) memmap file now: ENOSPC here instead of SIGBUS in a later write."""
    if not hasattr(os, "posix_fallocate"):
        return
    fd = os.open(file, os.O_RDWR)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise OSError(errno.ENOSPC, "no space left on device", str(file)) from None
        # EOPNOTSUPP / EINVAL: the file system cannot reserve; the free-space check above is all we have
    finally:
        os.close(fd)


#: The sidecar entries :func:`metadata_hash` covers: everything that describes the data besides the data itself.
_HASHED_ENTRIES = ("name", "shape", "dtype", "layout", "view_sampling", "light_sampling", "colour_space", "source",
                   "content_hash", "meta")


def metadata_hash(sidecar: dict) -> str:
    """SHA-256 of the sidecar's descriptive entries (:data:`_HASHED_ENTRIES`: name, shape, samplings, the free
    ``meta`` with its seed, texels and generator settings, and the content hash), as canonical JSON: recorded as
    ``meta_hash``, so an edited sidecar fails :func:`verify_content` as changed data does.  Stores written
    before it was recorded have none and are verified on their content hash alone."""
    body = {k: sidecar.get(k) for k in _HASHED_ENTRIES}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def recorded_hash(btf: BTF) -> str | None:
    """The content hash the native sidecar of ``btf`` recorded (None for a BTF not read from a native store)."""
    return getattr(btf, "_recorded_hash", None)


def verify_content(btf: BTF, finite: bool = False) -> str:
    """Recompute ``btf``'s content hash and return it; raises :class:`BTFFormatError` when it differs from the
    hash its native sidecar recorded, or when the sidecar's descriptive entries no longer match the
    ``meta_hash`` it recorded (:func:`metadata_hash`: the sidecar was edited).  Afterwards ``btf.content_hash``
    is the verified value, so caches keyed on it never serve a result for changed data.  A BTF not read from a
    native store is hashed from its data.  ``finite``: also refuse NaN/Inf values, checked in the same pass."""
    scan = NonFiniteScan(btf.data.shape) if finite else None
    actual = content_hash(btf.data, btf.views, btf.lights, on_chunk=scan)
    btf._hash = actual
    recorded = recorded_hash(btf)
    folder = Path(btf.meta.get("path", btf.name))
    if recorded is not None and recorded != actual:
        raise BTFFormatError(folder / "data.npy", f"content hash mismatch: the sidecar records {recorded}, the data "
                                                  f"hashes to {actual} (the data changed after it was written)")
    sidecar = getattr(btf, "_sidecar", None)
    if sidecar is not None and sidecar.get("meta_hash") is not None and metadata_hash(sidecar) != sidecar["meta_hash"]:
        raise BTFFormatError(folder / "meta.json", "metadata hash mismatch: the sidecar's entries (name, shape, "
                                                   "samplings, meta) changed after the store was written")
    if scan is not None and getattr(btf.data, "content_hash", None) is not None:
        scan.scan_all(btf.data)  # a source that hashes itself (UBO2014): its values are scanned on their own
    if scan is not None and scan.problem():
        raise BTFFormatError(folder / "data.npy" if recorded is not None else folder, scan.problem())
    return actual


def save_native(btf: BTF, path, dtype="float32", overwrite: bool = False) -> Path:
    """Write ``btf`` to ``path`` in the native format (atomic)."""
    bad = ~np.isfinite(np.asarray(btf.data[:, :, :1], dtype=np.float32))
    if bad.any():
        raise BTFFormatError(path, "refusing to write non-finite values")
    with NativeWriter(path, btf.data.shape, btf.view_sampling, btf.light_sampling, btf.name, dtype=dtype,
                      source=btf.meta.get("source", ""), meta=btf.meta, truth=btf.truth,
                      overwrite=overwrite) as w:
        for v in range(btf.n_views):
            w.write_view(v, btf.data[v])  # in order: hashed on the way
    return Path(path)


def load_native(path, mmap: bool = True, verify: bool = False) -> BTF:
    """Open a native BTF; ``data`` is a read-only memmap unless ``mmap=False``; ``verify=True`` checks the data
    against the recorded content hash (:func:`verify_content`)."""
    p = Path(path)
    meta_path = p / "meta.json"
    sidecar = read_sidecar(meta_path, FORMAT, "not a btfbench native BTF")
    data_path = p / "data.npy"
    check_readable(data_path, "a store's data.npy")
    if data_path.is_file() and data_path.stat().st_size == 0:
        raise BTFFormatError(data_path, "empty file (0 bytes): the store's data array is missing")
    try:
        data = np.load(data_path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except FileNotFoundError:
        raise BTFFormatError(data_path, "missing data array") from None
    except IsADirectoryError:
        raise BTFFormatError(data_path, "is a folder, not a .npy array") from None
    except ValueError as exc:
        if "pickle" in str(exc) or "Python objects" in str(exc):
            raise BTFFormatError(data_path, "holds pickled Python objects, not a float array (btfbench never "
                                            "unpickles data: it could run code)") from None
        raise BTFFormatError(data_path, f"unreadable array: {exc}") from None
    except EOFError:
        raise BTFFormatError(data_path, "truncated .npy file (it ends inside its header)") from None
    if data.dtype not in (np.float32, np.float16):
        raise BTFFormatError(data_path, f"dtype {data.dtype} is not float32 or float16")
    if list(data.shape) != list(sidecar["shape"]):
        raise BTFFormatError(data_path, f"shape {list(data.shape)} disagrees with sidecar {sidecar['shape']}")
    truth = {}
    if (p / "truth.npz").is_file():
        with np.load(p / "truth.npz") as z:
            truth = {k: z[k] for k in z.files}
    meta = dict(sidecar.get("meta", {}))
    meta.setdefault("source", sidecar.get("source", ""))
    meta["path"] = str(p)
    btf = BTF(
        data=data,
        view_sampling=Sampling.from_json(sidecar["view_sampling"]),
        light_sampling=Sampling.from_json(sidecar["light_sampling"]),
        name=sidecar.get("name", p.stem),
        meta=meta,
        truth=truth,
    )
    btf._hash = sidecar.get("content_hash")
    btf._recorded_hash = btf._hash
    btf._sidecar = sidecar
    if verify:
        verify_content(btf)
    return btf
