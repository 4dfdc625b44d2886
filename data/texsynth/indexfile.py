"""The index texture file (``btfbench synthesize -o INDEX.npz``) and the dependent lookup on the CPU.

See :mod:`btfbench.data.texsynth` for the format.  Writes are atomic (temporary sibling, then ``os.replace``).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from btfbench.data.errors import BTFFormatError
from btfbench.data.files import atomic_file, check_readable

__all__ = ["INDEX_FORMAT", "TextureIndex", "save_index", "load_index", "lookup"]

INDEX_FORMAT = "btfbench-index"


@dataclass
class TextureIndex:
    """An index texture: ``index [H', W', 2]`` integer ``(y, x)`` into an ``S x S`` sample.

    The sample is the crop ``btf.data[:, :, y0:y0+S, x0:x0+S]`` with ``sample_origin = (y0, x0)`` and
    ``sample_size = S`` of the source BTF; output texel ``(i, j)`` shows source texel
    ``(y0 + index[i, j, 0], x0 + index[i, j, 1])``.
    """

    index: np.ndarray
    sample_origin: tuple[int, int]
    sample_size: int
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.index.shape[0])

    @property
    def width(self) -> int:
        return int(self.index.shape[1])

    def source_coordinates(self) -> np.ndarray:
        """``[H', W', 2]`` int64 ``(y, x)`` in the source BTF (index + sample origin)."""
        return self.index.astype(np.int64) + np.asarray(self.sample_origin, dtype=np.int64)


def _check(path, index, origin, size) -> None:
    if index.ndim != 3 or index.shape[2] != 2 or index.shape[0] < 1 or index.shape[1] < 1:
        raise BTFFormatError(path, f"'index' must be [H, W, 2] (y, x), got shape {tuple(index.shape)}")
    if not np.issubdtype(index.dtype, np.integer):
        raise BTFFormatError(path, f"'index' must be integer, got {index.dtype}")
    if origin.shape != (2,) or not np.issubdtype(origin.dtype, np.integer) or np.any(origin < 0):
        raise BTFFormatError(path, f"'sample_origin' must be two non-negative integers, got {origin.tolist()}")
    if size.shape != () or not np.issubdtype(size.dtype, np.integer) or int(size) < 1:
        raise BTFFormatError(path, f"'sample_size' must be a positive integer, got {size.tolist()}")
    lo, hi = int(index.min()), int(index.max())
    if lo < 0 or hi >= int(size):
        raise BTFFormatError(path, f"index coordinates span [{lo}, {hi}], outside the sample [0, {int(size) - 1}]")


def save_index(tindex: TextureIndex, path, overwrite: bool = False) -> Path:
    """Write ``tindex`` to ``path`` (an ``.npz``; the name is used as given), atomically.

    Raises ``FileExistsError`` if ``path`` exists and ``overwrite`` is false.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (use --force to replace it)")
    index = np.asarray(tindex.index)
    origin = np.asarray(tindex.sample_origin, dtype=np.int64)
    size = np.asarray(int(tindex.sample_size), dtype=np.int64)
    _check(path, index, origin, size)
    meta = dict(tindex.meta, format=INDEX_FORMAT, version=1)
    with atomic_file(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, index=index.astype(np.int16), sample_origin=origin, sample_size=size,
                     meta=np.array(json.dumps(meta)))
    return path


def load_index(path) -> TextureIndex:
    """Read and validate an index file; any problem raises :class:`BTFFormatError` naming the file."""
    path = check_readable(path, "an index file")
    if not path.is_file():
        raise BTFFormatError(path, "index file does not exist")
    try:
        # Our own handle: np.load leaks the one it opens when the zip is truncated.
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            missing = [k for k in ("index", "sample_origin", "sample_size", "meta") if k not in z.files]
            if missing:
                raise BTFFormatError(path, f"not a btfbench index file: missing {missing}")
            index, origin, size, meta_raw = z["index"], z["sample_origin"], z["sample_size"], z["meta"]
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:  # EOFError: empty / truncated
        if isinstance(exc, BTFFormatError):
            raise
        raise BTFFormatError(path, f"unreadable index file: {exc or type(exc).__name__}") from None
    try:
        meta = json.loads(str(meta_raw))
    except ValueError as exc:
        raise BTFFormatError(path, f"unparsable metadata JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != INDEX_FORMAT:
        raise BTFFormatError(path, f"format is {meta.get('format') if isinstance(meta, dict) else meta!r}, "
                                   f"expected {INDEX_FORMAT!r}")
    _check(path, index, origin, size)
    return TextureIndex(index=index, sample_origin=(int(origin[0]), int(origin[1])), sample_size=int(size),
                        meta=meta)


def _as_index(index, sample_origin) -> TextureIndex:
    if isinstance(index, TextureIndex):
        return index
    arr = np.asarray(index)
    return TextureIndex(index=arr, sample_origin=tuple(sample_origin), sample_size=int(arr.max()) + 1)


def lookup(btf, index, view: int, light: int, sample_origin=(0, 0)) -> np.ndarray:
    """The dependent texture lookup on the CPU: ``[H', W', 3]`` float32 RGB of measured ``(view, light)``.

    ``index``: a :class:`TextureIndex` or a raw ``[H', W', 2]`` array (then ``sample_origin`` applies).
    Raises :class:`BTFFormatError` if the sample crop does not lie inside ``btf``.
    """
    t = _as_index(index, sample_origin)
    y0, x0 = t.sample_origin
    if y0 + t.sample_size > btf.height or x0 + t.sample_size > btf.width:
        raise BTFFormatError(btf.meta.get("path"), f"index sample {t.sample_size}^2 at ({y0}, {x0}) lies outside "
                                                   f"the {btf.height}x{btf.width} BTF")
    crop = np.asarray(btf.data[view, light, y0:y0 + t.sample_size, x0:x0 + t.sample_size], dtype=np.float32)
    return crop[t.index[..., 0], t.index[..., 1]]
