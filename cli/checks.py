"""Checks the subcommands run on their arguments before any work (no heavy imports here).

* :func:`check_output`: an output path is not the input (nor inside it, nor a folder holding it), does not exist
  unless ``--force``, and can be written: the nearest existing ancestor is a folder we may write into.
* :func:`direction` / :func:`direction_list`: argparse ``type=`` functions for ``THETA,PHI`` in degrees, finite,
  theta in a given range (the upper hemisphere).
* :func:`int_range` / :func:`positive_float`: argparse ``type=`` functions for bounded numbers.
* :func:`allow_negative_values`: lets a subparser take ``--light -10,0`` (argparse would read ``-10,0`` as an option).
* :func:`open_data`: open a data source and verify its content hash (native stores) before a fit or a score.

Bad values raise ``ValueError`` / ``FileExistsError`` / ``argparse.ArgumentTypeError`` (exit code 2), an
unwritable output ``PermissionError`` / ``NotADirectoryError`` (exit code 3); see :mod:`btfbench.cli`.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import re
import tempfile
from pathlib import Path

from btfbench.data.errors import BTFFormatError

# btfbench.data.files and btfbench.data.io (numpy) are imported inside the functions that need them: the
# subcommands' argument parsing (`btfbench <cmd> --help`) imports no numpy.

__all__ = ["check_output", "check_replaceable", "direction", "direction_list", "int_range", "positive_float",
           "float_range", "scheduler_address", "MAX_TILING", "allow_negative_values",
           "open_data", "add_allow_subset"]


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


#: What each kind of output is called in a refusal (:func:`check_output` ``replaces``).
_KIND_NAMES = {"store": "native BTF store", "fit": "fit folder", "page": "viewer page folder", "run": "run folder",
               "angle-folders": "UBO2003/UTIA folder", "png": "PNG image", "npy": ".npy array", "npz": ".npz file",
               "json": "JSON file", "btf": "UBO2014 .btf file", "file": "regular file"}


def check_replaceable(out, replaces, flag: str = "-o") -> None:
    """Raise ``FileExistsError`` naming ``out`` unless it is an output ``--force`` may replace: one of the kinds
    ``replaces`` (a kind or a tuple of kinds of :func:`btfbench.data.files.output_kind`: ``"store"``, ``"fit"``,
    ``"page"``, ``"run"``, ``"angle-folders"``, ``"png"``, ``"npy"``, ``"npz"``, ``"json"``, ``"btf"``, ``"file"``
    for any regular file), recognised by btfbench's own marker or the file's signature.  A folder without a
    marker, a device, a FIFO or a file of another type is never replaced."""
    from btfbench.data.files import output_kind

    kinds = (replaces,) if isinstance(replaces, str) else tuple(replaces)
    found = output_kind(out)
    if found in kinds or (found is not None and found != "file" and "file" in kinds and not Path(out).is_dir()):
        return
    wanted = " or ".join(_KIND_NAMES.get(k, k) for k in kinds)
    from btfbench.data.files import _special_kind

    special = _special_kind(out)
    if special is not None:
        what = f"a {special}"
    elif Path(out).is_dir():
        what = f"a {_KIND_NAMES[found]}" if found in _KIND_NAMES else "a folder btfbench did not write (no btfbench marker)"
    else:
        what = f"a {_KIND_NAMES.get(found, 'file')} of another type" if found != "file" else "a file of another type"
    raise FileExistsError(f"{flag} {out}: --force replaces only a {wanted} btfbench wrote, and this is {what}; "
                          f"remove it yourself or choose another path")


def check_output(out, *, inputs=(), force: bool = False, flag: str = "-o", create_parents: bool = True,
                 allow_inside: bool = False, replaces=("store", "fit", "page", "run", "angle-folders", "file")) -> Path:
    """Check the output path ``out`` before any work; returns it as a :class:`Path`.

    Refuses (ValueError) an output equal to an input, inside one, or holding one (``--force`` would destroy
    the data); an existing output without ``force`` (FileExistsError); with ``force``, an existing output that
    is not one of the kinds ``replaces`` btfbench wrote (:func:`check_replaceable`: a folder without btfbench's
    marker, a device, a FIFO, a file of another type; FileExistsError); a name too long for the file system
    with the atomic writer's suffix (ValueError); an output under a file (NotADirectoryError) or in a folder
    that cannot be written (PermissionError); with ``create_parents=False`` a missing parent folder
    (FileNotFoundError).  ``allow_inside``: a new file inside an input folder is fine (a render next to its
    fit), only the input itself and folders holding it are refused."""
    from btfbench.data.files import check_name_length

    out = Path(out)
    resolved = out.resolve()
    for inp in inputs:
        if inp is None:
            continue
        src = Path(inp).resolve()
        if (not allow_inside and _inside(resolved, src)) or _inside(src, resolved):
            raise ValueError(f"{flag} {out}: the output would overwrite the input {inp} (choose another path)")
    if os.path.lexists(out) and not force:
        raise FileExistsError(f"{out}: already exists (use --force to replace it)")
    if os.path.lexists(out):
        check_replaceable(out, replaces, flag)
    check_name_length(out, flag)
    if out.is_dir() and not out.is_symlink() and force and not os.access(out, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "cannot replace this folder (permission denied)", str(out))
    ancestor = resolved.parent
    while not ancestor.exists():
        if not create_parents:
            raise FileNotFoundError(f"{flag} {out}: the folder {out.parent} does not exist")
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{ancestor} is a file, not a folder", str(out))
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, f"the folder {ancestor} is not writable", str(out))
    try:  # os.access does not see every case (root on a special file system): try it
        os.rmdir(tempfile.mkdtemp(prefix=".btfbench-check-", dir=ancestor))
    except OSError as exc:
        raise PermissionError(exc.errno or errno.EACCES, f"cannot write into the folder {ancestor} "
                              f"({exc.strerror or exc})", str(out)) from None
    return out


#: Largest ``--tiling`` (texture repeats across an object): beyond it float32 texture coordinates lose the
#: precision to address texels and a frame comes out black.
MAX_TILING = 1024.0


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{what} must be finite, got {text.strip()!r}")
    return value


def _parse_direction(text: str, theta_max: float, closed: bool) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not THETA,PHI in degrees")
    theta, phi = _number(parts[0], "theta"), _number(parts[1], "phi")
    bracket = "]" if closed else ")"
    if theta < 0 or theta > theta_max or (not closed and theta == theta_max):
        raise argparse.ArgumentTypeError(f"{text!r}: theta {theta:g} lies outside [0, {theta_max:g}{bracket} "
                                         f"degrees (the upper hemisphere)")
    return theta, phi


def direction(theta_max: float = 90.0, closed: bool = False):
    """argparse ``type=``: ``"THETA,PHI"`` (degrees) -> ``(theta, phi)``, checked (finite, ``0 <= theta <
    theta_max``, or ``<=`` when ``closed``): the one parse of a direction; handlers receive the value."""
    def parse(text: str) -> tuple[float, float]:
        return _parse_direction(text, theta_max, closed)
    parse.__name__ = "direction"
    return parse


def direction_list(theta_max: float = 90.0, closed: bool = True):
    """argparse ``type=``: ``"T,P;T,P;..."`` -> ``((theta, phi), ...)``, each checked as :func:`direction`."""
    def parse(text: str) -> tuple[tuple[float, float], ...]:
        return tuple(_parse_direction(part.strip(), theta_max, closed) for part in text.split(";"))
    parse.__name__ = "direction list"
    return parse


def int_range(lo: int, hi: int):
    """argparse ``type=``: an integer in ``[lo, hi]``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} lies outside [{lo}, {hi}]")
        return value
    parse.__name__ = "integer"
    return parse


