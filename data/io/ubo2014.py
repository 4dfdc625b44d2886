"""Bonn UBO2014 ``.btf`` files: the factorised DFMF / FMF formats, decoded lazily row by row.

The UBO2014 set (Weinmann, Gall, Klein 2014: carpet, fabric, felt, leather, stone, wallpaper, wood; 400 x 400
texels, 151 x 151 Dome 1 directions) is distributed as matrix factorisations of the BTF.  This module reads
them without ever building the dense tensor: :func:`read_ubo2014` returns a :class:`btfbench.data.container.BTF`
whose ``data`` is a :class:`UBO2014Array`; indexing it (``btf.data[v]``, ``btf.texels(y0, y1)``) decodes
just the requested views, lights and texel rows from the factor matrices.

**Format** (little-endian, no padding; read from Bonn's btflib ``read_ubo_dfmf.m``, ``read_ubo_fmf.m``,
``read_meta_data.m``, ``read_bidir_sampling.m``, ``read_common_header.m``, ``undecorrelate.m``,
``restore_dynamic_range.m``, ``fread_matrix.m``; our own code):

* signature: ``!DFMF08FCR`` (decorrelated full-matrix factorisation), ``!FMF12FCER``, ``!FMF06FCR``,
  ``!FMF06FC`` (full-matrix factorisation); the longest matching signature wins, as in btflib.
  ``!PVF06FC(R)`` (per-view factorisation) and ``!BDIF06R2!`` (uncompressed) are refused as not supported.
* meta block: u32 size (counted from its own first byte), u32 version, 3 x char[80] (measurement setup,
  image sensor, light source), f32 ppmm, f32[3] RGB scale (recorded, not applied, as btflib does);
  version > 1: u32 cosine flag; > 2: u32 length + XML; > 3: u32 channel count + per channel u32 length + name.
* sampling: u32 nV, then per view f32 theta, f32 phi (radians), u32 nL, nL x (f32 theta, f32 phi).
* u32 width, u32 height; after a signature ending in ``R``: u32 rotation count + that many 3 x 3 f32 matrices.
* DFMF: u32 max components, i32 colour model, f32[3] mean, f32[3 x 3] matrix (row-major); per channel:
  u8 scalar size (2 = IEEE half, 4 = float, 8 = double), u32 k, u32 rows, u32 cols, S[k] (unused),
  U[rows][k], SxV[cols][k] (row-major).  ``rows = nV * nL`` with ``row = v * nL + l``, ``cols = W * H`` with
  ``col = y * W + x``; channel value ``= sum_k U[row, k] * SxV[col, k]``, then the inverse colour model.
* FMF: after the common header, for ``!FMF12FCER`` a u8 header version: >= 1 adds u32 dynamic-range
  reduction (``value = exp(x) - 1e-5`` when non-zero), >= 2 adds u32, u32 and a half-float height map of that
  many texels (skipped), >= 3 is refused.  Then u32 k, u8 scalar size, u32 k, u32 rows, u32 cols, S, U, SxV
  with ``rows = 3 * nV * nL``, ``row = (v * nL + l) * 3 + c``.
* The transposed layout btflib also decodes (``rows = W * H``, "images stacked column-wise") is read too.

Colour models (DFMF; ``eps = 1e-5``, ``M_YUV`` and ``M_YCoCg`` as in btflib's ``undecorrelate.m``):
0 RGB, 1 YUV (``rgb = M_YUV yuv``), 3 PCA (``rgb = v M + mean``, ``M`` the stored matrix), 4 YCoCg,
9 Ylog_UV (``Y = exp(y) - eps``), 10 Ylog_Ulog_Vlog (also ``U = sign(u) eps exp(|u|)``),
11 Ylog_UdivY_VdivY (also ``U = u (Y + eps)``), 12 log RGB (``rgb = exp(x) - eps``).  Others (2 LAB,
5/6 spectral) are refused.

**btfbench's conventions** for the decoded values: linear RGB in R, G, B order (not BGR); no clamping (HDR
highlights above 1 are kept); row ``y = 0`` first, as btflib reads it (no vertical flip); values *include*
the light's ``cos(theta_l)``: when the file's cosine flag says the cosine is not multiplied in (flag 0, or a
version-1 meta block without the flag, which btflib also reads as "not included"), the decoded value is
multiplied by ``cos(theta_l)`` of the stored light direction.  Directions are the ones stored in the file;
they get the Dome 1 ring structure of :func:`btfbench.data.directions.ubo2014` when they lie within 2 degrees
of it, in its order (exactly the nominal ones: the named ``ubo2014`` sampling).  btfbench's container holds
one light set, so files whose views store different lights are refused.

Bad input (unknown or unsupported signature, truncated file, sizes that disagree with the header, trailing
bytes, unknown colour model, NaN/Inf in the factors) raises one :class:`BTFFormatError` naming the file;
header counts are checked against the file size before anything is allocated, and the factors are checked
for finiteness when the file is opened, before any decode.

``content_hash`` of such a BTF is the SHA-256 of the file's bytes and the component counts used (computed
when first asked for): cheap and stable, but not equal to the hash of the same values in a native store.
"""

from __future__ import annotations

import hashlib
import mmap
import os
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from btfbench.data.blas import one_blas_thread
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, from_vectors, sph_to_vec, ubo2014, vec_to_sph
from btfbench.data.errors import BTFFormatError
from btfbench.data.io.native import NativeWriter
from btfbench.data.io.sequential import BLOCK, aligned_array
from btfbench.data.lowrank import LinearFactors

__all__ = ["SIGNATURES", "COLOUR_MODELS", "DRR_EPS", "UBO2014Array", "Header", "Factors", "looks_like",
           "read_signature", "read_header", "read_ubo2014", "stream_to_native", "describe_header",
           "colour_forward", "colour_inverse", "M_YUV2RGB", "M_YCOCG2RGB"]

