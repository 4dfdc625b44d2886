"""The BTF container: a ``[view, light, y, x, channel]`` array of linear RGB plus its directions.

A BTF(x, l, v) is a 2D RGB texture varying with light and view direction (Dana et al. 1999).  Following
Meseth, Mueller, Klein (2003) section 3.1:

* surface reflectance field (view fixed):  ``RF_v(x, l) = data[v, l, y, x, :]``  -> :meth:`BTF.reflectance_field`
* surface light field (light fixed):       ``LF_l(x, v) = data[v, l, y, x, :]``  -> :meth:`BTF.light_field`
* per-texel 4D BRDF (apparent BRDF):       ``data[:, :, y, x, :]``                 -> :meth:`BTF.texel_brdf`

Values are linear RGB (Rec.709/sRGB primaries, D65), float32 in memory.  ``data`` may be a read-only
``numpy.memmap`` (native format, possibly float16 on disk); slice helpers return just the requested slice as
float32, so a 5 GB BTF is never read whole.  Memory: a slice of a file-backed memmap is read with ``preadv``
(:func:`read_region`), so the file's pages stay in the kernel's page cache and out of the process's resident set;
for any other memmap the pages of the slices read before are handed back first (:func:`release_pages`).  Streaming
a BTF far larger than the memory it may use keeps the resident set at the slices in use, not the file.
"""

from __future__ import annotations

import hashlib
import mmap
import operator
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.directions import Sampling

__all__ = ["BTF", "content_hash", "content_hasher", "NonFiniteScan", "read_region", "release_pages"]


def release_pages(array) -> None:
    """Drop the pages of the memory-mapped ``array`` (a ``numpy.memmap`` or a view of one) from this process's
    resident set; no-op for an in-memory array or where ``madvise`` is unavailable.

    The file's pages stay in the kernel's page cache (a later read of them is a minor fault, no disk read) and,
    for a writable shared map, written values stay in it too: ``MADV_DONTNEED`` only unmaps them from the
    process.  Without it every page a streamed fit has read counts in its resident set until the process ends:
    a full pass over a 256^2 x 81 x 81 float32 BTF would show 5 GB of RSS for a 320 MB working set."""
    mm = getattr(array, "_mmap", None)
    advise = getattr(mm, "madvise", None)
    if advise is None or not hasattr(mmap, "MADV_DONTNEED") or getattr(array, "mode", None) == "c":
        return  # (a copy-on-write map would lose its written pages)
    try:
        advise(mmap.MADV_DONTNEED)
    except (OSError, ValueError):  # a closed map or a kernel without the advice: the pages just stay
        pass


def _file_region(array):
    """``(path, offset of element 0 in the file)`` when ``array`` is a whole C-contiguous ``numpy.memmap`` of a
    file whose writes reach the file (modes ``r``, ``r+``, ``w+``), else None (an in-memory array, a view of a
    memmap, a copy-on-write map, a lazily decoded source)."""
    if (not isinstance(array, np.memmap) or not isinstance(array.base, mmap.mmap) or not array.flags.c_contiguous
            or getattr(array, "mode", None) == "c" or not getattr(array, "filename", None)):
        return None
    return array.filename, int(array.offset)