def positive_float(text: str) -> float:
    """argparse ``type=``: a finite float > 0."""
    value = _number(text, "value")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def float_range(lo: float, hi: float, lo_open: bool = True, hi_open: bool = False):
    """argparse ``type=``: a finite float in ``(lo, hi]`` (``lo_open`` / ``hi_open`` choose the brackets)."""
    def parse(text: str) -> float:
        value = _number(text, "value")
        if value < lo or value > hi or (lo_open and value == lo) or (hi_open and value == hi):
            raise argparse.ArgumentTypeError(f"{value:g} lies outside {'(' if lo_open else '['}{lo:g}, {hi:g}"
                                             f"{')' if hi_open else ']'}")
        return value
    parse.__name__ = "number"
    return parse


#: A Dask scheduler address: ``[tcp|tls|ucx|ws|wss://]HOST[:PORT]``, HOST a name, an IPv4 address or ``[IPv6]``.
_ADDRESS = re.compile(r"^(?:(?P<scheme>tcp|tls|ucx|ws|wss)://)?(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.-]*)"
                      r"(?::(?P<port>\d{1,5}))?/?$")


def scheduler_address(text: str) -> str:
    """argparse ``type=``: a Dask scheduler address (``tcp://host:8786``, ``host:8786``, ``tls://[::1]:8786``),
    checked by its form and port range before any connection is tried (a malformed one would otherwise be
    retried for the connection timeout)."""
    m = _ADDRESS.match(text.strip())
    if not m or (m["port"] is not None and not 0 < int(m["port"]) <= 65535):
        raise argparse.ArgumentTypeError(f"{text!r} is not a scheduler address (expected e.g. tcp://host:8786)")
    return text.strip()


