"""Writing files safely and JSON: the one implementation every writer in btfbench uses.

Atomic writes: the content goes to a hidden temporary sibling (``.NAME.partial-PID@HOST-XXXXXXXX``) in the same
folder, is flushed, and is renamed onto ``NAME`` with ``os.replace`` only when complete, so a reader never sees a
half-written file and a failure (an exception, Ctrl-C) removes the temporary.  Replacing an existing folder
swaps the two in one step where the OS can (Linux ``renameat2(RENAME_EXCHANGE)``), then deletes the old one
(now under the temporary's name); elsewhere it moves the old one aside first (``.NAME.old-PID@HOST-XXXXXXXX``),
then renames the new one in.

Stale siblings (a process killed with SIGKILL, a power cut): :func:`stale_siblings` lists the ``.NAME.partial-*``
and ``.NAME.old-*`` siblings whose writer is gone, and :func:`clean_stale`, which every write to ``NAME`` calls
first, removes them.  The rule, safe for concurrent writers: a sibling written on this machine (the host tag in
its name) is stale when the process id in its name is not running; one written elsewhere (another host or
container sharing the folder) or without a process id, when it is older than :data:`STALE_AGE_S`; a sibling of
a running process is never touched.  If ``NAME`` itself is missing and a
stale ``.NAME.old-*`` is there (killed between the two renames of the fallback), it is moved back to ``NAME``.

JSON: :func:`json_default` serialises numpy scalars and arrays, paths and objects with ``to_json()``;
:func:`json_safe` turns non-finite floats into ``null`` (JSON has no NaN).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import math
import os
import re
import shutil
import socket
import stat
import sys
import time
import uuid
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from btfbench.data.errors import BTFFormatError

__all__ = ["read_sidecar", "has_sidecar", "tmp_sibling", "stale_siblings", "clean_stale", "STALE_AGE_S", "atomic_file", "atomic_folder", "atomic_write_bytes", "atomic_write_text",
           "replace_path", "json_default", "to_json", "json_safe", "refuse_existing", "OUTPUT_MARKER",
           "write_marker", "read_marker", "output_kind", "check_readable", "check_name_length", "safe_name",
           "remove_live_temporaries"]


#: A temporary sibling without a process id in its name is stale after this many seconds.
STALE_AGE_S = 3600.0

_SIBLING = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|old)-(?:(?P<pid>\d+)(?:@(?P<host>[0-9a-f]{6}))?-)?"
                      r"[0-9a-f]{8}$")

#: This machine in a temporary's name: a process id is only checked on the machine (container) that wrote it.
_HOST = hashlib.blake2b(socket.gethostname().encode(), digest_size=3).hexdigest()


#: The ``partial`` temporaries this process created (:func:`tmp_sibling`); those still on disk are half-written.
_LIVE: set[Path] = set()


def tmp_sibling(path, kind: str = "partial") -> Path:
    """A hidden, unique sibling of ``path``: ``.NAME.<kind>-PID@HOST-XXXXXXXX`` (this process and machine).  A
    ``partial`` one is remembered, so :func:`remove_live_temporaries` can remove it if the process must end
    before its writer does."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{kind}-{os.getpid()}@{_HOST}-{uuid.uuid4().hex[:8]}"
    if kind == "partial":
        _LIVE.add(tmp)
    return tmp


def remove_live_temporaries() -> list[Path]:
    """Remove the half-written temporaries of this process that are still on disk (a finished write renamed
    its temporary away); returns them.  For a process ending at once on a signal (:mod:`btfbench.cli.signals`)."""
    removed = []
    for tmp in list(_LIVE):
        if os.path.lexists(tmp):
            _remove(tmp)
            removed.append(tmp)
        _LIVE.discard(tmp)
    return removed


def _pid_running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # exists, owned by someone else (or cannot tell): treat as running
        return True
    return True


