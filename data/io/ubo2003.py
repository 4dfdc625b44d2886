"""Bonn UBO2003 / ATRIUM BTF layout: one folder per view, one sRGB image per (light, view).

Layout of ``PATH/`` (Sattler, Sarlette, Klein 2003; the ATRIUM/UBO2003 distribution)::

    tv000_pv000/00000 tl000 pl000 tv000 pv000.jpg
    tv000_pv000/00001 tl015 pl000 tv000 pv000.jpg
    ...
    tv075_pv345/06560 tl075 pl345 tv075 pv345.jpg

Folder ``tvTTT_pvPPP`` holds view (theta_v, phi_v) = (TTT, PPP) degrees; files are named
``NNNNN tlTTT plPPP tvTTT pvPPP.<jpg|png>`` (space separated, angles as 3-digit integer degrees).  The
running number ``NNNNN`` is ignored: the angles in the name are authoritative.  Images are 8-bit (or 16-bit
PNG) sRGB and are decoded with the exact sRGB EOTF into linear float32 (:mod:`btfbench.data.io.images`).

Directions: when the angles are the 81 UBO2003 directions they map onto :func:`btfbench.data.directions.ubo2003`
(ring order); a subset of them gives a ``"ubo2003[subset]"`` sampling in the same order, and any other
set a ``"custom"`` sampling sorted by (theta, phi).  Missing view folders: a folder holding more than half of
the 81 UBO2003 views but not all of them looks like a capture with folders lost, and is refused naming the
missing ``tvTTT_pvPPP`` folders unless ``allow_subset=True`` (``--allow-subset``); a small deliberate subset
(at most 40 views) is read as such.  Data order is ``[view, light]`` in sampling order;
pixel rows are image rows, row 0 at the top (tangent x = +column, y = up = towards row 0).

The folder-of-views machinery here (:func:`read_angle_folders`, :func:`write_angle_folders`) is shared
with the UTIA layout (:mod:`btfbench.data.io.utia`), which differs only in its file names and EXR support.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import numpy as np

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, ubo2003
from btfbench.data.errors import BTFFormatError
from btfbench.data.files import atomic_folder, write_marker
from btfbench.data.io.images import ArraySink, read_linear_rgb, write_exr, write_srgb

__all__ = ["looks_like", "parse_name", "read_ubo2003", "write_ubo2003", "read_angle_folders",
           "write_angle_folders", "VIEW_FOLDER"]

#: View folder name shared by UBO2003 and UTIA: ``tvTTT_pvPPP``.
VIEW_FOLDER = re.compile(r"^tv(\d{3})_pv(\d{3})$")
_FILE = re.compile(r"^(\d+) tl(\d{3}) pl(\d{3}) tv(\d{3}) pv(\d{3})\.(jpe?g|png)$", re.IGNORECASE)

# Files that Windows/macOS file browsers leave in image folders; anything else unparsable is an error.
_JUNK = {"thumbs.db", "desktop.ini"}

# An angle parser maps a file name to (theta_l, phi_l, theta_v, phi_v) in degrees, or None.
AngleParser = Callable[[str], "tuple[int, int, int, int] | None"]


def parse_name(filename: str) -> tuple[int, int, int, int] | None:
    """``(theta_l, phi_l, theta_v, phi_v)`` degrees from a UBO2003 image name, ``None`` if it is not one."""
    m = _FILE.match(Path(filename).name)
    if not m:
        return None
    return int(m.group(2)), int(m.group(3)), int(m.group(4)), int(m.group(5))


def looks_like(filename) -> bool:
    """True for a UBO2003 image name ``NNNNN tlTTT plPPP tvTTT pvPPP.jpg``."""
    return parse_name(str(filename)) is not None


def _direction_key(theta: float, phi: float) -> tuple[float, float]:
    """Angles as a hashable key; the pole has one direction whatever its phi."""
    return (float(theta), 0.0 if theta == 0 else float(phi) % 360.0)


def _sampling_for(angles: list[tuple[float, float]], what: str, root: Path) -> tuple[Sampling, list[int]]:
    """The sampling of a direction set and, for each input angle pair, its index in that sampling."""
    full = ubo2003()
    try:
        idx = [full.find(t, p) for t, p in angles]
    except KeyError:
        idx = None
    if idx is not None:
        if len(set(idx)) != len(idx):
            raise BTFFormatError(root, f"two {what} names map onto the same UBO2003 direction")
        if len(idx) == len(full):
            return full, idx
        order = sorted(idx)
        sampling = Sampling(name="ubo2003[subset]", theta=full.theta[order], phi=full.phi[order])
        return sampling, [order.index(i) for i in idx]
    order = sorted(range(len(angles)), key=lambda i: angles[i])
    sampling = Sampling(name="custom", theta=[angles[i][0] for i in order], phi=[angles[i][1] for i in order])
    cos = np.clip(sampling.vectors @ sampling.vectors.T, -1.0, 1.0)
    np.fill_diagonal(cos, -1.0)
    if np.any(cos > np.cos(np.deg2rad(1e-3))):
        raise BTFFormatError(root, f"two {what} names denote the same direction")
    return sampling, [order.index(i) for i in range(len(angles))]


#: A view subset of more than this many UBO2003 views is taken for a capture with missing folders.
SUBSET_MAX_VIEWS = 40


def _check_missing_views(root: Path, view_sampling: Sampling, allow_subset: bool) -> None:
    if allow_subset or view_sampling.name != "ubo2003[subset]" or len(view_sampling) <= SUBSET_MAX_VIEWS:
        return
    full = ubo2003()
    present = {full.find(t, p) for t, p in zip(view_sampling.theta, view_sampling.phi)}
    missing = [f"tv{int(round(full.theta[i])):03d}_pv{int(round(full.phi[i])):03d}"
               for i in range(len(full)) if i not in present]
    shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
    raise BTFFormatError(root, f"{len(missing)} of the 81 UBO2003 view folders are missing ({shown}); pass "
                               f"allow_subset=True / --allow-subset to read the {len(view_sampling)} views present")


def read_angle_folders(path, parse: AngleParser, layout: str, out=None, overwrite: bool = False,
                       dtype="float32", strict: bool = False, allow_subset: bool = False) -> BTF:
    """Read a folder of ``tvTTT_pvPPP`` view folders whose image names ``parse`` into angles.

    ``out``: stream into a native BTF folder at this path (returned opened as a memmap) instead of RAM.
    ``strict``: require the full 81-direction UBO2003 view and light sets.  ``allow_subset``: accept a folder
    with UBO2003 view folders missing (see the module docstring).
    Raises :class:`BTFFormatError` (naming the file) for unparsable or duplicate names, a view folder whose
    lights differ from the others, images of different sizes and unreadable images.
    """
    root = Path(path)
    if not root.is_dir():
        raise BTFFormatError(root, "not a folder")
    views: dict[tuple[float, float], Path] = {}
    for d in sorted(root.iterdir()):
        if not d.is_dir() or d.name.startswith("."):
            continue
        m = VIEW_FOLDER.match(d.name)
        if not m:
            if d.name.startswith("tv"):
                raise BTFFormatError(d, "view folder name is not of the form tvTTT_pvPPP")
            continue
        key = _direction_key(int(m.group(1)), int(m.group(2)))
        if key in views:
            raise BTFFormatError(d, f"same view direction as {views[key].name}")
        views[key] = d
    if not views:
        raise BTFFormatError(root, f"no view folders tvTTT_pvPPP ({layout} layout)")

    per_view: dict[tuple[float, float], dict[tuple[float, float], Path]] = {}
    for vkey, d in views.items():
        lights: dict[tuple[float, float], Path] = {}
        for f in sorted(d.iterdir()):
            if f.name.startswith(".") or f.name.lower() in _JUNK or f.is_dir():
                continue
            angles = parse(f.name)
            if angles is None:
                raise BTFFormatError(f, f"file name is not a {layout} image name")
            if _direction_key(angles[2], angles[3]) != vkey:
                raise BTFFormatError(f, f"view angles in the name disagree with its folder {d.name}")
            lkey = _direction_key(angles[0], angles[1])
            if lkey in lights:
                raise BTFFormatError(f, f"duplicate light direction (also {lights[lkey].name})")
            lights[lkey] = f
        if not lights:
            raise BTFFormatError(d, "view folder holds no images")
        per_view[vkey] = lights

    first_key = next(iter(views))
    light_set = set(per_view[first_key])
    for vkey, lights in per_view.items():
        if set(lights) != light_set:
            missing = sorted(light_set - set(lights))
            extra = sorted(set(lights) - light_set)
            raise BTFFormatError(views[vkey], f"lights differ from {views[first_key].name}: missing "
                                 f"(theta, phi) {missing[:5]}, extra {extra[:5]}")

    view_keys = list(views)
    light_keys = sorted(light_set)
    view_sampling, view_index = _sampling_for(view_keys, "view", root)
    light_sampling, light_index = _sampling_for(light_keys, "light", root)
    if strict and (view_sampling.name != "ubo2003" or light_sampling.name != "ubo2003"):
        raise BTFFormatError(root, f"strict: expected the 81 UBO2003 views and lights, found "
                             f"{len(view_keys)} views x {len(light_keys)} lights")
    _check_missing_views(root, view_sampling, allow_subset)

    probe = read_linear_rgb(per_view[first_key][light_keys[0]])
    shape = (len(view_keys), len(light_keys)) + probe.shape
    meta = {"source": f"{layout}:{root}", "layout": layout, "path": str(root)}
    sink = ArraySink(shape, view_sampling, light_sampling, name=root.name, source=meta["source"], meta=meta,
                     out=out, overwrite=overwrite, dtype=dtype)
    try:
        for vi, vkey in enumerate(view_keys):
            for li, lkey in enumerate(light_keys):
                f = per_view[vkey][lkey]
                img = read_linear_rgb(f)
                if img.shape != probe.shape:
                    raise BTFFormatError(f, f"image size {img.shape[:2]} differs from {probe.shape[:2]} "
                                         f"of {per_view[first_key][light_keys[0]].name}")
                sink.data[view_index[vi], light_index[li]] = img
    except BaseException:
        sink.abort()
        raise
    return sink.finish()


def _integer_angles(sampling: Sampling, what: str, path) -> list[tuple[int, int]]:
    out = []
    for t, p in zip(sampling.theta, sampling.phi):
        ti, pi = int(round(t)), int(round(p)) % 360
        if abs(t - round(t)) > 1e-3 or abs(p - round(p)) > 1e-3 or not 0 <= ti <= 90:
            raise BTFFormatError(path, f"{what} direction theta={t:g}, phi={p:g} is not in integer degrees "
                                 "0..90 / 0..359, which the layout's 3-digit names require")
        out.append((ti, pi))
    if len(set(out)) != len(out):
        raise BTFFormatError(path, f"{what} directions collide after rounding to integer degrees")
    return out


def write_angle_folders(btf: BTF, path, name: Callable[[int, int, int, int, int], str], fmt: str,
                        overwrite: bool = False, bits: int = 8, quality: int = 95) -> Path:
    """Write ``btf`` as ``tvTTT_pvPPP/<name(index, tl, pl, tv, pv)>.<fmt>`` atomically.

    ``fmt``: ``png`` (8/16-bit sRGB), ``jpg`` (8-bit sRGB) or ``exr`` (linear float).  sRGB formats clip
    values to [0, 1].  A failure leaves no partial folder behind.
    """
    fmt = fmt.lower()
    if fmt not in ("png", "jpg", "exr"):
        raise ValueError(f"unknown image format {fmt!r} (png, jpg or exr)")
    views = _integer_angles(btf.view_sampling, "view", path)
    lights = _integer_angles(btf.light_sampling, "light", path)
    for v in range(btf.n_views):
        if not np.all(np.isfinite(np.asarray(btf.data[v], dtype=np.float32))):
            raise BTFFormatError(path, f"refusing to write non-finite values (view {v})")
    with atomic_folder(path, overwrite) as tmp:
        for vi, (tv, pv) in enumerate(views):
            folder = tmp / f"tv{tv:03d}_pv{pv:03d}"
            folder.mkdir()
            for li, (tl, pl) in enumerate(lights):
                target = folder / f"{name(vi * len(lights) + li, tl, pl, tv, pv)}.{fmt}"
                img = np.asarray(btf.data[vi, li], dtype=np.float32)
                if fmt == "exr":
                    write_exr(target, img)
                else:
                    write_srgb(target, img, bits=bits, quality=quality)
        write_marker(tmp, "angle-folders", name=btf.name)  # lets --force replace it later
    return Path(path)


def read_ubo2003(path, out=None, overwrite: bool = False, dtype="float32", strict: bool = False,
                 allow_subset: bool = False) -> BTF:
    """Read a UBO2003/ATRIUM folder into a :class:`BTF` ``[V, L, H, W, 3]`` linear float32.

    ``out``: optional path of a native BTF to stream into (for sets larger than RAM; returned memmapped).
    ``strict``: require all 81 x 81 UBO2003 directions (otherwise subsets and custom sets are accepted).
    ``allow_subset``: accept a capture with view folders missing (refused by default, see the module docstring).
    """
    return read_angle_folders(path, parse_name, "ubo2003", out=out, overwrite=overwrite, dtype=dtype,
                              strict=strict, allow_subset=allow_subset)


def write_ubo2003(btf: BTF, path, overwrite: bool = False, fmt: str = "png", quality: int = 95) -> Path:
    """Write ``btf`` in the real UBO2003 layout: 8-bit sRGB ``png`` (default, lossless) or ``jpg``.

    Values are clipped to [0, 1] and quantised to 8 bits (``round(255 * srgb_encode(x))``); the write is
    atomic (temporary sibling folder renamed at the end).  Angles must be integer degrees.
    """
    if fmt.lower() not in ("png", "jpg"):
        raise ValueError(f"UBO2003 images are png or jpg, not {fmt!r}")

    def name(index, tl, pl, tv, pv):
        return f"{index:05d} tl{tl:03d} pl{pl:03d} tv{tv:03d} pv{pv:03d}"

    return write_angle_folders(btf, path, name, fmt, overwrite=overwrite, bits=8, quality=quality)
