"""Image decode/encode helpers shared by the real-layout readers and writers (UBO2003, UTIA, RTI).

Pixel frame: arrays are ``[H, W, 3]`` with row 0 the **top** image row and column 0 the left one, as the
files store them.  The tangent frame of the readers maps x to +column and y to "up" (towards row 0).

Transfer functions: 8- and 16-bit PNG/JPEG are sRGB-encoded and are decoded with the exact sRGB EOTF
(:func:`btfbench.data.colour.srgb_decode`, colour-science) through a lookup table of all code values, so decoding is
exact per code value and fast.  OpenEXR files are linear and need the optional ``OpenEXR`` package.

Pillow silently truncates 16-bit RGB(A) PNGs to 8 bits, so those are decoded here (:func:`_read_png16`);
they are written here too (:func:`write_png16`), with the unfiltered scanlines any PNG reader accepts.
"""

from __future__ import annotations

import struct
import warnings
import zlib
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from btfbench.data.colour import srgb_decode, srgb_encode
from btfbench.data.container import BTF
from btfbench.data.errors import BTFFormatError
from btfbench.data.files import check_readable
from btfbench.data.io.native import NativeWriter, load_native

# OpenEXR (optional, not a dependency) is imported inside the functions that read and write .exr files: every other
# format works without it.

__all__ = ["read_linear_rgb", "write_srgb", "decode_lut", "quantise_srgb", "quantisation_error_bound", "box_downsample",
           "ArraySink", "exr_available"]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@lru_cache(maxsize=2)
def decode_lut(bits: int) -> np.ndarray:
    """``[2**bits]`` float32: the exact sRGB EOTF of every code value ``k / (2**bits - 1)``."""
    top = (1 << bits) - 1
    return srgb_decode(np.arange(top + 1) / top).astype(np.float32)


def quantisation_error_bound(bits: int = 8) -> float:
    """Largest ``|decode(round(encode(x) * top) / top) - x|`` over linear ``x`` in [0, 1] (``top = 2**bits - 1``).

    Rounding happens in *encoded* space, so a value is at most half a code step away there; in linear space
    the error is largest on the upper half of a step, ``decode((k + 1) / top) - decode((k + 0.5) / top)``
    (the EOTF is convex), and largest of all at the top step: 0.00445 for 8 bits.
    """
    top = (1 << bits) - 1
    k = np.arange(top)
    upper_half = srgb_decode((k + 1) / top) - srgb_decode((k + 0.5) / top)
    return float(upper_half.max())


def quantise_srgb(linear, bits: int = 8) -> np.ndarray:
    """Linear ``[...]`` -> sRGB code values (uint8/uint16): ``round(encode(clip(x, 0, 1)) * (2**bits - 1))``."""
    top = (1 << bits) - 1
    codes = np.rint(srgb_encode(linear) * top)
    return codes.astype(np.uint8 if bits == 8 else np.uint16)


def exr_available() -> bool:
    try:
        import OpenEXR  # noqa: F401
    except ImportError:
        return False
    return True


#: Largest image (pixels) a loader decodes; more is refused before decoding (a "decompression bomb": a small
#: file whose header announces a huge image).  PIL's own default bound, 89.5 M pixels (about 9459^2).
MAX_IMAGE_PIXELS = 89_478_485


def check_image_size(path, width: int, height: int) -> None:
    """Raise :class:`BTFFormatError` naming ``path`` for an image of more than :data:`MAX_IMAGE_PIXELS`."""
    if width <= 0 or height <= 0:
        raise BTFFormatError(path, f"image header gives a size of {width}x{height} pixels")
    if width * height > MAX_IMAGE_PIXELS:
        raise BTFFormatError(path, f"image header gives {width}x{height} pixels, more than the limit of "
                                   f"{MAX_IMAGE_PIXELS} (refusing a possible decompression bomb)")