def read_region(array, views=None, lights=None, y: slice = slice(None), x: slice = slice(None)) -> np.ndarray:
    """``array[views][:, lights][:, :, y, x]`` of a ``[V, L, H, W, C]`` array as a new array of its dtype.

    ``views`` / ``lights``: index arrays or None (all); ``y``, ``x``: slices with step 1.  From a file-backed
    memmap (:func:`_file_region`) the region is read with ``preadv`` straight into the result -- one read per
    (view, light) image when ``x`` spans whole rows, else one per row -- instead of through the mapping: a
    region that cuts across every image (a chunk of texel rows, one texel's 4D BRDF) is thousands of small
    pieces spread over the whole file, and the kernel maps whole page-cache folios around each piece it faults
    in, so reading 80 MB of texel rows through the mapping of a 5 GB store put 660 MB of it (and, read fresh
    from disk, 2.5 GB) in the process's resident set.  Read with ``preadv``, the file's pages stay in the page
    cache only and the resident set holds the result.  Anything else is indexed as usual."""
    views = None if views is None else np.asarray(views, dtype=np.int64).reshape(-1)
    lights = None if lights is None else np.asarray(lights, dtype=np.int64).reshape(-1)
    region = _file_region(array)
    if region is None or array.ndim != 5 or (y.step not in (None, 1)) or (x.step not in (None, 1)):
        out = array if views is None else array[views]
        out = out if lights is None else out[:, lights]
        return np.array(out[:, :, y, x])
    n_v, n_l, h, w, c = array.shape
    y0, y1, _ = y.indices(h)
    x0, x1, _ = x.indices(w)
    y1, x1 = max(y0, y1), max(x0, x1)
    vs = np.arange(n_v) if views is None else _in_range(views, n_v, "view")
    ls = np.arange(n_l) if lights is None else _in_range(lights, n_l, "light")
    out = np.empty((len(vs), len(ls), y1 - y0, x1 - x0, c), dtype=array.dtype)
    if out.size == 0:
        return out
    item = array.dtype.itemsize
    row, image = w * c * item, h * w * c * item
    whole_rows = x0 == 0 and x1 == w
    piece = ((y1 - y0) * row) if whole_rows else (x1 - x0) * c * item
    flat = out.reshape(-1).view(np.uint8)
    path, base = region
    fd = os.open(path, os.O_RDONLY)
    try:
        k = 0
        for v in vs:
            for li in ls:
                start = base + (int(v) * n_l + int(li)) * image + y0 * row + x0 * c * item
                for r in range(1 if whole_rows else y1 - y0):
                    _pread_into(fd, flat[k:k + piece], start + r * row, path)
                    k += piece
    finally:
        os.close(fd)
    return out


def _in_range(idx: np.ndarray, n: int, what: str) -> np.ndarray:
    """Indices into ``n`` entries with numpy's meaning of negative ones; IndexError for one out of range."""
    bad = (idx < -n) | (idx >= n)
    if bad.any():
        raise IndexError(f"{what} {int(idx[bad][0])} is out of bounds for {n} {what}s")
    return idx % n


def _pread_into(fd: int, buffer: np.ndarray, offset: int, path) -> None:
    done = 0
    view = memoryview(buffer)
    while done < len(view):
        n = os.preadv(fd, [view[done:]], offset + done)
        if n <= 0:
            raise OSError(f"{path}: ends before byte {offset + len(view)} (truncated?)")
        done += n


class NonFiniteScan:
    """Counts the NaN/Inf values of a ``[V, ...]`` array fed to it in chunks of whole views, ``scan(start, rows)``
    (``rows``: views ``start, start + 1, ...``), and remembers the first one's ``(view, light, y, x, channel)``;
    :meth:`scan_all` feeds a whole array view by view.  :func:`content_hash` takes one as ``on_chunk``, so a
    verified read checks the values in the same pass as the hash."""

    def __init__(self, shape):
        self.shape = tuple(int(s) for s in shape)
        self.count = 0
        self.first: tuple[int, ...] | None = None

    def __call__(self, start: int, rows) -> None:
        rows = np.asarray(rows)
        if rows.dtype.kind != "f":
            return
        bad = ~np.isfinite(rows)
        n = int(np.count_nonzero(bad))
        if n and self.first is None:
            flat = int(np.flatnonzero(bad.reshape(-1))[0]) + start * int(np.prod(self.shape[1:], dtype=np.int64))
            self.first = tuple(int(i) for i in np.unravel_index(flat, self.shape))
        self.count += n

    def scan_all(self, data) -> "NonFiniteScan":
        """Scan all of ``data`` view by view; from a memmap, the pages of the views scanned before are released
        first (:func:`release_pages`), so the scan holds one view's pages, not the file's."""
        for v in range(self.shape[0]):
            release_pages(data)
            self(v, np.asarray(data[v:v + 1]))
        release_pages(data)
        return self

    def problem(self) -> str | None:
        """The one-line problem for a refusal (None when every value is finite)."""
        if not self.count:
            return None
        total = int(np.prod(self.shape, dtype=np.int64))
        where = ", ".join(f"{k} {i}" for k, i in zip(("view", "light", "y", "x", "channel"), self.first))
        return (f"{self.count} of {total} values are NaN or infinite (the first at {where}); btfbench refuses "
                f"non-finite reflectance data (repair or crop the data)")