#: argparse reads a token that starts with '-' as an option unless it looks like a plain negative number; a
#: direction list such as "-10,0" or "-10,0;20,5" is a value too.
_NEGATIVE_VALUE = re.compile(r"^-\.?\d[\d.eE+-]*(\s*[,;].*)?$")


def add_allow_subset(parser) -> None:
    """The ``--allow-subset`` flag of the subcommands that read data."""
    parser.add_argument("--allow-subset", action="store_true",
                        help="read a UBO2003/UTIA capture with view folders missing")


def allow_negative_values(parser: argparse.ArgumentParser) -> None:
    """Let ``parser`` take values such as ``-10,0`` after an option (``--light -10,0``); ``--light=-10,0`` works
    with any parser.  Call before adding arguments (argparse records negative-number-like option names)."""
    parser._negative_number_matcher = _NEGATIVE_VALUE  # argparse's own hook (an attribute of every parser)


def open_data(path, verify: bool = True, allow_subset: bool = False, **kwargs):
    """:func:`btfbench.data.io.open_btf` plus, with ``verify``, the content-hash check of a native store
    (:func:`btfbench.data.io.native.verify_content`: the data and the sidecar's metadata), so a command never
    reads data that changed; and always the refusal of NaN/Inf values (checked in the same pass as the hash).
    ``allow_subset`` reaches the UBO2003/UTIA readers (a capture with view folders missing); ``kwargs`` reach
    :func:`btfbench.data.io.open_btf` (``components`` of a UBO2014 file).  The one call every command that
    reads data makes (``fit``, ``score``, ``convert``, ``synthesize``, ``render`` and ``view`` of a data source,
    ``evaluate``)."""
    from btfbench.data.container import NonFiniteScan
    from btfbench.data.files import check_readable
    from btfbench.data.io import detect_layout, open_btf
    from btfbench.data.io.native import verify_content

    check_readable(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: does not exist")
    if allow_subset and detect_layout(path) in ("ubo2003", "utia"):
        kwargs["allow_subset"] = True
    btf = open_btf(path, **kwargs)
    if verify:
        verify_content(btf, finite=True)
    else:
        problem = NonFiniteScan(btf.data.shape).scan_all(btf.data).problem()
        if problem:
            raise BTFFormatError(path, problem)
    return btf