#: signature -> (format, has the FMF header-version byte); PVF / BDIF are recognised only to refuse them.
SIGNATURES: dict[bytes, tuple[str, bool]] = {
    b"!DFMF08FCR": ("DFMF", False),
    b"!FMF12FCER": ("FMF", True),
    b"!FMF06FCR": ("FMF", False),
    b"!FMF06FC": ("FMF", False),
    b"!PVF06FCR": ("PVF", False),
    b"!PVF06FC": ("PVF", False),
    b"!BDIF06R2!": ("BDIF", False),
}
_MAX_SIGNATURE = max(len(s) for s in SIGNATURES)

#: DFMF colour model id -> name (the ones this reader decodes).
COLOUR_MODELS: dict[int, str] = {0: "RGB", 1: "YUV", 3: "PCA", 4: "YCoCg", 9: "Ylog_UV", 10: "Ylog_Ulog_Vlog",
                                 11: "Ylog_UdivY_VdivY", 12: "logRGB"}
_KNOWN_UNSUPPORTED = {2: "LAB", 5: "SPECTRAL", 6: "SPECTRAL_LINEAR"}

#: eps of the logarithmic colour models and of the FMF dynamic-range reduction (hard-coded in btflib).
DRR_EPS = 1e-5

#: ``rgb = M_YUV2RGB @ yuv`` (btflib ``undecorrelate.m``).
M_YUV2RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
#: ``rgb = M_YCOCG2RGB @ (Y, Co, Cg)``.
M_YCOCG2RGB = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]])

_SCALARS = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
_META_FIXED = 4 + 4 + 3 * 80 + 4 + 12