def stale_siblings(path) -> list[Path]:
    """The ``.NAME.partial-*`` / ``.NAME.old-*`` siblings of ``path`` left by a writer that is gone (see the
    module docstring for the rule)."""
    path = Path(path)
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return []
    out = []
    for entry in entries:
        m = _SIBLING.match(entry.name)
        if not m or m["name"] != path.name:
            continue
        if m["pid"] is not None and m["host"] in (None, _HOST):
            stale = not _pid_running(int(m["pid"]))
        else:
            try:
                stale = time.time() - entry.lstat().st_mtime > STALE_AGE_S
            except OSError:
                continue
        if stale:
            out.append(entry)
    return sorted(out)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def clean_stale(path) -> list[Path]:
    """Remove the stale siblings of ``path`` (restoring a stale ``.old`` copy when ``path`` is missing);
    returns what was removed or restored.  Never raises for a sibling it cannot remove."""
    path = Path(path)
    stale = stale_siblings(path)
    if not stale:
        return []
    if not os.path.lexists(path):
        olds = [p for p in stale if _SIBLING.match(p.name)["kind"] == "old"]
        if len(olds) == 1:
            with contextlib.suppress(OSError):
                os.replace(olds[0], path)
                stale.remove(olds[0])
    for p in stale:
        _remove(p)
    return stale


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0


def refuse_existing(path, overwrite: bool) -> Path:
    """``path``; raises ``FileExistsError`` naming it when it exists and ``overwrite`` is false, and
    ``FileExistsError`` too when it is a special file (a device, a FIFO, a socket): never replaced."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass --force / overwrite=True to replace it)")
    kind = _special_kind(path)
    if kind is not None:
        raise FileExistsError(f"{path}: is a {kind}, not a file or folder btfbench wrote; refusing to replace it")
    return path


#: File of btfbench's own marker in the output folders that carry no sidecar of their own (run folders,
#: UBO2003 folders written by btfbench): ``{"format": "btfbench-output", "kind": ..., ...}``.
OUTPUT_MARKER = ".btfbench-output.json"
_MARKER_FORMAT = "btfbench-output"

#: The signatures of the files btfbench writes, by kind (``--force`` replaces a file only of the expected kind).
_FILE_SIGNATURES = {"png": (b"\x89PNG\r\n\x1a\n",), "npy": (b"\x93NUMPY",), "npz": (b"PK\x03\x04", b"PK\x05\x06"),
                    "json": (b"{", b"["), "btf": (b"!",)}

#: Sidecars that mark a folder as a btfbench output: kind -> (file, its "format").
_FOLDER_SIDECARS = {"store": ("meta.json", "btfbench-native"), "fit": ("fit.json", "btfbench-fit")}


def _special_kind(path) -> str | None:
    """``"FIFO"``, ``"character device"``, ``"block device"`` or ``"socket"`` for such a ``path`` (followed
    through symlinks), else None (a regular file, a folder, a missing path)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    for test, name in ((stat.S_ISFIFO, "FIFO"), (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"),
                       (stat.S_ISSOCK, "socket")):
        if test(mode):
            return name
    return None


def check_readable(path, what: str = "data") -> Path:
    """``path``, refused (:class:`btfbench.data.errors.BTFFormatError`) when it is a FIFO, a device or a socket:
    checked with ``stat`` only, never opened, so a FIFO never blocks the reader.  A missing path passes (the
    caller reports it)."""
    kind = _special_kind(path)
    if kind is not None:
        raise BTFFormatError(path, f"is a {kind}, not a regular file or folder ({what} must be one)")
    return Path(path)


def write_marker(folder, kind: str, **fields) -> Path:
    """Write btfbench's marker (:data:`OUTPUT_MARKER`) into ``folder``: it makes ``folder`` an output that
    ``--force`` may replace (:func:`output_kind`); ``fields`` are recorded with it."""
    path = Path(folder) / OUTPUT_MARKER
    atomic_write_text(path, json.dumps({"format": _MARKER_FORMAT, "kind": kind, **fields}, default=json_default))
    return path


def read_marker(folder) -> dict | None:
    """The marker :func:`write_marker` wrote into ``folder`` (None when there is none or it is unreadable)."""
    path = Path(folder) / OUTPUT_MARKER
    if _special_kind(path) is not None:
        return None
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("format") == _MARKER_FORMAT else None


def _viewer_page(folder: Path) -> bool:
    manifest = folder / "data" / "manifest.js"
    if not (folder / "index.html").is_file() or not manifest.is_file() or _special_kind(manifest):
        return False
    try:
        with open(manifest, "rb") as fh:
            return b"btfbench-viewer" in fh.read(1 << 16)
    except OSError:
        return False


def output_kind(path) -> str | None:
    """Which btfbench output ``path`` is, from btfbench's own marks: a folder is ``"store"`` (native sidecar),
    ``"fit"`` (fit sidecar), ``"page"`` (a viewer page), or the kind of its :data:`OUTPUT_MARKER` (``"run"``,
    ``"angle-folders"``, ...); a regular file is the kind whose signature it starts with (``"png"``, ``"npy"``,
    ``"npz"``, ``"json"``, ``"btf"``) or ``"file"``.  None for anything else (a folder without a mark, a device,
    a FIFO, a missing path).  Never opens a special file."""
    path = Path(path)
    if not os.path.exists(path) or _special_kind(path) is not None:
        return None
    if path.is_dir():
        for kind, (name, fmt) in _FOLDER_SIDECARS.items():
            if _special_kind(path / name) is None and has_sidecar(path / name, fmt):
                return kind
        if _viewer_page(path):
            return "page"
        marker = read_marker(path)
        return str(marker.get("kind")) if marker else None
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError:
        return None
    for kind, signatures in _FILE_SIGNATURES.items():
        if head.startswith(signatures):
            return kind
    return "file"


#: The longest suffix a temporary sibling adds to a name (:func:`tmp_sibling`: ``.NAME.partial-PID@HOST-XXXXXXXX``,
#: process ids up to 10 digits), plus the ``.parts`` folder of a distributed fit.
_SIBLING_EXTRA = len(".") + len(".partial-") + 10 + len("@000000-") + 8 + len(".parts")


def check_name_length(path, flag: str = "-o") -> None:
    """Raise ``ValueError`` naming ``path`` when its name, with the suffix of the atomic writers' temporary
    sibling, would exceed the file system's name limit (``NAME_MAX``, 255 bytes on most): checked before any
    work, so the write never fails at the end naming a hidden temporary."""
    path = Path(path)
    folder = path.resolve().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        limit = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        limit = 255
    for part in path.parts[:-1]:
        if len(os.fsencode(part)) > limit:
            raise ValueError(f"{flag} {path}: the folder name {part[:40]!r}... is {len(os.fsencode(part))} bytes, "
                             f"longer than the {limit} bytes the file system allows")
    n = len(os.fsencode(path.name))
    if n + _SIBLING_EXTRA > limit:
        raise ValueError(f"{flag} {path}: the name is {n} bytes; the file system allows {limit} and the atomic "
                         f"writer's temporary adds up to {_SIBLING_EXTRA}, so at most {limit - _SIBLING_EXTRA} "
                         f"bytes fit (choose a shorter name)")


_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,99}$")


