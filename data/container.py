"""The BTF container: a ``[view, light, y, x, channel]`` array of linear RGB plus its directions.

A BTF(x, l, v) is a 2D RGB texture varying with light and view direction (Dana et al. 1999).  Following
Meseth, Mueller, Klein (2003) section 3.1:

* surface reflectance field (view fixed):  ``RF_v(x, l) = data[v, l, y, x, :]``  -> :meth:`BTF.reflectance_field`
* surface light field (light fixed):       ``LF_l(x, v) = data[v, l, y, x, :]``  -> :meth:`BTF.light_field`
* per-texel 4D BRDF (apparent BRDF):       ``data[:, :, y, x, :]``                 -> :meth:`BTF.texel_brdf`

Values are linear RGB (Rec.709/sRGB primaries, D65), float32 in memory.  ``data`` may be a read-only
``numpy.memmap`` (native format, possibly float16 on disk); slice helpers return just the requested slice as
float32 (a copy only where the stored dtype is not float32), so a 5 GB BTF is never read whole.  Memory: before each slice of a memmap the pages of the
slices read before are handed back to the page cache (:func:`release_pages`), so streaming a BTF far larger than
the memory it may use keeps the process's resident set at the slices in use, not the file.
"""

from __future__ import annotations

import hashlib
import mmap
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.directions import Sampling

__all__ = ["BTF", "content_hash", "content_hasher", "NonFiniteScan", "release_pages"]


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
        for v in range(self.shape[0]):
            self(v, np.asarray(data[v:v + 1]))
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

    def _slice(self, values) -> np.ndarray:
        """``values`` (a slice of ``data``) as float32 (no copy of a float32 slice).  From a memmap, the pages of
        the slices read before are released first: their readers fault them back from the page cache if they
        still use them, so the resident set holds the slices in use, not every slice ever read."""
        release_pages(self.data)
        return np.asarray(values, dtype=np.float32)

    # --- the paper's slices ----------------------------------------------------------------------------
    def reflectance_field(self, view: int) -> np.ndarray:
        """``RF_v(x, l)``: ``[L, H, W, 3]`` float32 for measured view index ``view``."""
        return self._slice(self.data[view])

    def light_field(self, light: int) -> np.ndarray:
        """``LF_l(x, v)``: ``[V, H, W, 3]`` float32 for measured light index ``light``."""
        return self._slice(self.data[:, light])

    def texel_brdf(self, y: int, x: int) -> np.ndarray:
        """The texel's apparent 4D BRDF: ``[V, L, 3]`` float32."""
        return self._slice(self.data[:, :, y, x])

    def texels(self, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of all texels: ``[V, L, y1 - y0, W, 3]`` float32 (the chunk unit for streaming fits)."""
        return self._slice(self.data[:, :, y0:y1])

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
        if isinstance(ys, slice) and isinstance(xs, slice) and vi.ndim == 1 and li.ndim == 1:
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
