"""Writing files safely and JSON: the one implementation every writer in btfbench uses.

Atomic writes: the content goes to a hidden temporary sibling (``.NAME.partial-XXXXXXXX``) in the same folder,
is flushed, and is renamed onto ``NAME`` with ``os.replace`` only when complete, so a reader never sees a
half-written file and a failure (an exception, Ctrl-C) removes the temporary.  Replacing an existing folder
moves the old one aside first (``.NAME.old-XXXXXXXX``), then renames the new one in, then deletes the old one.

JSON: :func:`json_default` serialises numpy scalars and arrays, paths and objects with ``to_json()``;
:func:`json_safe` turns non-finite floats into ``null`` (JSON has no NaN).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = ["tmp_sibling", "atomic_file", "atomic_folder", "atomic_write_bytes", "atomic_write_text",
           "replace_path", "json_default", "to_json", "json_safe", "refuse_existing"]


def tmp_sibling(path, kind: str = "partial") -> Path:
    """A hidden, unique sibling of ``path``: ``.NAME.<kind>-XXXXXXXX``."""
    path = Path(path)
    return path.parent / f".{path.name}.{kind}-{uuid.uuid4().hex[:8]}"


def refuse_existing(path, overwrite: bool) -> Path:
    """``path``; raises ``FileExistsError`` naming it when it exists and ``overwrite`` is false."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass --force / overwrite=True to replace it)")
    return path


def replace_path(tmp: Path, path: Path) -> None:
    """Move the finished ``tmp`` (file or folder) onto ``path``, replacing what is there."""
    if path.is_dir() and not path.is_symlink():
        old = tmp_sibling(path, "old")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)


@contextlib.contextmanager
def atomic_file(path, overwrite: bool = True) -> Iterator[Path]:
    """``with atomic_file(path) as tmp:`` write the file ``tmp``; on success it is fsynced and renamed onto
    ``path``, on an exception removed.  Refuses an existing ``path`` unless ``overwrite``."""
    path = refuse_existing(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path)
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        replace_path(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_folder(path, overwrite: bool = False) -> Iterator[Path]:
    """``with atomic_folder(path) as tmp:`` write into the folder ``tmp``; on success it replaces ``path``,
    on an exception it is removed.  Refuses an existing ``path`` unless ``overwrite``."""
    path = refuse_existing(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
        replace_path(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path, data: bytes, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (see the module docstring)."""
    with atomic_file(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return Path(path)


def atomic_write_text(path, text: str, overwrite: bool = True) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def json_default(obj):
    """``json.dumps(default=...)`` for numpy scalars/arrays, paths and objects with ``to_json()``."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "to_json"):
        return obj.to_json()
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def to_json(obj: Any, **kw) -> str:
    """``json.dumps`` with :func:`json_default`."""
    return json.dumps(obj, default=json_default, **kw)


def json_safe(obj):
    """``obj`` with numpy scalars unwrapped and non-finite floats replaced by ``None`` (valid strict JSON)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