def safe_name(name, what: str, where=None) -> str:
    """``name`` when it can be used as one file-name component inside an output folder (letters, digits,
    ``. _ + -``, not starting with ``.`` or ``-``, at most 100 characters): no ``/``, ``\\``, ``..`` or
    absolute path can make an output land outside its folder.  Otherwise :class:`btfbench.data.errors.
    BTFFormatError` naming ``where`` (the config or data file the name comes from)."""
    text = str(name)
    if not _SAFE_NAME.match(text) or ".." in text:
        raise BTFFormatError(where, f"{what} {text!r} cannot be used in file names (letters, digits and . _ + - "
                                    f"only, not starting with '.' or '-', no '..', at most 100 characters)")
    return text


def replace_path(tmp: Path, path: Path) -> None:
    """Move the finished ``tmp`` (file or folder) onto ``path``, replacing what is there."""
    if path.is_dir() and not path.is_symlink():
        if _exchange(tmp, path):  # one step: there is always a complete folder at ``path``
            shutil.rmtree(tmp, ignore_errors=True)
            return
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
    clean_stale(path)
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
    clean_stale(path)
    tmp = tmp_sibling(path)
    try:
        tmp.mkdir()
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


def read_sidecar(path, fmt: str, missing: str) -> dict:
    """The JSON object in ``path`` whose ``"format"`` is ``fmt``; a missing file (``missing`` says what it means),
    unreadable JSON or another format raises :class:`btfbench.data.errors.BTFFormatError` naming ``path``."""
    path = Path(path)
    check_readable(path, "a sidecar")
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise BTFFormatError(path, f"missing ({missing})") from None
    except UnicodeDecodeError as exc:
        raise BTFFormatError(path, f"not UTF-8 text (byte {exc.start}): not a JSON sidecar") from None
    except (OSError, ValueError) as exc:
        raise BTFFormatError(path, f"unreadable JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise BTFFormatError(path, f"format {found!r} is not {fmt!r}")
    return meta


def has_sidecar(path, fmt: str) -> bool:
    """True when ``path`` is a readable JSON object whose ``"format"`` is ``fmt`` (never raises; never opens a
    FIFO or a device)."""
    if _special_kind(path) is not None:
        return False
    try:
        meta = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == fmt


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