def _png_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's IHDR, ``None`` for other files."""
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 33 or head[:8] != _PNG_MAGIC or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def _png_header(path: Path) -> tuple[int, int] | None:
    """``(bit_depth, colour_type)`` of a PNG file, ``None`` for other files."""
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 33 or head[:8] != _PNG_MAGIC or head[12:16] != b"IHDR":
        return None
    return head[24], head[25]


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _read_png16(path: Path) -> np.ndarray:
    """A 16-bit non-interlaced PNG (grey, grey+alpha, RGB, RGBA) -> ``[H, W, C]`` uint16 (alpha dropped)."""
    blob = path.read_bytes()
    pos, idat, ihdr = 8, [], None
    while pos + 8 <= len(blob):
        (length,) = struct.unpack(">I", blob[pos:pos + 4])
        kind = blob[pos + 4:pos + 8]
        body = blob[pos + 8:pos + 8 + length]
        if len(body) != length:
            raise BTFFormatError(path, "truncated PNG chunk")
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if ihdr is None or not idat:
        raise BTFFormatError(path, "PNG without IHDR or IDAT")
    width, height, depth, ctype, _, _, interlace = ihdr
    if interlace:
        raise BTFFormatError(path, "interlaced 16-bit PNGs are not supported")
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(ctype)
    if depth != 16 or channels is None:
        raise BTFFormatError(path, f"unsupported PNG bit depth {depth} / colour type {ctype}")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        raise BTFFormatError(path, f"corrupt PNG data: {exc}") from None
    bpp = 2 * channels
    stride = width * bpp
    if len(raw) < height * (stride + 1):
        raise BTFFormatError(path, "truncated PNG image data")
    rows = np.frombuffer(raw, np.uint8, count=height * (stride + 1)).reshape(height, stride + 1)
    out = np.zeros((height, stride), np.int32)
    prior = np.zeros(stride, np.int32)
    for y in range(height):
        kind, line = rows[y, 0], rows[y, 1:].astype(np.int32)
        if kind == 0:
            cur = line
        elif kind == 2:
            cur = (line + prior) & 255
        elif kind == 1:
            # Sub is a running sum per byte lane: vectorised as a cumulative sum modulo 256.
            cur = (np.cumsum(line.reshape(width, bpp), axis=0) & 255).reshape(-1)
        elif kind in (3, 4):
            cur = line.copy()
            left = np.zeros(bpp, np.int32)
            upper_left = np.zeros(bpp, np.int32)
            for x in range(width):
                sl = slice(x * bpp, (x + 1) * bpp)
                up = prior[sl]
                pred = (left + up) // 2 if kind == 3 else _paeth(left, up, upper_left)
                cur[sl] = (line[sl] + pred) & 255
                left, upper_left = cur[sl], up
        else:
            raise BTFFormatError(path, f"invalid PNG filter type {kind} in row {y}")
        out[y] = cur
        prior = cur
    values = out.astype(np.uint8).reshape(height, width, channels, 2)
    img = (values[..., 0].astype(np.uint16) << 8) | values[..., 1]
    if channels in (2, 4):
        img = img[..., :channels - 1]
    return img


def write_png16(path, codes: np.ndarray) -> None:
    """Write ``[H, W, 3]`` uint16 code values as a 16-bit RGB PNG (filter 0, zlib level 6)."""
    codes = np.ascontiguousarray(codes, dtype=">u2")
    height, width, _ = codes.shape
    raw = np.zeros((height, 1 + width * 6), np.uint8)
    raw[:, 1:] = codes.reshape(height, -1).view(np.uint8)

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    blob = (_PNG_MAGIC + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 16, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))
    Path(path).write_bytes(blob)


