"""RTI captures: a folder of images plus a light-position list ``dirs.lp``.

An RTI capture is one surface reflectance field RF_v(x, l) (Meseth et al. 2003, section 3.1): a fixed
camera (one view, taken as theta = 0) and ``N`` light directions.  It is returned as a :class:`BTF` with
``data [1, L, H, W, 3]``, a one-direction view sampling and a ``from_vectors`` light sampling.

``.lp`` format: the first line holds the image count ``N``; then one line per image,
``<relative path> <lx> <ly> <lz>`` separated by white space.  Light vectors are in the image frame:
x to the right (+column), y up (towards row 0), z towards the camera -- the btfbench tangent frame.

Quirks handled (seen in the shared real captures, /work/shared/data/rti-*/SOURCE.txt):

* non-unit vectors (RealRTI item2, item9: |l| 0.946..0.989): normalised; the norm range goes to ``meta``;
* ``lz <= 0`` (item7: lz = -0.001): the image is dropped with an :class:`RTIWarning`;
* more lines than the header count (item12: header 47, 48 lines, the 48th naming a missing image): the
  header is honoured when its ``N`` lines are complete, the rest is reported with an :class:`RTIWarning`;
  fewer lines than the header is an error;
* blank lines, trailing spaces, CRLF line ends, no final newline: ignored;
* paths outside the capture folder (absolute POSIX paths, ``..`` components) are refused naming the line;
* paths with a sub-folder (``jpg/...`` in rti-loewenkopf64) or Windows back-slashes: resolved against
  the ``.lp`` file's folder; a listed path that does not exist falls back to its base name there, and
  if that is missing too a :class:`BTFFormatError` names it.

Images are 8-bit sRGB JPEG/PNG (exact sRGB decode to linear float32); an embedded ICC profile is not
interpreted (the captures here are sRGB) and EXIF orientation is ignored (the light vectors refer to
the stored pixel grid).  ``crop`` and ``downsample``/``max_size`` keep big captures small: the crop is
applied first, then an integer box average in linear space.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, from_vectors
from btfbench.data.errors import BTFFormatError
from btfbench.data.files import atomic_folder, check_readable
from btfbench.data.io.images import ArraySink, box_downsample, read_linear_rgb, write_srgb

__all__ = ["RTIWarning", "LightList", "read_lp", "read_rti", "write_rti", "find_lp", "VIEW_SAMPLING_NAME"]

VIEW_SAMPLING_NAME = "rti-view"


class RTIWarning(UserWarning):
    """A recoverable quirk of an RTI capture (dropped lights, ignored extra ``.lp`` lines)."""


class LightList:
    """The usable entries of an ``.lp`` file.

    ``files``: ``[L]`` resolved image paths; ``vectors``: ``[L, 3]`` unit light directions;
    ``dropped``: names skipped for ``lz <= 0``; ``extra``: names of lines beyond the header count;
    ``norm_range``: (min, max) of the listed vector lengths before normalisation.
    """

    def __init__(self, lp: Path, files, vectors, dropped, extra, norm_range, header_count):
        self.lp, self.files, self.vectors = lp, files, vectors
        self.dropped, self.extra, self.norm_range, self.header_count = dropped, extra, norm_range, header_count


def find_lp(path) -> Path:
    """The ``.lp`` file of an RTI folder (``dirs.lp``, else the only ``*.lp``), or ``path`` if it is one."""
    p = Path(path)
    if p.is_file():
        return p
    if (p / "dirs.lp").is_file():
        return p / "dirs.lp"
    lps = sorted(p.glob("*.lp"))
    if len(lps) == 1:
        return lps[0]
    if not lps:
        raise BTFFormatError(p, "no dirs.lp or other .lp light list in the folder")
    raise BTFFormatError(p, f"several .lp files and no dirs.lp: {[q.name for q in lps]}")


_DRIVE = re.compile(r"^[A-Za-z]:/")


def _outside(name: str) -> bool:
    """True for a listed path that leaves the capture folder: absolute (POSIX) or with a ``..`` component."""
    rel = name.replace("\\", "/")
    return rel.startswith("/") or ".." in rel.split("/")


def _resolve(lp: Path, name: str) -> Path | None:
    rel = name.replace("\\", "/")
    candidate = lp.parent / rel
    # A Windows drive path (C:/capture/img.jpg, written by the capture PC) is only ever looked up by its base name.
    if not _DRIVE.match(rel) and not _outside(name) and candidate.is_file():
        return candidate
    base = lp.parent / rel.rsplit("/", 1)[-1]
    return base if base.is_file() else None


def read_lp(path) -> LightList:
    """Parse and check an ``.lp`` light list (see the module docstring for the quirks handled)."""
    lp = find_lp(path)
    check_readable(lp, "a light list")
    try:
        text = lp.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise BTFFormatError(lp, f"unreadable: {exc}") from None
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    lines = [(no, ln) for no, ln in lines if ln]
    if not lines:
        raise BTFFormatError(lp, "empty light list")
    try:
        count = int(lines[0][1].split()[0])
    except ValueError:
        raise BTFFormatError(lp, f"line {lines[0][0]}: first line must be the image count, got "
                             f"{lines[0][1]!r}") from None
    if count <= 0:
        raise BTFFormatError(lp, f"image count {count} in the header")
    entries = []
    for no, ln in lines[1:]:
        parts = ln.rsplit(None, 3)
        try:
            vec = [float(x) for x in parts[1:]]
        except ValueError:
            vec = []
        if len(parts) != 4 or len(vec) != 3 or not all(math.isfinite(x) for x in vec):
            raise BTFFormatError(lp, f"line {no}: expected '<file> <lx> <ly> <lz>', got {ln!r}")
        if _outside(parts[0]):
            raise BTFFormatError(lp, f"line {no}: image path {parts[0]!r} lies outside the capture folder "
                                     f"{lp.parent} (absolute or with '..'; only files inside it are read)")
        entries.append((no, parts[0], np.array(vec)))
    if len(entries) < count:
        raise BTFFormatError(lp, f"header announces {count} images but only {len(entries)} lines follow")
    used, rest = entries[:count], entries[count:]
    extra = [name for _, name, _ in rest]
    if extra:
        missing = [name for name in extra if _resolve(lp, name) is None]
        warnings.warn(f"{lp}: header announces {count} images, {len(entries)} lines listed; ignoring the "
                      f"extra lines {extra}" + (f" (missing images: {missing})" if missing else ""),
                      RTIWarning, stacklevel=3)
    names = [name for _, name, _ in used]
    seen = set()
    for name in names:
        if name in seen:
            raise BTFFormatError(lp, f"image {name!r} listed twice")
        seen.add(name)
    norms = np.array([np.linalg.norm(v) for _, _, v in used])
    if np.any(norms < 1e-9):
        no = used[int(np.argmin(norms))][0]
        raise BTFFormatError(lp, f"line {no}: zero-length light vector")
    files, vectors, dropped = [], [], []
    for (no, name, vec), norm in zip(used, norms):
        if vec[2] <= 0:
            dropped.append(name)
            continue
        f = _resolve(lp, name)
        if f is None:
            raise BTFFormatError(lp.parent / name.replace("\\", "/"), f"listed in {lp.name} line {no} but missing")
        files.append(f)
        vectors.append(vec / norm)
    if dropped:
        warnings.warn(f"{lp}: dropped {len(dropped)} image(s) lit from at or below the horizon (lz <= 0): "
                      f"{dropped}", RTIWarning, stacklevel=3)
    if not files:
        raise BTFFormatError(lp, "no usable light (all have lz <= 0)")
    return LightList(lp, files, np.array(vectors), dropped, extra, (float(norms.min()), float(norms.max())), count)


def _crop(img: np.ndarray, crop, f: Path) -> np.ndarray:
    if crop is None:
        return img
    top, left, height, width = (int(c) for c in crop)
    if top < 0 or left < 0 or height <= 0 or width <= 0 or top + height > img.shape[0] or left + width > img.shape[1]:
        raise BTFFormatError(f, f"crop (top, left, height, width) = {tuple(crop)} outside the image "
                             f"{img.shape[0]}x{img.shape[1]}")
    return img[top:top + height, left:left + width]


def read_rti(path, max_size: int | None = None, downsample: int | None = None, crop=None, out=None,
             overwrite: bool = False, dtype="float32") -> BTF:
    """Read an RTI capture (folder with ``dirs.lp``, or the ``.lp`` file) as a one-view :class:`BTF`.

    ``crop``: ``(top, left, height, width)`` in source pixels, applied first.
    ``downsample``: integer box-average factor; ``max_size``: choose the smallest factor that brings the
    longer side down to at most ``max_size`` (the larger of the two factors is used when both are given).
    ``out``: stream into a native BTF at this path instead of RAM.
    Returns ``data [1, L, H, W, 3]`` linear float32, view sampling ``rti-view`` (theta = 0), light
    sampling ``rti:<capture>`` from the unit vectors in ``.lp`` order (dropped lights removed).
    Emits :class:`RTIWarning` for dropped lights and ignored lines.
    """
    lights = read_lp(path)
    raw = read_linear_rgb(lights.files[0])
    source_shape = raw.shape
    first = _crop(raw, crop, lights.files[0])
    factor = max(1, int(downsample or 1))
    if max_size is not None:
        if max_size <= 0:
            raise ValueError(f"max_size must be positive, got {max_size}")
        factor = max(factor, math.ceil(max(first.shape[:2]) / max_size))
    first = box_downsample(first, factor)
    capture = lights.lp.parent.name if lights.lp.name == "dirs.lp" else lights.lp.stem
    view_sampling = Sampling(name=VIEW_SAMPLING_NAME, theta=[0.0], phi=[0.0])
    light_sampling = from_vectors(lights.vectors, name=f"rti:{capture}")
    meta = {"source": f"rti:{lights.lp}", "layout": "rti", "path": str(lights.lp.parent),
            "lp": str(lights.lp), "header_count": lights.header_count, "dropped_lights": lights.dropped,
            "ignored_lines": lights.extra, "lp_norm_range": list(lights.norm_range),
            "images": [str(f.relative_to(lights.lp.parent)) for f in lights.files],
            "source_size": list(source_shape[:2]), "crop": None if crop is None else list(crop),
            "downsample": factor}
    shape = (1, len(lights.files)) + first.shape
    sink = ArraySink(shape, view_sampling, light_sampling, name=capture, source=meta["source"], meta=meta,
                     out=out, overwrite=overwrite, dtype=dtype)
    try:
        sink.data[0, 0] = first
        for li, f in enumerate(lights.files[1:], start=1):
            img = read_linear_rgb(f)
            if img.shape != source_shape:
                raise BTFFormatError(f, f"image size {img.shape[:2]} differs from {source_shape[:2]} "
                                     f"of {lights.files[0].name}")
            sink.data[0, li] = box_downsample(_crop(img, crop, f), factor)
    except BaseException:
        sink.abort()
        raise
    return sink.finish()


def write_rti(btf: BTF, path, view: int = 0, overwrite: bool = False, fmt: str = "jpg", quality: int = 95,
              subdir: str = "") -> Path:
    """Write reflectance field ``view`` of ``btf`` as an RTI folder (8-bit sRGB images + ``dirs.lp``).

    For tests and export; atomic.  ``subdir`` puts the images in a sub-folder (as rti-loewenkopf64 does).
    """
    with atomic_folder(path, overwrite) as tmp:
        folder = tmp / subdir if subdir else tmp
        folder.mkdir(parents=True, exist_ok=True)
        lines = [str(btf.n_lights)]
        for li, vec in enumerate(btf.light_sampling.vectors):
            rel = f"{subdir + '/' if subdir else ''}image{li:03d}.{fmt}"
            write_srgb(tmp / rel, np.asarray(btf.data[view, li], dtype=np.float32), quality=quality)
            lines.append(f"{rel} {vec[0]:.9f} {vec[1]:.9f} {vec[2]:.9f}")
        (tmp / "dirs.lp").write_text("\n".join(lines) + "\n")
    return Path(path)