def content_hasher(shape, dtype, views: np.ndarray, lights: np.ndarray):
    """The SHA-256 object :func:`content_hash` starts from (shape, dtype and both direction sets); feeding it the
    values of the views in order, as stored, gives the same digest (a writer can hash while it writes)."""
    h = hashlib.sha256()
    h.update(repr((tuple(int(n) for n in shape), str(np.dtype(dtype)))).encode())
    h.update(np.ascontiguousarray(views, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(lights, dtype=np.float64).tobytes())
    return h


def content_hash(data: np.ndarray, views: np.ndarray, lights: np.ndarray, chunk_bytes: int = 64 << 20,
                 on_chunk=None) -> str:
    """SHA-256 over the data values (as stored), shape, dtype and both direction sets, streamed in chunks.

    A lazily decoded source (``data`` with a ``content_hash()`` method, e.g. a UBO2014 file) hashes itself
    without decoding every value.  ``on_chunk(start, rows)``, when given, sees every chunk of whole views
    (a :class:`NonFiniteScan`); it is not called for a source that hashes itself.
    """
    own = getattr(data, "content_hash", None)
    if callable(own):
        return own()
    h = content_hasher(data.shape, data.dtype, views, lights)
    flat = data.reshape(data.shape[0], -1) if data.ndim > 1 else data.reshape(1, -1)
    rows = max(1, chunk_bytes // max(1, flat[0].nbytes))
    for start in range(0, flat.shape[0], rows):
        chunk = np.ascontiguousarray(flat[start:start + rows])
        h.update(memoryview(chunk).cast("B"))  # no extra copy
        if on_chunk is not None:
            on_chunk(start, chunk)
        release_pages(data)  # a streamed hash of a memmap holds one chunk's pages, not the file's
    return "sha256:" + h.hexdigest()


@dataclass
class BTF:
    """A measured or synthetic BTF.

    Attributes:
        data: ``[V, L, H, W, 3]`` linear RGB (float32, or a float16/float32 read-only memmap).
        view_sampling: the ``V`` view directions (tangent frame, z = normal, pointing away from the surface).
        light_sampling: the ``L`` light directions (same frame).
        name: short material name.
        meta: free metadata (source, colour space, generator settings, ...); JSON-serialisable.
        truth: known generating parameters for analytic materials (name -> array), else empty.
    """

    data: np.ndarray
    view_sampling: Sampling
    light_sampling: Sampling
    name: str = "btf"
    meta: dict[str, Any] = field(default_factory=dict)
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    _hash: str | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.data.ndim != 5 or self.data.shape[-1] != 3:
            raise ValueError(f"BTF data must be [view, light, y, x, 3], got shape {self.data.shape}")
        if self.data.shape[0] != len(self.view_sampling):
            raise ValueError(f"data has {self.data.shape[0]} views, sampling has {len(self.view_sampling)}")
        if self.data.shape[1] != len(self.light_sampling):
            raise ValueError(f"data has {self.data.shape[1]} lights, sampling has {len(self.light_sampling)}")

    # --- shape -----------------------------------------------------------------------------------------
    @property
    def n_views(self) -> int:
        return int(self.data.shape[0])

    @property
    def n_lights(self) -> int:
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        return int(self.data.shape[2])

    @property
    def width(self) -> int:
        return int(self.data.shape[3])

    @property
    def channels(self) -> int:
        return int(self.data.shape[4])

    @property
    def views(self) -> np.ndarray:
        """``[V, 3]`` unit view vectors."""
        return self.view_sampling.vectors

    @property
    def lights(self) -> np.ndarray:
        """``[L, 3]`` unit light vectors."""
        return self.light_sampling.vectors

    def _read(self, views: slice = slice(None), lights: slice = slice(None), y: slice = slice(None),
              x: slice = slice(None)) -> np.ndarray:
        """``data[views, lights, y, x]`` (four slices) as float32 ``[V', L', H', W', 3]``.  A file-backed
        memmap is read with ``preadv`` (:func:`read_region`: its pages never enter the resident set); any other
        memmap first hands back the pages of the slices read before (:func:`release_pages`); an in-memory
        float32 array is sliced without a copy."""
        if _file_region(self.data) is not None:
            vi, li = np.arange(self.n_views)[views], np.arange(self.n_lights)[lights]
            return read_region(self.data, vi, li, y, x).astype(np.float32, copy=False)
        release_pages(self.data)
        return np.asarray(self.data[views, lights, y, x], dtype=np.float32)

    @staticmethod
    def _index(i, n: int, what: str) -> slice:
        """The one-entry slice of index ``i`` into ``n`` entries (negative as numpy reads it); IndexError out of
        range."""
        i = operator.index(i)
        if not -n <= i < n:
            raise IndexError(f"{what} {i} is out of bounds for {n} {what}s")
        return slice(i % n, i % n + 1)

    # --- the paper's slices ----------------------------------------------------------------------------
    def reflectance_field(self, view: int) -> np.ndarray:
        """``RF_v(x, l)``: ``[L, H, W, 3]`` float32 for measured view index ``view``."""
        return self._read(views=self._index(view, self.n_views, "view"))[0]

    def light_field(self, light: int) -> np.ndarray:
        """``LF_l(x, v)``: ``[V, H, W, 3]`` float32 for measured light index ``light``."""
        return self._read(lights=self._index(light, self.n_lights, "light"))[:, 0]

    def texel_brdf(self, y: int, x: int) -> np.ndarray:
        """The texel's apparent 4D BRDF: ``[V, L, 3]`` float32."""
        return self._read(y=self._index(y, self.height, "row"), x=self._index(x, self.width, "column"))[:, :, 0, 0]

    def texels(self, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of all texels: ``[V, L, y1 - y0, W, 3]`` float32 (the chunk unit for streaming fits)."""
        return self._read(y=slice(y0, y1))

    def luminance(self) -> np.ndarray:
        """``[V, L, H, W]`` luminance Y (reads everything: use on small BTFs or per slice)."""
        return luminance(np.asarray(self.data, dtype=np.float32))

    # --- identity --------------------------------------------------------------------------------------
    @property
    def content_hash(self) -> str:
        """SHA-256 of the values and directions (cached; the native format stores it in the sidecar)."""
        if self._hash is None:
            self._hash = content_hash(self.data, self.views, self.lights)
        return self._hash

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "views": self.n_views,
            "lights": self.n_lights,
            "height": self.height,
            "width": self.width,
            "channels": self.channels,
            "view_sampling": self.view_sampling.name,
            "light_sampling": self.light_sampling.name,
            "dtype": str(self.data.dtype),
            "bytes_in_memory_float32": int(np.prod(self.data.shape)) * 4,
        }

    def subset(self, views=None, lights=None, y=None, x=None) -> "BTF":
        """A smaller in-memory BTF (float32 copy) from index arrays/slices; truth arrays are not carried."""
        vi = np.arange(self.n_views) if views is None else np.asarray(views)
        li = np.arange(self.n_lights) if lights is None else np.asarray(lights)
        ys = slice(None) if y is None else y
        xs = slice(None) if x is None else x
        plain = isinstance(ys, slice) and isinstance(xs, slice) and vi.ndim == 1 and li.ndim == 1
        if plain and _file_region(self.data) is not None and ys.step in (None, 1) and xs.step in (None, 1):
            data = read_region(self.data, vi, li, ys, xs).astype(np.float32, copy=False)  # no pages kept
        elif plain:
            # one outer index, so a memmap or a lazily decoded source (UBO2014) reads only the selection
            data = np.asarray(self.data[vi[:, None], li[None, :], ys, xs], dtype=np.float32)
        else:
            data = np.asarray(self.data[vi][:, li][:, :, ys, xs], dtype=np.float32)

        def sub(s: Sampling, idx, full):
            if len(idx) == full and np.array_equal(idx, np.arange(full)):
                return s
            return Sampling(name=f"{s.name}[subset]", theta=s.theta[idx], phi=s.phi[idx])

        return BTF(
            data=data,
            view_sampling=sub(self.view_sampling, vi, self.n_views),
            light_sampling=sub(self.light_sampling, li, self.n_lights),
            name=self.name,
            meta=dict(self.meta, subset=True),
        )
