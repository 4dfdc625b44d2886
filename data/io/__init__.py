"""Readers and writers for BTF data: native, Bonn UBO2003/ATRIUM, Bonn UBO2014 (.btf), UTIA, RTI captures, HP PTM.

:func:`open_btf` recognises the layout of a path and returns a :class:`btfbench.data.container.BTF`.
"""

from __future__ import annotations

from pathlib import Path

from btfbench.data.errors import BTFFormatError
from btfbench.data.files import check_readable
from btfbench.data.io import ubo2003, ubo2014, utia
from btfbench.data.io.native import is_native, load_native, save_native
from btfbench.data.io.rti import read_rti
from btfbench.data.io.ubo2003 import read_ubo2003
from btfbench.data.io.ubo2014 import read_ubo2014
from btfbench.data.io.utia import read_utia

__all__ = ["open_btf", "detect_layout", "load_native", "save_native"]


def detect_layout(path) -> str:
    """One of ``native``, ``ubo2003``, ``utia``, ``rti``, ``ptm``, ``ubo2014``; raises :class:`BTFFormatError`."""
    p = check_readable(path)
    if not p.exists():
        raise BTFFormatError(p, "does not exist")
    if p.is_file():
        if p.suffix.lower() == ".ptm":
            return "ptm"
        if p.name.lower().endswith(".lp"):
            return "rti"
        if ubo2014.looks_like(p):
            return "ubo2014"
        if p.suffix.lower() == ".btf":
            raise BTFFormatError(p, "not a UBO2014 BTF file (no known signature such as !DFMF08FCR or !FMF12FCER)")
        raise BTFFormatError(p, "unrecognised file (expected a UBO2014 .btf file, a .ptm file or a folder)")
    if is_native(p):
        return "native"
    if (p / "dirs.lp").is_file() or any(p.glob("*.lp")):
        return "rti"
    subdirs = [d.name for d in p.iterdir() if d.is_dir()]
    if any(d.startswith("tv") and "_pv" in d for d in subdirs):
        for d in sorted(subdirs):
            if not (d.startswith("tv") and "_pv" in d):
                continue
            files = [f.name for f in (p / d).iterdir() if f.is_file()]
            if any(ubo2003.looks_like(f) for f in files):
                return "ubo2003"
            if any(utia.looks_like(f) for f in files):
                return "utia"
        raise BTFFormatError(p, "view folders found but no image names in UBO2003 or UTIA form")
    raise BTFFormatError(p, "unrecognised layout (not native, UBO2003, UTIA or an RTI folder with dirs.lp)")


def open_btf(path, **kwargs):
    """Open any supported data source as a BTF (``.ptm`` files are models: use :func:`btfbench.data.io.ptm.load_ptm`)."""
    layout = detect_layout(path)
    if layout == "native":
        return load_native(path, **kwargs)
    if layout == "ubo2003":
        return read_ubo2003(path, **kwargs)
    if layout == "utia":
        return read_utia(path, **kwargs)
    if layout == "rti":
        return read_rti(path, **kwargs)
    if layout == "ubo2014":
        return read_ubo2014(path, **kwargs)
    raise BTFFormatError(path, "a .ptm file is a fitted PTM model, not a BTF: load it with btfbench.data.io.ptm.load_ptm")
