"""UTIA BTF layout (Filip, Haindl; UTIA BTF database): view folders of per-light images.

Layout of ``PATH/``::

    tv000_pv000/tl000_pl000_tv000_pv000.png
    tv000_pv000/tl015_pl000_tv000_pv000.png
    ...

Angles are 3-digit integer degrees in the names (authoritative).  ``.png`` files are sRGB, 8 or 16 bit
(16-bit PNGs are decoded here because Pillow truncates them); ``.exr`` files are linear floats and need
the optional ``OpenEXR`` package -- without it reading one raises :class:`BTFFormatError` naming the file
(imageio 2.38 has no EXR backend without extra plugins either).  Directions, data order and pixel frame
are those of :mod:`btfbench.data.io.ubo2003`, whose folder machinery this module reuses.
"""

from __future__ import annotations

import re
from pathlib import Path

from btfbench.data.container import BTF
from btfbench.data.io.ubo2003 import read_angle_folders, write_angle_folders

__all__ = ["looks_like", "parse_name", "read_utia", "write_utia"]

_FILE = re.compile(r"^tl(\d{3})_pl(\d{3})_tv(\d{3})_pv(\d{3})\.(png|exr)$", re.IGNORECASE)


def parse_name(filename: str) -> tuple[int, int, int, int] | None:
    """``(theta_l, phi_l, theta_v, phi_v)`` degrees from a UTIA image name, ``None`` if it is not one."""
    m = _FILE.match(Path(filename).name)
    if not m:
        return None
    return tuple(int(m.group(i)) for i in range(1, 5))


def looks_like(filename) -> bool:
    """True for a UTIA image name ``tlTTT_plPPP_tvTTT_pvPPP.png|exr``."""
    return parse_name(str(filename)) is not None


def read_utia(path, out=None, overwrite: bool = False, dtype="float32", strict: bool = False,
              allow_subset: bool = False) -> BTF:
    """Read a UTIA folder into a :class:`BTF` ``[V, L, H, W, 3]`` linear float32 (see module docstring);
    ``allow_subset`` accepts a capture with view folders missing."""
    return read_angle_folders(path, parse_name, "utia", out=out, overwrite=overwrite, dtype=dtype, strict=strict,
                              allow_subset=allow_subset)


def write_utia(btf: BTF, path, overwrite: bool = False, fmt: str = "png", bits: int = 8) -> Path:
    """Write ``btf`` in the UTIA layout: sRGB ``png`` of ``bits`` 8 or 16, or linear ``exr`` (needs OpenEXR).

    Atomic; sRGB output clips to [0, 1].
    """
    if fmt.lower() not in ("png", "exr"):
        raise ValueError(f"UTIA images are png or exr, not {fmt!r}")
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")

    def name(index, tl, pl, tv, pv):
        return f"tl{tl:03d}_pl{pl:03d}_tv{tv:03d}_pv{pv:03d}"

    return write_angle_folders(btf, path, name, fmt, overwrite=overwrite, bits=bits)