def looks_like(path) -> bool:
    """True for a file that starts with one of the UBO2014 signatures (supported or not)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_MAX_SIGNATURE)
    except OSError:
        return False
    return any(head.startswith(s) for s in SIGNATURES)


def read_signature(path) -> list[bytes]:
    """The signatures the file starts with, longest first (``!FMF06FC`` is a prefix of ``!FMF06FCR``)."""
    with open(path, "rb") as fh:
        head = fh.read(_MAX_SIGNATURE)
    return sorted((s for s in SIGNATURES if head.startswith(s)), key=len, reverse=True)


@dataclass
class Factors:
    """One factorised matrix ``value[row, col] = sum_k rows_k[row, k] * cols_k[col, k]`` (memmaps, file order).

    ``direction`` ``[n_dir, k_file]`` is indexed by the direction row (``v * nL + l``, times 3 plus the channel
    for FMF), ``texel`` ``[W * H, k_file]`` by ``y * W + x``: U and SxV, or SxV and U in the transposed layout.
    """

    direction: np.ndarray
    texel: np.ndarray
    singular: np.ndarray
    scalar_size: int
    k_file: int
    k: int
    transposed: bool = False


@dataclass
class Header:
    """Everything in a UBO2014 file but the factor values."""

    path: Path
    signature: str
    format: str
    meta_version: int
    measurement_setup: str
    image_sensor: str
    light_source: str
    ppmm: float
    rgb_scale: tuple
    cosine_flag: bool | None
    xml: str
    channel_names: list
    view_angles: np.ndarray  # [V, 2] theta, phi radians
    light_angles: np.ndarray  # [L, 2] (the first view's; all views must agree)
    width: int
    height: int
    rotations: np.ndarray
    colour_model: int = 0
    colour_mean: np.ndarray = field(default_factory=lambda: np.zeros(3))
    colour_matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    max_components: int = 0
    fmf_header_version: int | None = None
    dynamic_range_reduction: int = 0
    height_map_shape: tuple | None = None
    factors: list = field(default_factory=list)  # [Factors] (3 for DFMF, 1 for FMF)
    file_size: int = 0


class _Cursor:
    """Sequential little-endian reads with every length checked against the file size first."""

    def __init__(self, path: Path, fh, size: int, pos: int):
        self.path, self.fh, self.size, self.pos = path, fh, size, pos

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.size:
            raise BTFFormatError(self.path, f"truncated file: {what} needs {n} bytes at offset {self.pos}, "
                                 f"the file has {self.size - self.pos} left")

    def read(self, n: int, what: str) -> bytes:
        self.need(n, what)
        self.fh.seek(self.pos)
        b = self.fh.read(n)
        if len(b) != n:
            raise BTFFormatError(self.path, f"truncated file while reading {what}")
        self.pos += n
        return b

    def unpack(self, fmt: str, what: str):
        return struct.unpack("<" + fmt, self.read(struct.calcsize("<" + fmt), what))

    def u8(self, what): return self.unpack("B", what)[0]
    def u32(self, what): return self.unpack("I", what)[0]
    def i32(self, what): return self.unpack("i", what)[0]

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        b = self.read(int(count) * np.dtype(dtype).itemsize, what)
        return np.frombuffer(b, dtype=dtype).copy()

    def memmap(self, dtype: np.dtype, shape: tuple, what: str) -> np.ndarray:
        n = int(np.prod(shape)) * dtype.itemsize
        self.need(n, what)
        if n == 0:
            arr = np.zeros(shape, dtype)
        else:
            arr = np.memmap(self.path, dtype=dtype, mode="r", offset=self.pos, shape=shape)
        self.pos += n
        return arr


def _text(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("latin-1").strip()


def _parse_common(cur: _Cursor, sig: bytes) -> dict:
    start = cur.pos
    size = cur.u32("meta block size")
    version = cur.u32("meta block version")
    if size < _META_FIXED:
        raise BTFFormatError(cur.path, f"meta block size {size} is smaller than its fixed part ({_META_FIXED} bytes)")
    cur.need(size - 8, "meta block")
    out = {"meta_version": version}
    out["measurement_setup"] = _text(cur.read(80, "measurement setup"))
    out["image_sensor"] = _text(cur.read(80, "image sensor"))
    out["light_source"] = _text(cur.read(80, "light source"))
    out["ppmm"] = float(cur.unpack("f", "ppmm")[0])
    out["rgb_scale"] = tuple(float(v) for v in cur.unpack("3f", "RGB scale"))
    out["cosine_flag"] = bool(cur.u32("cosine flag")) if version > 1 else None
    out["xml"] = ""
    if version > 2:
        n = cur.u32("XML length")
        out["xml"] = cur.read(n, "XML").decode("utf-8", "replace")
    names = ["R", "G", "B"]
    if version > 3:
        nc = cur.u32("channel count")
        cur.need(4 * nc, "channel names")
        names = [_text(cur.read(cur.u32("channel name length"), "channel name")) for _ in range(nc)]
    out["channel_names"] = names
    if cur.pos - start != size:
        raise BTFFormatError(cur.path, f"meta block says {size} bytes but its fields take {cur.pos - start}")
    n_views = cur.u32("view count")
    cur.need(12 * n_views, f"{n_views} views")
    views, lights = np.zeros((n_views, 2)), None
    for v in range(n_views):
        views[v] = cur.unpack("2f", "view direction")
        nl = cur.u32("light count")
        la = cur.array("<f4", 2 * nl, f"{nl} light directions of view {v}").reshape(nl, 2).astype(np.float64)
        if lights is None:
            lights = la
        elif la.shape != lights.shape:
            raise BTFFormatError(cur.path, f"view {v} has {nl} lights, view 0 has {len(lights)}: per-view light "
                                 "sets are not supported (btfbench's BTF holds one light set)")
        elif not np.allclose(la, lights, atol=1e-4):
            raise BTFFormatError(cur.path, f"view {v} stores other light directions than view 0: per-view light "
                                 "sets are not supported (btfbench's BTF holds one light set)")
    if n_views == 0 or lights is None or len(lights) == 0:
        raise BTFFormatError(cur.path, "no view or no light directions")
    if not (np.isfinite(views).all() and np.isfinite(lights).all()):
        raise BTFFormatError(cur.path, "non-finite direction angles")
    out["view_angles"], out["light_angles"] = views, lights
    out["width"] = cur.u32("width")
    out["height"] = cur.u32("height")
    if out["width"] == 0 or out["height"] == 0:
        raise BTFFormatError(cur.path, f"empty texture {out['width']} x {out['height']}")
    rotations = np.zeros((0, 3, 3), np.float32)
    if sig.endswith(b"R"):
        n = cur.u32("rotation count")
        rotations = cur.array("<f4", 9 * n, f"{n} rotation matrices").reshape(n, 3, 3)
    out["rotations"] = rotations
    return out


def _parse_matrices(cur: _Cursor, n_dir: int, n_tex: int, what: str, components: int | None,
                    scalar_size: int | None = None) -> Factors:
    if scalar_size is None:
        scalar_size = cur.u8(f"{what} scalar size")
    if scalar_size not in _SCALARS:
        raise BTFFormatError(cur.path, f"{what}: scalar size {scalar_size} (expected 2 = half, 4 = float, 8 = double)")
    dt = _SCALARS[scalar_size]
    k, rows, cols = cur.unpack("3I", f"{what} dimensions")
    if k == 0:
        raise BTFFormatError(cur.path, f"{what}: zero components")
    if (rows, cols) == (n_dir, n_tex):
        transposed = False
    elif (rows, cols) == (n_tex, n_dir):
        transposed = True
    else:
        raise BTFFormatError(cur.path, f"{what}: matrix is {rows} x {cols}, the header implies {n_dir} x {n_tex} "
                             "(directions x texels)")
    cur.need((k + rows * k + cols * k) * scalar_size, f"{what} factors ({k} components, {rows} x {cols})")
    s = cur.memmap(dt, (k,), f"{what} S")
    u = cur.memmap(dt, (rows, k), f"{what} U")
    sxv = cur.memmap(dt, (cols, k), f"{what} SxV")
    used = k if components is None else max(1, min(int(components), k))
    d, t = (sxv, u) if transposed else (u, sxv)
    return Factors(direction=d, texel=t, singular=s, scalar_size=scalar_size, k_file=k, k=used, transposed=transposed)


def _check_finite(path: Path, f: Factors, what: str, block_bytes: int = 32 << 20) -> None:
    for name, arr in (("S", f.singular), ("U", f.texel if f.transposed else f.direction),
                      ("SxV", f.direction if f.transposed else f.texel)):
        flat = arr.reshape(-1)
        step = max(1, block_bytes // arr.dtype.itemsize)
        for i in range(0, flat.shape[0], step):
            if not np.isfinite(flat[i:i + step]).all():
                raise BTFFormatError(path, f"{what} {name} holds NaN or Inf values")


def read_header(path, components: int | None = None, check_values: bool = True) -> Header:
    """Parse and check a UBO2014 file (all sizes, trailing bytes, finiteness); the factors stay memmapped.

    ``components``: use at most this many components per channel (truncation; ``None``: all in the file).
    """
    p = Path(path)
    if components is not None and int(components) < 1:
        raise ValueError(f"components must be >= 1, got {components}")
    try:
        size = os.path.getsize(p)
        sigs = read_signature(p)
    except OSError as exc:
        raise BTFFormatError(p, f"cannot read: {exc.strerror or exc}") from None
    if not sigs:
        raise BTFFormatError(p, "not a UBO2014 BTF file (no known signature such as !DFMF08FCR or !FMF12FCER)")
    fmt = SIGNATURES[sigs[0]][0]
    if fmt in ("PVF", "BDIF"):
        raise BTFFormatError(p, f"signature {sigs[0].decode()} ({fmt}) is not supported; "
                             "only DFMF (!DFMF08FCR) and FMF (!FMF12FCER, !FMF06FCR, !FMF06FC) files are read")
    first_error = None
    with open(p, "rb") as fh:
        for sig in sigs:  # longest first; a shorter prefix only if the longer one does not parse
            try:
                return _parse(p, fh, size, sig, components, check_values)
            except BTFFormatError as exc:
                first_error = first_error or exc
    raise first_error


def _parse(p: Path, fh, size: int, sig: bytes, components, check_values) -> Header:
    fmt, has_version_byte = SIGNATURES[sig]
    cur = _Cursor(p, fh, size, len(sig))
    common = _parse_common(cur, sig)
    n_channels = len(common["channel_names"])
    if n_channels != 3:
        raise BTFFormatError(p, f"{n_channels} colour channels: only RGB (3 channel) files are supported")
    nv, nl = len(common["view_angles"]), len(common["light_angles"])
    n_tex = common["width"] * common["height"]
    hdr = Header(path=p, signature=sig.decode(), format=fmt, file_size=size, **common)
    if fmt == "DFMF":
        hdr.max_components = cur.u32("max components")
        hdr.colour_model = cur.i32("colour model")
        if hdr.colour_model not in COLOUR_MODELS:
            known = _KNOWN_UNSUPPORTED.get(hdr.colour_model)
            problem = f"colour model {hdr.colour_model} ({known}) is not supported" if known else \
                f"unknown colour model {hdr.colour_model}"
            raise BTFFormatError(p, f"{problem}; supported: " + ", ".join(f"{k} {v}" for k, v in COLOUR_MODELS.items()))
        hdr.colour_mean = cur.array("<f4", 3, "colour mean").astype(np.float64)
        hdr.colour_matrix = cur.array("<f4", 9, "colour matrix").reshape(3, 3).astype(np.float64)
        if not (np.isfinite(hdr.colour_mean).all() and np.isfinite(hdr.colour_matrix).all()):
            raise BTFFormatError(p, "colour mean or matrix holds NaN or Inf values")
        for c in range(3):
            hdr.factors.append(_parse_matrices(cur, nv * nl, n_tex, f"channel {c}", components))
    else:
        if has_version_byte:
            hdr.fmf_header_version = cur.u8("FMF header version")
            if hdr.fmf_header_version >= 3:
                raise BTFFormatError(p, f"FMF header version {hdr.fmf_header_version} is not supported (0..2)")
            if hdr.fmf_header_version >= 1:
                hdr.dynamic_range_reduction = cur.u32("dynamic range reduction")
            if hdr.fmf_header_version >= 2:
                hw = cur.unpack("2I", "height map size")
                hdr.height_map_shape = tuple(int(v) for v in hw)
                cur.read(2 * hw[0] * hw[1], f"{hw[0]} x {hw[1]} height map") if hw[0] * hw[1] else None
        hdr.max_components = cur.u32("component count")
        scalar_size = cur.u8("scalar size")
        hdr.factors.append(_parse_matrices(cur, 3 * nv * nl, n_tex, "FMF", components, scalar_size))
    if cur.pos != size:
        raise BTFFormatError(p, f"{size - cur.pos} trailing bytes after the last factor matrix (ends at {cur.pos})")
    if check_values:
        for i, f in enumerate(hdr.factors):
            _check_finite(p, f, f"channel {i}" if fmt == "DFMF" else "FMF", )
    return hdr


# --- colour models --------------------------------------------------------------------------------------
def colour_inverse(values: np.ndarray, model: int, mean=None, matrix=None, eps: float = DRR_EPS) -> np.ndarray:
    """Decorrelated channels ``[..., 3]`` -> linear RGB ``[..., 3]`` (btflib's ``undecorrelate``), a new array."""
    x = np.array(values, dtype=np.result_type(values.dtype, np.float32), copy=True)
    if model == 0:
        return x
    if model == 12:
        return np.exp(x) - x.dtype.type(eps)
    if model == 3:
        m = np.asarray(matrix, dtype=x.dtype)
        return x @ m + np.asarray(mean, dtype=x.dtype)
    if model == 4:
        return x @ M_YCOCG2RGB.T.astype(x.dtype)
    if model in (9, 10, 11):
        y = np.exp(x[..., 0]) - x.dtype.type(eps)
        x[..., 0] = y
        if model == 10:
            x[..., 1:] = np.sign(x[..., 1:]) * np.exp(np.abs(x[..., 1:]) + np.log(x.dtype.type(eps)))
        elif model == 11:
            x[..., 1:] *= (y + x.dtype.type(eps))[..., None]
    elif model != 1:
        raise ValueError(f"unknown colour model {model}")
    return x @ M_YUV2RGB.T.astype(x.dtype)


def colour_forward(rgb: np.ndarray, model: int, mean=None, matrix=None, eps: float = DRR_EPS) -> np.ndarray:
    """Linear RGB ``[..., 3]`` -> the model's channels (the inverse of :func:`colour_inverse`; for writers).

    Log models need ``Y + eps > 0`` (``rgb + eps > 0`` for 12); model 10 stores ``|U| < eps`` as ``|u| = 0``.
    """
    x = np.asarray(rgb, dtype=np.float64)
    if model == 0:
        return x.copy()
    if model == 12:
        return np.log(x + eps)
    if model == 3:
        return (x - np.asarray(mean, float)) @ np.linalg.inv(np.asarray(matrix, float))
    if model == 4:
        return x @ np.linalg.inv(M_YCOCG2RGB).T
    yuv = x @ np.linalg.inv(M_YUV2RGB).T
    if model == 1:
        return yuv
    y = yuv[..., 0].copy()
    yuv[..., 0] = np.log(y + eps)
    if model == 10:
        yuv[..., 1:] = np.sign(yuv[..., 1:]) * np.maximum(np.log(np.maximum(np.abs(yuv[..., 1:]), 1e-300) / eps), 0.0)
    elif model == 11:
        yuv[..., 1:] /= (y + eps)[..., None]
    elif model != 9:
        raise ValueError(f"unknown colour model {model}")
    return yuv


# --- the lazy array -------------------------------------------------------------------------------------
def _axis_index(key, n: int, axis: int) -> np.ndarray:
    if isinstance(key, (int, np.integer)):
        if not -n <= key < n:
            raise IndexError(f"index {key} is out of bounds for axis {axis} with size {n}")
        return np.array([key % n])
    idx = np.arange(n)[key]
    return np.atleast_1d(idx)


def _take(arr: np.ndarray, idx: np.ndarray, k: int, dtype) -> np.ndarray:
    """``arr[idx, :k]`` as ``dtype``, reading a contiguous slice when ``idx`` is a run."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size and np.all(np.diff(idx) == 1):
        out = arr[int(idx[0]):int(idx[-1]) + 1, :k]
    else:
        out = arr[idx, :k]
    return np.asarray(out, dtype=dtype)


#: DFMF colour models whose inverse is linear (affine for PCA): the decode is one matrix product.
_LINEAR_MODELS = (0, 1, 3, 4)
#: Temporaries of a non-linear decode are bounded by about this many bytes per block of rows.
_DECODE_BLOCK_BYTES = 64 << 20


def _planes_nonlinear(planes: np.ndarray, model: int, eps) -> None:
    """In place on channel planes ``[3, ...]``: the element-wise steps of :func:`colour_inverse` for the
    logarithmic models (9, 10, 11, 12), before its colour matrix."""
    if model == 12:
        np.exp(planes, out=planes)
        planes -= eps
        return
    y = planes[0]
    np.exp(y, out=y)
    y -= eps
    if model == 10:
        uv = planes[1:]
        sign = np.sign(uv)
        np.abs(uv, out=uv)
        uv += np.log(eps)
        np.exp(uv, out=uv)
        uv *= sign
    elif model == 11:
        planes[1:] *= (y + eps)[None]


class UBO2014Array:
    """A read-only ``[V, L, H, W, 3]`` float32 array-like over a UBO2014 file, decoded on indexing.

    ``a[key]`` takes any numpy basic/advanced index over the five axes (ints, slices, index or boolean arrays,
    ``...``) with numpy's semantics and decodes only the outer block of views x lights x rows x columns the key
    touches (:meth:`decode`: for a linear decode one product of the factors with the colour matrix and the light
    cosine folded in, else the channel products with the inverse colour model, the dynamic-range restoration and
    the cosine applied in place).  ``np.asarray(a)`` decodes everything (use on small files only).  Linearly
    decoded files also expose their factors (:meth:`linear_factors`), from which ``pca`` and ``raw`` fit without
    decoding (:mod:`btfbench.models.factor_fits`).
    """

    ndim = 5
    dtype = np.dtype(np.float32)

    def __init__(self, header: Header, cache_bytes: int = 1 << 30):
        self.header = header
        h = header
        self.shape = (len(h.view_angles), len(h.light_angles), h.height, h.width, 3)
        self.size = int(np.prod(self.shape))
        self._work = np.float64 if any(f.scalar_size == 8 for f in h.factors) else np.float32
        self.cosine_applied = not bool(h.cosine_flag)
        self._cos = np.cos(h.light_angles[:, 0]).astype(self._work)
        self._cache_bytes = cache_bytes
        self._cache: dict = {}
        self._hash: str | None = None

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def nbytes(self) -> int:
        return self.size * 4

    def __repr__(self) -> str:
        return f"UBO2014Array({self.header.path.name!r}, shape={self.shape}, {self.header.format})"

    def _factor(self, i: int, which: str) -> np.ndarray:
        """Whole factor matrix ``which`` (``direction``/``texel``) of factorisation ``i`` as the working dtype,
        cached while the cached total stays under ``cache_bytes``; else the memmap itself."""
        key = (i, which)
        if key in self._cache:
            return self._cache[key]
        f = self.header.factors[i]
        arr = getattr(f, which)
        nbytes = arr.shape[0] * f.k * np.dtype(self._work).itemsize
        if sum(a.nbytes for a in self._cache.values()) + nbytes <= self._cache_bytes:
            dense = np.ascontiguousarray(arr[:, :f.k], dtype=self._work)
            self._cache[key] = dense
            return dense
        return arr

    # --- fast decode ------------------------------------------------------------------------------------
    @property
    def linear(self) -> bool:
        """True when the decoded values are linear in the factor values (see :meth:`linear_factors`)."""
        h = self.header
        if h.format == "DFMF":
            return h.colour_model in _LINEAR_MODELS
        return not h.dynamic_range_reduction

    def _mix_matrix(self) -> tuple:
        """``rgb = channels @ M + offset`` of the (linear part of the) inverse colour model: ``(M [3, 3], offset)``."""
        h = self.header
        m = h.colour_model if h.format == "DFMF" else 0
        if m == 3:
            return np.asarray(h.colour_matrix, np.float64), np.asarray(h.colour_mean, np.float64)
        if m == 4:
            return M_YCOCG2RGB.T.copy(), None
        if m in (1, 9, 10, 11):
            return M_YUV2RGB.T.copy(), None
        return np.eye(3), None

    def _direction_rows(self, rows: np.ndarray) -> np.ndarray:
        """``[r, K]`` direction factor rows of the linear form (cosine folded in; the constant column last)."""
        h = self.header
        if h.format == "DFMF":
            parts = [_take(self._factor(c, "direction"), rows, f.k, self._work) for c, f in enumerate(h.factors)]
        else:
            f = h.factors[0]
            parts = [_take(self._factor(0, "direction"), rows * 3 + c, f.k, self._work) for c in range(3)]
        if self._mix_matrix()[1] is not None:
            parts.append(np.ones((rows.size, 1), self._work))
        d = np.concatenate(parts, axis=1)
        if self.cosine_applied:
            d *= self._cos[rows % self.shape[1]][:, None]
        return d

    def _texel_cols(self, cols: np.ndarray | None) -> np.ndarray:
        """``[c, K]`` texel factor rows of the linear form (``cols`` None: all texels)."""
        h = self.header
        if cols is None:
            cols = np.arange(self.shape[2] * self.shape[3])
        if h.format == "DFMF":
            parts = [_take(self._factor(c, "texel"), cols, f.k, self._work) for c, f in enumerate(h.factors)]
        else:
            parts = [_take(self._factor(0, "texel"), cols, h.factors[0].k, self._work)] * 3
        if self._mix_matrix()[1] is not None:
            parts.append(np.ones((cols.size, 1), self._work))
        return np.concatenate(parts, axis=1)

    def _mix_rows(self) -> np.ndarray:
        """``mix [K, 3]`` of the linear form: row j of channel c's block is row c of the colour matrix."""
        h = self.header
        m, offset = self._mix_matrix()
        ks = [f.k for f in h.factors] if h.format == "DFMF" else [h.factors[0].k] * 3
        rows = [np.repeat(m[c][None, :], k, axis=0) for c, k in enumerate(ks)]  # FMF: m is the identity
        if offset is not None:
            rows.append(offset[None, :])
        return np.concatenate(rows, axis=0)

    def linear_factors(self):
        """:class:`btfbench.data.lowrank.LinearFactors` of this file when its decode is linear (DFMF with colour
        model RGB, YUV, PCA or YCoCg; FMF without dynamic-range reduction), else None."""
        if not self.linear:
            return None
        return LinearFactors(shape=self.shape, mix=self._mix_rows(), direction=self._direction_rows,
                             texel=self._texel_cols, dtype=np.dtype(self._work))

    def value_bound(self) -> float:
        """An upper bound of ``|value|`` over the whole array for a linear file (``inf`` for others):
        ``max_r sum_j |direction[r, j]| max_x |texel[x, j]| max_ch |mix[j, ch]|``.  Below the float32 range,
        no decoded value can overflow, so a finiteness pass over the decoded values finds nothing (the factors
        themselves are checked finite when the file is opened)."""
        if not self.linear:
            return float("inf")
        d = np.abs(self._direction_rows(np.arange(self.shape[0] * self.shape[1])).astype(np.float64))
        t = np.abs(self._texel_cols(None)).max(axis=0).astype(np.float64)
        bound = float((d @ (t * np.abs(self._mix_rows()).max(axis=1))).max())
        return bound * (1.0 + 1e-3)  # the products' own rounding

    def _rgb_texels(self, cols: np.ndarray) -> np.ndarray:
        """``B [K, c * 3]``, ``B[j, x * 3 + ch] = mix[j, ch] * texel[x, j]``: one product ``direction @ B`` decodes
        rows x texels x channels in the stored layout.  Cached for all texels while it fits the cache budget."""
        n_tex = self.shape[2] * self.shape[3]
        whole = cols.size == n_tex and bool(np.array_equal(cols, np.arange(n_tex)))
        if whole and ("rgb_texels",) in self._cache:
            return self._cache[("rgb_texels",)]
        t = self._texel_cols(cols)  # [c, K]
        mix = self._mix_rows().astype(self._work)
        b = np.empty((t.shape[1], cols.size, 3), self._work)
        np.multiply(t.T[:, :, None], mix[:, None, :], out=b)
        b = b.reshape(t.shape[1], cols.size * 3)
        if whole and sum(a.nbytes for a in self._cache.values()) + b.nbytes <= self._cache_bytes:
            self._cache[("rgb_texels",)] = b
        return b

    def _decode_nonlinear(self, rows: np.ndarray, cols: np.ndarray, out: np.ndarray) -> None:
        """``out [r, c * 3]`` for a file with a logarithmic colour model or dynamic-range reduction: per block of
        rows, the channel products as planes, the element-wise ``exp`` steps in place, then the colour matrix and
        the cosine (the operations of :meth:`decode_reference` in its order, on bounded temporaries)."""
        h = self.header
        r, c = rows.size, cols.size
        m, _ = self._mix_matrix()
        m = m.astype(self._work)
        eps = self._work(DRR_EPS)
        step = max(1, _DECODE_BLOCK_BYTES // max(1, 3 * c * np.dtype(self._work).itemsize))
        if h.format == "DFMF":
            texels = [_take(self._factor(ch, "texel"), cols, f.k, self._work).T for ch, f in enumerate(h.factors)]
        else:
            texels = _take(self._factor(0, "texel"), cols, h.factors[0].k, self._work).T
        for i in range(0, r, step):
            blk = rows[i:i + step]
            b = blk.size
            if h.format == "DFMF":
                planes = np.empty((3, b, c), self._work)
                for ch, f in enumerate(h.factors):
                    np.matmul(_take(self._factor(ch, "direction"), blk, f.k, self._work), texels[ch], out=planes[ch])
                _planes_nonlinear(planes, h.colour_model, eps)
                vals = (planes.reshape(3, b * c).T @ m).reshape(b, c * 3)
            else:
                rows3 = (blk[:, None] * 3 + np.arange(3)[None, :]).reshape(-1)
                p = _take(self._factor(0, "direction"), rows3, h.factors[0].k, self._work) @ texels  # [b * 3, c]
                if h.dynamic_range_reduction:
                    np.exp(p, out=p)
                    p -= eps
                vals = np.ascontiguousarray(p.reshape(b, 3, c).transpose(0, 2, 1)).reshape(b, c * 3)
            if self.cosine_applied:
                vals *= self._cos[blk % self.shape[1]][:, None]
            out[i:i + b] = vals

    def decode(self, views, lights, ys, xs, out: np.ndarray | None = None) -> np.ndarray:
        """The outer block ``[len(views), len(lights), len(ys), len(xs), 3]`` float32 (index arrays).

        Linear files (:attr:`linear`): one matrix product ``direction @ B`` (:meth:`_rgb_texels`: the colour
        matrix and the cosine folded into the factors) written straight into ``out``; others
        :meth:`_decode_nonlinear`.  ``out``: optional C-contiguous float32 array of the block's shape (e.g. a
        memory-mapped view of a store) to decode into.  Equal to :meth:`decode_reference` up to float32 rounding
        (the sums run in another order).
        """
        views, lights, ys, xs = (np.asarray(a, dtype=np.int64).reshape(-1) for a in (views, lights, ys, xs))
        shape = (views.size, lights.size, ys.size, xs.size, 3)
        if out is None:
            out = np.empty(shape, np.float32)
        elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"decode: out must be a C-contiguous float32 array of shape {shape}, got "
                             f"{out.dtype} {out.shape}")
        nl, w = self.shape[1], self.shape[3]
        rows = (views[:, None] * nl + lights[None, :]).reshape(-1)
        cols = (ys[:, None] * w + xs[None, :]).reshape(-1)
        r, c = rows.size, cols.size
        if r == 0 or c == 0:
            return out
        flat = out.reshape(r, c * 3)
        if not self.linear:
            self._decode_nonlinear(rows, cols, flat)
            return out
        d = self._direction_rows(rows)
        b = self._rgb_texels(cols)
        if self._work == np.float32:
            np.matmul(d, b, out=flat)
        else:
            step = max(1, _DECODE_BLOCK_BYTES // max(1, c * 3 * 8))
            for i in range(0, r, step):
                flat[i:i + step] = d[i:i + step] @ b
        return out

    def decode_reference(self, views, lights, ys, xs) -> np.ndarray:
        """The outer block as :meth:`decode` gives it, computed step by step as btflib does (channel products,
        then the inverse colour model, the dynamic-range restoration and the cosine, each on the whole block):
        the reference the fast :meth:`decode` is tested and benchmarked against."""
        h = self.header
        views, lights, ys, xs = (np.asarray(a, dtype=np.int64).reshape(-1) for a in (views, lights, ys, xs))
        nl, w = self.shape[1], self.shape[3]
        rows = (views[:, None] * nl + lights[None, :]).reshape(-1)
        cols = (ys[:, None] * w + xs[None, :]).reshape(-1)
        r, c = rows.size, cols.size
        if r == 0 or c == 0:
            return np.zeros((views.size, lights.size, ys.size, xs.size, 3), np.float32)
        if h.format == "DFMF":
            vals = np.empty((r, c, 3), self._work)
            for ch, f in enumerate(h.factors):
                d = _take(self._factor(ch, "direction"), rows, f.k, self._work)
                t = _take(self._factor(ch, "texel"), cols, f.k, self._work)
                vals[..., ch] = d @ t.T
        else:
            f = h.factors[0]
            rows3 = (rows[:, None] * 3 + np.arange(3)[None, :]).reshape(-1)
            d = _take(self._factor(0, "direction"), rows3, f.k, self._work)
            t = _take(self._factor(0, "texel"), cols, f.k, self._work)
            vals = (d @ t.T).reshape(r, 3, c).transpose(0, 2, 1)
        if h.format == "DFMF" and h.colour_model != 0:
            vals = colour_inverse(vals, h.colour_model, h.colour_mean, h.colour_matrix)
        if h.dynamic_range_reduction:
            vals = np.exp(vals) - self._work(DRR_EPS)
        vals = vals.reshape(views.size, lights.size, ys.size, xs.size, 3)
        if self.cosine_applied:
            vals = vals * self._cos[lights][None, :, None, None, None]
        return np.asarray(vals, dtype=np.float32)

    def __getitem__(self, key) -> np.ndarray:
        if not isinstance(key, tuple):
            key = (key,)
        if any(k is None for k in key):
            raise IndexError("np.newaxis is not supported by UBO2014Array")
        if any(k is Ellipsis for k in key):
            i = next(j for j, k in enumerate(key) if k is Ellipsis)
            key = key[:i] + (slice(None),) * (self.ndim - len(key) + 1) + key[i + 1:]
        if len(key) > self.ndim:
            raise IndexError(f"too many indices: {len(key)} for a 5-dimensional array")
        key = key + (slice(None),) * (self.ndim - len(key))
        needed, local = [], []
        for axis, (k, n) in enumerate(zip(key[:4], self.shape[:4])):
            if isinstance(k, np.ndarray) and k.dtype == bool:
                k = np.flatnonzero(k)
            elif isinstance(k, list):
                k = np.asarray(k)
            idx = _axis_index(k, n, axis)
            uniq = np.unique(idx)
            needed.append(uniq)
            if isinstance(k, (int, np.integer)):
                local.append(0)
            elif isinstance(k, slice):
                step = k.step if k.step is not None else 1
                local.append(slice(None) if step > 0 else slice(None, None, -1))
            else:
                local.append(np.searchsorted(uniq, np.asarray(k) % n))
        block = self.decode(*needed)
        return block[tuple(local) + (key[4],)]

    def __array__(self, dtype=None, copy=None):
        out = self[...]
        return out if dtype is None else out.astype(dtype, copy=False)

    def content_hash(self) -> str:
        """SHA-256 of the file's bytes and the component counts used (see the module docstring)."""
        if self._hash is None:
            hsh = hashlib.sha256(b"ubo2014-file-v1")
            hsh.update(repr([f.k for f in self.header.factors]).encode())
            with open(self.header.path, "rb") as fh:
                for block in iter(lambda: fh.read(16 << 20), b""):
                    hsh.update(block)
            self._hash = "sha256:" + hsh.hexdigest()
        return self._hash


# --- directions -----------------------------------------------------------------------------------------
def _sampling(angles: np.ndarray, what: str) -> Sampling:
    vectors = sph_to_vec(np.rad2deg(angles[:, 0]), np.rad2deg(angles[:, 1]))
    dome = ubo2014()
    if len(vectors) == len(dome):
        ang = np.rad2deg(np.arccos(np.clip(np.sum(vectors * dome.vectors, axis=1), -1.0, 1.0)))
        if ang.max() < 1e-3:
            return dome
        if ang.max() < 2.0:
            theta, phi = vec_to_sph(vectors)
            return Sampling(name="ubo2014-file", theta=theta, phi=phi, ring_theta=dome.ring_theta,
                            ring_counts=dome.ring_counts, ring_offsets=dome.ring_offsets)
    return from_vectors(vectors, name=f"ubo2014-file-{what}")


def describe_header(h: Header, components_used=None) -> dict:
    """JSON-ready summary of a header (what ``btfbench info`` shows and the BTF's ``meta['ubo2014']``)."""
    ks = [f.k for f in h.factors]
    out = {
        "format": h.format,
        "signature": h.signature,
        "meta_version": h.meta_version,
        "colour_model": f"{h.colour_model} {COLOUR_MODELS.get(h.colour_model, '?')}" if h.format == "DFMF" else None,
        "components": ks if h.format == "DFMF" else ks[0],
        "components_in_file": [f.k_file for f in h.factors] if h.format == "DFMF" else h.factors[0].k_file,
        "scalar_bytes": [f.scalar_size for f in h.factors] if h.format == "DFMF" else h.factors[0].scalar_size,
        "layout": "transposed (texels x directions)" if h.factors[0].transposed else "directions x texels",
        "cosine_in_file": h.cosine_flag,
        "cosine_applied_on_read": not bool(h.cosine_flag),
        "dynamic_range_reduction": h.dynamic_range_reduction,
        "fmf_header_version": h.fmf_header_version,
        "measurement_setup": h.measurement_setup,
        "image_sensor": h.image_sensor,
        "light_source": h.light_source,
        "ppmm": h.ppmm,
        "rgb_scale_factor": list(h.rgb_scale),
        "rotations": int(len(h.rotations)),
    }
    return out


def read_ubo2014(path, components: int | None = None, name: str | None = None) -> BTF:
    """Open a UBO2014 DFMF/FMF ``.btf`` file as a lazily decoded :class:`BTF` (see the module docstring).

    ``components``: truncate every channel to at most this many components (``None``: all in the file).
    """
    h = read_header(path, components=components)
    data = UBO2014Array(h)
    p = Path(path)
    meta = {"source": "ubo2014", "path": str(p), "colour_space": "linear Rec.709 (sRGB primaries), D65",
            "ubo2014": describe_header(h)}
    return BTF(data=data, view_sampling=_sampling(h.view_angles, "views"),
               light_sampling=_sampling(h.light_angles, "lights"), name=name or p.stem, meta=meta)


def stream_to_native(btf: BTF, path, dtype="float32", overwrite: bool = False, progress=None) -> Path:
    """Decode ``btf`` (any BTF; a UBO2014 file view by view) into a native store at ``path``.

    One view (``[L, H, W, 3]``, 290 MB for 151 lights at 400^2) is decoded at a time into one of two buffers
    (:meth:`UBO2014Array.decode` with ``out``, on one BLAS thread: :func:`btfbench.data.blas.one_blas_thread`)
    while other threads check, hash and write the view before it (:meth:`btfbench.data.io.native.NativeWriter.write_view`, which hashes as it writes, so the store is not
    read back for its content hash): about 0.6 GB of memory at 400^2 x 151 x 151, the dense tensor never held.
    The store is atomic (:class:`btfbench.data.io.native.NativeWriter`) and a non-finite decoded value (e.g. an
    ``exp`` overflow) stops the write with nothing left behind.  ``progress``: optional callable
    ``(views_done, views_total)``.
    """
    meta = dict(btf.meta)
    where = meta.get("path", btf.name)
    data = btf.data
    shape = tuple(int(n) for n in data.shape)
    fast = isinstance(data, UBO2014Array)
    idx = [np.arange(n) for n in shape[1:4]]

    # a linear file whose values are bounded below the float32 range cannot decode to NaN/Inf: no check pass
    check = not (fast and data.value_bound() < float(np.finfo(np.float32).max) / 2)

    def write(w, v, block):
        if check:
            total = np.add.reduce(block.reshape(-1))  # finite unless a value is NaN/Inf (or the sum overflows)
            if not np.isfinite(total) and not np.isfinite(block).all():
                raise BTFFormatError(where, f"view {v} decodes to non-finite values")
        w.write_view(v, block)
        if progress is not None:
            progress(v + 1, shape[0])

    with NativeWriter(path, shape, btf.view_sampling, btf.light_sampling, btf.name, dtype=dtype,
                      source=meta.get("source", ""), meta=meta, truth=btf.truth, overwrite=overwrite) as w, \
            ThreadPoolExecutor(1, thread_name_prefix="btfbench-store") as pool, one_blas_thread():
        view_bytes = int(np.prod(shape[1:], dtype=np.int64)) * 4
        raws = [mmap.mmap(-1, view_bytes + BLOCK) for _ in range(2 if fast else 0)]  # page-aligned buffers
        pending: list = [None, None]
        try:
            for v in range(shape[0]):
                slot = v % 2
                if pending[slot] is not None:
                    pending[slot].result()  # the buffer's last view is written: reuse it
                if fast:
                    # placed so that a float32 store's direct writes take it without a copy
                    buf = aligned_array(raws[slot], (1,) + shape[1:], np.float32, w.view_offset(v))
                    block = data.decode([v], *idx, out=buf).reshape(shape[1:])
                else:
                    block = np.asarray(data[v], dtype=np.float32)
                pending[slot] = pool.submit(write, w, v, block)
            for f in pending:
                if f is not None:
                    f.result()
        except BaseException:
            for f in pending:
                if f is not None:
                    f.cancel()
            raise
    return Path(path)