def _read_exr(path: Path) -> np.ndarray:
    try:
        import OpenEXR
    except ImportError:
        raise BTFFormatError(path, "reading OpenEXR needs the 'OpenEXR' package (pip install OpenEXR); "
                             "imageio has no EXR backend without extra plugins") from None
    try:
        with OpenEXR.File(str(path)) as f:
            channels = f.channels()
            if "RGB" in channels:
                img = np.asarray(channels["RGB"].pixels, dtype=np.float32)
            else:
                img = np.stack([np.asarray(channels[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)
    except (OSError, RuntimeError, KeyError) as exc:
        raise BTFFormatError(path, f"unreadable OpenEXR file: {exc}") from None
    return img


def write_exr(path, linear: np.ndarray) -> None:
    """Write ``[H, W, 3]`` linear float32 as an OpenEXR file (needs the optional ``OpenEXR`` package)."""
    try:
        import OpenEXR
    except ImportError:
        raise BTFFormatError(path, "writing OpenEXR needs the 'OpenEXR' package (pip install OpenEXR)") from None
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(linear, dtype=np.float32)}) as f:
        f.write(str(path))


def read_linear_rgb(path) -> np.ndarray:
    """Decode one image file to linear Rec.709 RGB ``[H, W, 3]`` float32 (row 0 = top).

    PNG/JPEG (8 or 16 bit, grey or RGB, alpha dropped) are sRGB-decoded; ``.exr`` is read as linear.
    Raises :class:`BTFFormatError` naming the file for unreadable data or non-finite/negative values.
    """
    path = check_readable(path, "an image")
    if path.suffix.lower() == ".exr":
        img = _read_exr(path)
        if not np.all(np.isfinite(img)):
            raise BTFFormatError(path, "image holds NaN or infinite values")
        if np.any(img < 0):
            raise BTFFormatError(path, f"image holds negative values (min {float(img.min()):.4g})")
        return img
    try:
        header = _png_header(path)
    except OSError as exc:
        raise BTFFormatError(path, f"unreadable file: {exc}") from None
    if header is not None and header[0] == 16:
        check_image_size(path, *_png_size(path))
        codes = _read_png16(path)
        bits = 16
    else:
        try:
            with warnings.catch_warnings():
                # Our own bound (check_image_size) comes first; PIL's warning would be an error under -W error.
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                im = Image.open(path)
            with im:
                check_image_size(path, *im.size)
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                    codes, bits = np.asarray(im).astype(np.uint16), 16
                else:
                    codes, bits = np.asarray(im.convert("RGB")), 8
        except Image.DecompressionBombError as exc:
            raise BTFFormatError(path, f"image too large (decompression bomb?): {exc}") from None
        except BTFFormatError:
            raise
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise BTFFormatError(path, f"unreadable or corrupt image: {exc}") from None
    if codes.ndim == 2:
        codes = codes[..., None]
    if codes.shape[-1] == 1:
        codes = np.repeat(codes, 3, axis=-1)
    return decode_lut(bits)[codes]


def write_srgb(path, linear: np.ndarray, bits: int = 8, quality: int = 95) -> None:
    """Write linear RGB ``[H, W, 3]`` as an sRGB-encoded image (values clipped to [0, 1] first).

    The format follows the suffix: ``.png`` (8 or 16 bit) or ``.jpg``/``.jpeg`` (8 bit, ``quality``).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if bits == 16:
        if suffix != ".png":
            raise ValueError(f"{path}: 16-bit output needs .png")
        write_png16(path, quantise_srgb(linear, 16))
        return
    img = Image.fromarray(quantise_srgb(linear, 8), mode="RGB")
    if suffix in (".jpg", ".jpeg"):
        img.save(path, quality=quality, subsampling=0)
    else:
        img.save(path)


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor x factor`` blocks of ``[H, W, C]`` (linear values); the remainder rows/columns are cut."""
    if factor <= 1:
        return img
    h, w = img.shape[0] // factor, img.shape[1] // factor
    if h == 0 or w == 0:
        raise ValueError(f"downsample factor {factor} larger than the image {img.shape[:2]}")
    cut = img[:h * factor, :w * factor]
    return cut.reshape(h, factor, w, factor, -1).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


class ArraySink:
    """Where a reader puts its ``[V, L, H, W, 3]`` values: an in-memory float32 array or, with ``out``, a
    streamed native BTF (:class:`btfbench.data.io.native.NativeWriter`) so sets larger than RAM can be converted.

    Use ``sink.data[v, l] = image`` then ``sink.finish(...)`` which returns the :class:`BTF`.
    """

    def __init__(self, shape, view_sampling, light_sampling, name: str, source: str, meta: dict,
                 out=None, overwrite: bool = False, dtype="float32"):
        self.args = dict(view_sampling=view_sampling, light_sampling=light_sampling, name=name, meta=meta)
        self.out = out
        if out is None:
            self.writer = None
            self.data = np.empty(shape, np.float32)
        else:
            self.writer = NativeWriter(out, shape, view_sampling, light_sampling, name, dtype=dtype,
                                       source=source, meta=meta, overwrite=overwrite)
            self.data = self.writer.data

    def abort(self):
        if self.writer is not None:
            self.writer.__exit__(RuntimeError, None, None)

    def finish(self):
        if self.writer is None:
            return BTF(data=self.data, **self.args)
        self.writer.close()
        return load_native(self.out)
