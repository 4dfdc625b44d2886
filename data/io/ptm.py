"""HP Polynomial Texture Map files (``.ptm``, format version 1.2; Malzbender, Gelb, Wolters 2001).

A PTM stores per texel the biquadratic ``P(u, v) = a0 u^2 + a1 v^2 + a2 uv + a3 u + a4 v + a5`` of the light
direction projected on the texture plane, ``(u, v) = (lx, ly)`` -- the ``ptm`` model of btfbench
(coefficient order a0..a5 as pinned).  Supported formats:

* ``PTM_FORMAT_LRGB``: one polynomial (luminance) per texel as 6 bytes, then 3 RGB bytes per texel;
* ``PTM_FORMAT_RGB``: one polynomial per colour channel, stored as three planar blocks (R, G, B) of 6 bytes
  per texel;
* ``PTM_FORMAT_JPEG_LRGB`` / ``PTM_FORMAT_JPEG_RGB``: the same planes (9 / 18) as greyscale JPEG streams.

Header (ASCII, white-space separated): ``PTM_1.2``, the format, width, height, 6 scales, 6 biases; the JPEG
formats add the quality and, per plane, transform, motion_x, motion_y, order, reference, compressed_size
and side_info_size.  Byte ``b`` of coefficient ``i`` means ``(b - bias[i]) * scale[i]``.  Texel rows are
stored bottom to top; this module returns row 0 = **top** so that (u, v) = (+column, up), like the images
of the other readers (checked on tablet1.ptm: the top rim has a4 > 0, the right rim a3 > 0).

JPEG planes: stream ``i`` (stored in plane order, each followed by its side information) is decoded in
the sequence given by ``order`` (``order[i]`` = decode rank of plane i).  A plane with ``reference[i] = r``
was predicted: ``plane_i = decoded_i - 128 + ref``, where ``ref = plane_r``, or ``255 - plane_r`` when the
plane's transform is 1 (PLANE_INVERSION); the sum is clipped to [0, 255].  (Inverting the reference, not
the result, is what gives tablet1.ptm byte values that stay in range: the other reading leaves 17 % of
plane a5 outside [0, 255].)  Side information is a list of 5-byte records (4-byte big-endian offset into
the stored plane, 1 replacement byte) applied after the prediction.  Transform 2 (MOTION_COMPENSATION)
is not supported and raises.

Display semantics (HP viewers): values are 8-bit *encoded* display values.  LRGB shows
``clip(P(u, v) / 255 * RGB)``, RGB shows ``clip(P_c(u, v))`` per channel.

Mapping to btfbench's linear ``RGB = Y * colour`` convention (models/base.py), by :func:`load_ptm` --
an approximation, because the sRGB transfer does not commute with the polynomial:

* LRGB: with ``L = P / 255`` and the texel's linear albedo ``rho = srgb_decode(RGB / 255)``, the linear
  reflectance is taken as ``L(u, v) * rho`` (instead of ``srgb_decode(L * RGB / 255)``).  So
  ``coeffs = a * Y(rho) / 255`` and ``colour = rho / Y(rho)``.  Exact where L = 1 or L = 0; elsewhere the
  display gamma of L is ignored (L ** 2.2 would not be a polynomial).
* RGB: each channel is linearised about its value at normal incidence ``e0 = a5 / 255`` by the factor
  ``g = srgb_decode(e0) / e0`` (``1 / 12.92`` when ``e0 <= 1e-4``), giving a luminance polynomial
  ``coeffs = sum_c w_c g_c a_c / 255`` (``w`` = :func:`btfbench.data.colour.luminance_weights`) and ``colour`` the
  linear chroma at normal incidence.  (LRGB is the same rule with the reference at L = 1.)
* ``mapping="refit"`` (optional): a per-texel least-squares PTM of the linear luminance of the *displayed*
  values at the 81 UBO2003 light directions, colour = mean(RGB) / mean(Y) over them.  On tablet1.ptm the
  RMS linear-luminance error against the display over those lights is 0.017 for ``refit`` vs 0.052 for
  ``reference`` (mean luminance 0.066): the reference mapping keeps the file's polynomial but flattens
  its contrast (L acts linearly instead of through the display gamma).

The returned :class:`btfbench.data.fit.Fit` has ``params["coeffs"] [1, H, W, 6]``, ``colour [1, H, W, 3]``, one
view at theta = 0 (``"ptm-view"``) and an **empty** light sampling (``"ptm-none"``): a PTM file keeps no
light directions, only the fitted polynomial.  ``stats`` is empty (the file keeps no residuals).
"""

from __future__ import annotations

import hashlib
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from btfbench.data.colour import luminance_weights, srgb_decode
from btfbench.data.directions import Sampling, ubo2003
from btfbench.data.files import atomic_write_bytes, check_readable
from btfbench.data.fit import Fit
from btfbench.data.errors import BTFFormatError
from btfbench.data.io.images import decode_lut

__all__ = ["PTMFile", "read_ptm", "load_ptm", "write_ptm_lrgb", "write_ptm_rgb", "write_ptm_jpeg_lrgb",
           "write_ptm_jpeg_rgb", "PTM_VIEW", "PTM_LIGHTS", "FORMATS"]

#: format name -> (polynomials per texel, has an RGB block, JPEG plane count or 0)
FORMATS = {
    "PTM_FORMAT_RGB": (3, False, 0),
    "PTM_FORMAT_LRGB": (1, True, 0),
    "PTM_FORMAT_JPEG_RGB": (3, False, 18),
    "PTM_FORMAT_JPEG_LRGB": (1, True, 9),
}
_VERSION = "PTM_1.2"
_PLANE_INVERSION, _MOTION_COMPENSATION = 1, 2
_WHITESPACE = b" \t\r\n"


def PTM_VIEW() -> Sampling:
    """The one view of a PTM: theta = 0 (PTMs are captured with a fixed camera above the surface)."""
    return Sampling(name="ptm-view", theta=[0.0], phi=[0.0])


def PTM_LIGHTS() -> Sampling:
    """The nominal light sampling of a PTM: empty (the file keeps no light directions)."""
    return Sampling(name="ptm-none", theta=np.zeros(0), phi=np.zeros(0))


@dataclass
class PTMFile:
    """The decoded content of a ``.ptm`` file, rows top to bottom.

    ``coeff_bytes``: ``[C, H, W, 6]`` uint8 (C = 1 for LRGB, 3 for RGB); ``rgb``: ``[H, W, 3]`` uint8 or
    ``None``; ``scale``/``bias``: ``[6]``; ``header``: the JPEG header arrays when present.
    """

    path: Path
    format: str
    width: int
    height: int
    scale: np.ndarray
    bias: np.ndarray
    coeff_bytes: np.ndarray
    rgb: np.ndarray | None
    header: dict = field(default_factory=dict)

    def coefficients(self) -> np.ndarray:
        """``[C, H, W, 6]`` float64 polynomial coefficients in the file's units (byte-valued output)."""
        return (self.coeff_bytes.astype(np.float64) - self.bias) * self.scale

    def render_display(self, u: float, v: float) -> np.ndarray:
        """What an HP viewer shows for light ``(u, v)``: ``[H, W, 3]`` encoded display values in [0, 1]."""
        basis = np.array([u * u, v * v, u * v, u, v, 1.0])
        poly = self.coefficients() @ basis  # [C, H, W]
        if self.rgb is not None:
            out = poly[0][..., None] / 255.0 * (self.rgb / 255.0)
        else:
            out = np.moveaxis(poly, 0, -1) / 255.0
        return np.clip(out, 0.0, 1.0)


class _Reader:
    def __init__(self, path: Path, blob: bytes):
        self.path, self.blob, self.pos = path, blob, 0

    def token(self, what: str) -> str:
        blob, n = self.blob, len(self.blob)
        while self.pos < n and blob[self.pos] in _WHITESPACE:
            self.pos += 1
        start = self.pos
        while self.pos < n and blob[self.pos] not in _WHITESPACE and self.pos - start < 64:
            self.pos += 1
        if start == self.pos:
            raise BTFFormatError(self.path, f"truncated header: {what} missing")
        try:
            return blob[start:self.pos].decode("ascii")
        except UnicodeDecodeError:
            raise BTFFormatError(self.path, f"header: {what} is not ASCII text") from None

    def numbers(self, n: int, kind, what: str) -> np.ndarray:
        out = []
        for i in range(n):
            tok = self.token(f"{what}[{i}]")
            try:
                value = kind(tok) if kind is float else int(tok)
            except ValueError:
                raise BTFFormatError(self.path, f"header: {what}[{i}] = {tok!r} is not a number") from None
            # Checked before any use: a huge integer would overflow int64 (OverflowError) or size an allocation.
            if kind is float and not math.isfinite(value) or kind is not float and abs(value) >= 1 << 31:
                raise BTFFormatError(self.path, f"header: {what}[{i}] = {tok!r} is out of range")
            out.append(value)
        return np.array(out, dtype=np.float64 if kind is float else np.int64)

    def end_of_header(self):
        """Skip the spaces and the one newline that end the header: binary data may start with white space."""
        while self.pos < len(self.blob) and self.blob[self.pos] in b" \t\r":
            self.pos += 1
        if self.pos < len(self.blob) and self.blob[self.pos] == ord("\n"):
            self.pos += 1


def _decode_jpeg_planes(path: Path, r: _Reader, n: int, width: int, height: int) -> tuple[list, dict]:
    quality = int(r.numbers(1, int, "compression quality")[0])
    arrays = {name: r.numbers(n, int, name) for name in
              ("transform", "motion_x", "motion_y", "order", "reference", "compressed_size", "side_info_size")}
    r.end_of_header()
    order, reference, transform = arrays["order"], arrays["reference"], arrays["transform"]
    if sorted(order.tolist()) != list(range(n)):
        raise BTFFormatError(path, f"header: order {order.tolist()} is not a permutation of 0..{n - 1}")
    for i in range(n):
        if not -1 <= reference[i] < n or reference[i] == i:
            raise BTFFormatError(path, f"header: reference[{i}] = {reference[i]} is not a plane index or -1")
        if reference[i] >= 0 and order[reference[i]] >= order[i]:
            raise BTFFormatError(path, f"header: plane {i} is predicted from plane {reference[i]}, "
                                 "which is decoded after it")
        if transform[i] & _MOTION_COMPENSATION:
            raise BTFFormatError(path, f"plane {i} uses MOTION_COMPENSATION (transform 2), not supported")
    decoded, side = [], []
    pos = r.pos
    for i in range(n):
        size, extra = int(arrays["compressed_size"][i]), int(arrays["side_info_size"][i])
        if size <= 0 or pos + size + extra > len(r.blob):
            raise BTFFormatError(path, f"truncated: JPEG stream {i} ({size} + {extra} bytes at offset {pos}) "
                                 f"runs past the end of the file ({len(r.blob)} bytes)")
        try:
            with Image.open(io.BytesIO(r.blob[pos:pos + size])) as im:
                im.load()
                plane = np.asarray(im.convert("L"), dtype=np.int32)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise BTFFormatError(path, f"JPEG stream {i} (offset {pos}) is unreadable: {exc}") from None
        if plane.shape != (height, width):
            raise BTFFormatError(path, f"JPEG stream {i} is {plane.shape[1]}x{plane.shape[0]}, header says "
                                 f"{width}x{height}")
        decoded.append(plane)
        side.append(r.blob[pos + size:pos + size + extra])
        pos += size + extra
    if len(r.blob) - pos > 2 or r.blob[pos:].strip(_WHITESPACE):
        raise BTFFormatError(path, f"{len(r.blob) - pos} unexpected bytes after the last JPEG stream")
    planes: list = [None] * n
    for i in np.argsort(order):
        plane = decoded[i]
        ref = int(reference[i])
        if ref >= 0:
            base = planes[ref]
            if transform[i] & _PLANE_INVERSION:
                base = 255 - base
            plane = np.clip(plane - 128 + base, 0, 255)
        info = side[i]
        if info:
            if len(info) % 5:
                raise BTFFormatError(path, f"side information of plane {i} is {len(info)} bytes, not 5-byte records")
            rec = np.frombuffer(info, np.uint8).reshape(-1, 5).astype(np.int64)
            offsets = (rec[:, 0] << 24) | (rec[:, 1] << 16) | (rec[:, 2] << 8) | rec[:, 3]
            ok = offsets < width * height
            plane = plane.copy().reshape(-1)
            plane[offsets[ok]] = rec[ok, 4]
            plane = plane.reshape(height, width)
        planes[i] = plane
    header = {"quality": quality, **{k: v.tolist() for k, v in arrays.items()}}
    return [p.astype(np.uint8) for p in planes], header


def read_ptm(path) -> PTMFile:
    """Parse a ``.ptm`` file (see the module docstring); raises :class:`BTFFormatError` naming the problem."""
    path = check_readable(path, "a .ptm file")
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise BTFFormatError(path, f"unreadable: {exc}") from None
    r = _Reader(path, blob)
    version = r.token("version")
    if version != _VERSION:
        raise BTFFormatError(path, f"not a PTM 1.2 file (first token {version!r}, expected {_VERSION!r})")
    fmt = r.token("format")
    if fmt not in FORMATS:
        raise BTFFormatError(path, f"unsupported PTM format {fmt!r} (supported: {sorted(FORMATS)})")
    n_poly, has_rgb, n_jpeg = FORMATS[fmt]
    width, height = (int(x) for x in r.numbers(2, int, "size"))
    if not (0 < width <= 1 << 15 and 0 < height <= 1 << 15):
        raise BTFFormatError(path, f"header: implausible size {width}x{height}")
    scale = r.numbers(6, float, "scale")
    bias = r.numbers(6, int, "bias").astype(np.float64)
    if not np.all(np.isfinite(scale)):
        raise BTFFormatError(path, f"header: non-finite scale {scale.tolist()}")
    texels = width * height
    header: dict = {}
    if n_jpeg:
        planes, header = _decode_jpeg_planes(path, r, n_jpeg, width, height)
        if has_rgb:
            coeff = np.stack(planes[:6], axis=-1)[None]
            rgb = np.stack(planes[6:9], axis=-1)
        else:
            coeff = np.stack([np.stack(planes[6 * c:6 * c + 6], axis=-1) for c in range(3)])
            rgb = None
    else:
        r.end_of_header()
        need = texels * (6 * n_poly + (3 if has_rgb else 0))
        payload = blob[r.pos:]
        if len(payload) < need:
            raise BTFFormatError(path, f"truncated: {fmt} {width}x{height} needs {need} bytes of texel data, "
                                 f"found {len(payload)}")
        if payload[need:].strip(_WHITESPACE) or len(payload) - need > 2:
            raise BTFFormatError(path, f"{len(payload) - need} unexpected bytes after the texel data "
                                 "(wrong size in the header?)")
        data = np.frombuffer(payload, np.uint8, count=need)
        coeff = data[:texels * 6 * n_poly].reshape(n_poly, height, width, 6)
        rgb = data[texels * 6 * n_poly:].reshape(height, width, 3) if has_rgb else None
    # Stored bottom row first; flip to row 0 = top.
    coeff = np.ascontiguousarray(coeff[:, ::-1])
    rgb = None if rgb is None else np.ascontiguousarray(rgb[::-1])
    return PTMFile(path=path, format=fmt, width=width, height=height, scale=scale, bias=bias,
                   coeff_bytes=coeff, rgb=rgb, header=header)


def _linear_gain(encoded: np.ndarray) -> np.ndarray:
    """``srgb_decode(e) / e``: the factor that maps an encoded value to linear at ``e`` (toe slope near 0)."""
    e = np.asarray(encoded, dtype=np.float64)
    safe = np.where(e > 1e-4, e, 1.0)
    return np.where(e > 1e-4, srgb_decode(np.clip(safe, 0.0, 1.0)) / safe, 1.0 / 12.92)


def _display_linear(ptm: PTMFile, lights: np.ndarray, rows: slice) -> np.ndarray:
    """Linear RGB ``[h, W, L, 3]`` of what an HP viewer displays for ``lights [L, 3]`` on rows ``rows``.

    The display value is decoded via the 16-bit sRGB table (error below 2e-5, far under 8-bit steps).
    """
    u, v = lights[:, 0], lights[:, 1]
    basis = np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=-1)  # [L, 6]
    poly = ptm.coefficients()[:, rows] @ basis.T / 255.0  # [C, h, W, L]
    if ptm.rgb is not None:
        display = poly[0][..., None] * (ptm.rgb[rows][:, :, None, :] / 255.0)
    else:
        display = np.moveaxis(poly, 0, -1)
    codes = np.rint(np.clip(display, 0.0, 1.0) * 65535).astype(np.uint16)
    return decode_lut(16)[codes]


def _refit(ptm: PTMFile, lights: np.ndarray, chunk_rows: int = 32):
    """Least-squares linear-luminance PTM of the displayed appearance at ``lights``; colour per the pinned
    convention ``mean(RGB) / mean(Y)`` over those lights.  Returns coeffs, colour ``[H, W, .]`` and the RMS
    luminance residual."""
    u, v = lights[:, 0], lights[:, 1]
    design = np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=-1)
    pinv = np.linalg.pinv(design)  # [6, L]
    coeffs = np.empty((ptm.height, ptm.width, 6))
    colour = np.empty((ptm.height, ptm.width, 3))
    sq = 0.0
    for y0 in range(0, ptm.height, chunk_rows):
        rows = slice(y0, min(ptm.height, y0 + chunk_rows))
        lin = _display_linear(ptm, lights, rows).astype(np.float64)  # [h, W, L, 3]
        lum = lin @ luminance_weights()  # [h, W, L]
        c = lum @ pinv.T
        coeffs[rows] = c
        sq += float(np.sum((c @ design.T - lum) ** 2))
        mean_y = lum.mean(axis=-1)
        ok = mean_y > 1e-8
        colour[rows] = np.where(ok[..., None], lin.mean(axis=2) / np.where(ok, mean_y, 1.0)[..., None], 1.0)
    rms = float(np.sqrt(sq / (ptm.height * ptm.width * len(lights))))
    return coeffs, colour, rms


def load_ptm(path, mapping: str = "reference", refit_lights=None):
    """A ``.ptm`` file as a ``ptm`` :class:`btfbench.data.fit.Fit` (see the module docstring for the colour mapping).

    ``mapping``: ``"reference"`` (default) keeps the file's polynomial, scaled to linear luminance at its
    reference (L = 1 for LRGB, normal incidence for RGB); ``"refit"`` instead fits, per texel by least
    squares, the linear luminance of what an HP viewer *displays* (``srgb_decode(clip(L * RGB / 255))``)
    at ``refit_lights`` ``[L, 3]`` (default: the 81 UBO2003 directions), with colour = mean(RGB)/mean(Y)
    over them -- closer to the displayed contrast, but no longer the file's own polynomial.

    ``params["coeffs"] [1, H, W, 6]`` float32 linear-luminance coefficients a0..a5 for (u, v) = (lx, ly),
    ``colour [1, H, W, 3]`` with ``Y(colour) = 1``; record holds ``ptm_format``, the mapping, size, scale,
    bias and the SHA-256 of the file.
    """
    ptm = read_ptm(path)
    record = {
        "model": "ptm",
        "ptm_format": ptm.format,
        "source": str(Path(path)),
        "data_hash": "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest(),
        "width": ptm.width,
        "height": ptm.height,
        "scale": ptm.scale.tolist(),
        "bias": ptm.bias.tolist(),
        "mapping": mapping,
        "stats": "none (a PTM file keeps no fit residuals)",
        "rows": "row 0 = top (file rows are bottom-up); (u, v) = (+column, up)",
    }
    if ptm.header:
        record["jpeg_header"] = ptm.header
    if mapping == "refit":
        lights = ubo2003().vectors if refit_lights is None else np.asarray(refit_lights, dtype=np.float64)
        if lights.ndim != 2 or lights.shape[1] != 3 or len(lights) < 6:
            raise ValueError(f"refit_lights must be [L >= 6, 3], got {lights.shape}")
        coeffs, colour, rms = _refit(ptm, lights)
        record["refit_lights"] = len(lights)
        record["refit_rms_luminance"] = rms
    elif mapping == "reference":
        a = ptm.coefficients() / 255.0  # [C, H, W, 6], display units: 1 = full scale
        w = luminance_weights()
        if ptm.rgb is not None:
            rho = srgb_decode(ptm.rgb / 255.0)  # [H, W, 3] linear albedo
            coeffs = a[0] * (rho @ w)[..., None]
        else:
            gain = _linear_gain(np.clip(a[..., 5], 0.0, 1.0))  # [3, H, W]
            coeffs = np.einsum("c,chw,chwk->hwk", w, gain, a)
            rho = np.moveaxis(gain * np.clip(a[..., 5], 0.0, None), 0, -1)
        y_ref = rho @ w
        ok = y_ref > 1e-8
        colour = np.where(ok[..., None], rho / np.where(ok, y_ref, 1.0)[..., None], 1.0)
    else:
        raise ValueError(f"mapping must be 'reference' or 'refit', got {mapping!r}")
    return Fit(model_id="ptm", options={}, params={"coeffs": coeffs[None].astype(np.float32)},
               colour=colour[None].astype(np.float32), view_sampling=PTM_VIEW(), light_sampling=PTM_LIGHTS(),
               per_view=True, stats={}, record=record)


# --- writers (for tests and export) --------------------------------------------------------------------

def _quantise(coeffs, scale, bias) -> np.ndarray:
    scale = np.asarray(scale, dtype=np.float64)
    bias = np.asarray(bias, dtype=np.float64)
    if scale.shape != (6,) or bias.shape != (6,) or np.any(scale == 0):
        raise ValueError("scale and bias must be 6 values, scales non-zero")
    c = np.asarray(coeffs, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        raise ValueError("coefficients must be finite")
    return np.clip(np.rint(c / scale + bias), 0, 255).astype(np.uint8)


def _header(fmt: str, width: int, height: int, scale, bias) -> bytes:
    lines = [_VERSION, fmt, str(width), str(height), " ".join(f"{float(s):.6f}" for s in scale),
             " ".join(str(int(round(b))) for b in bias)]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ptm_lrgb(path, coeffs, rgb, scale, bias, overwrite: bool = False) -> Path:
    """Write a ``PTM_FORMAT_LRGB`` file (atomic).

    ``coeffs``: ``[H, W, 6]`` coefficients a0..a5 in file units (stored as ``round(c / scale + bias)``,
    clipped to bytes); ``rgb``: ``[H, W, 3]`` uint8; rows top to bottom (written bottom-up as the format
    requires).  Returns the path.
    """
    q = _quantise(coeffs, scale, bias)
    rgb = np.asarray(rgb)
    if q.ndim != 3 or q.shape[-1] != 6 or rgb.shape != q.shape[:2] + (3,) or rgb.dtype != np.uint8:
        raise ValueError(f"need coeffs [H, W, 6] and uint8 rgb [H, W, 3], got {q.shape} and {rgb.shape} {rgb.dtype}")
    h, w = q.shape[:2]
    blob = _header("PTM_FORMAT_LRGB", w, h, scale, bias) + q[::-1].tobytes() + rgb[::-1].tobytes()
    return atomic_write_bytes(path, blob, overwrite=overwrite)


def write_ptm_rgb(path, coeffs, scale, bias, overwrite: bool = False) -> Path:
    """Write a ``PTM_FORMAT_RGB`` file (atomic): ``coeffs [3, H, W, 6]`` per channel R, G, B (file units)."""
    q = _quantise(coeffs, scale, bias)
    if q.ndim != 4 or q.shape[0] != 3 or q.shape[-1] != 6:
        raise ValueError(f"need coeffs [3, H, W, 6], got {q.shape}")
    h, w = q.shape[1:3]
    blob = _header("PTM_FORMAT_RGB", w, h, scale, bias) + q[:, ::-1].tobytes()
    return atomic_write_bytes(path, blob, overwrite=overwrite)


def write_ptm_jpeg_lrgb(path, coeffs, rgb, scale, bias, quality: int = 95, predict=None,
                        overwrite: bool = False) -> Path:
    """Write a ``PTM_FORMAT_JPEG_LRGB`` file (atomic), for tests of the JPEG reader.

    ``coeffs [H, W, 6]`` (file units), ``rgb [H, W, 3]`` uint8, rows top to bottom.  Planes are 0..5 = a0..a5,
    6..8 = R, G, B.  ``predict``: optional ``{plane: (reference_plane, invert)}`` (see :func:`_write_jpeg`).
    """
    q = _quantise(coeffs, scale, bias)
    rgb = np.asarray(rgb, dtype=np.uint8)
    if q.ndim != 3 or q.shape[-1] != 6 or rgb.shape != q.shape[:2] + (3,):
        raise ValueError(f"need coeffs [H, W, 6] and rgb [H, W, 3], got {q.shape} and {rgb.shape}")
    planes = [q[..., i] for i in range(6)] + [rgb[..., c] for c in range(3)]
    return _write_jpeg(path, "PTM_FORMAT_JPEG_LRGB", planes, scale, bias, quality, predict, overwrite)


def write_ptm_jpeg_rgb(path, coeffs, scale, bias, quality: int = 95, predict=None, overwrite: bool = False) -> Path:
    """Write a ``PTM_FORMAT_JPEG_RGB`` file (atomic): ``coeffs [3, H, W, 6]``; plane ``6 * c + i`` = channel c, a_i."""
    q = _quantise(coeffs, scale, bias)
    if q.ndim != 4 or q.shape[0] != 3 or q.shape[-1] != 6:
        raise ValueError(f"need coeffs [3, H, W, 6], got {q.shape}")
    planes = [q[c, ..., i] for c in range(3) for i in range(6)]
    return _write_jpeg(path, "PTM_FORMAT_JPEG_RGB", planes, scale, bias, quality, predict, overwrite)


def _write_jpeg(path, fmt: str, planes: list, scale, bias, quality: int, predict, overwrite: bool) -> Path:
    """Encode byte planes ``[H, W]`` (rows top to bottom) as greyscale JPEG streams of a PTM file.

    ``predict``: ``{plane: (reference_plane, invert)}``; a predicted plane stores ``target - ref + 128``
    (``ref`` = ``255 - plane_ref`` when ``invert``: PLANE_INVERSION), clipped, with the reference taken from
    the *decoded* reference plane so errors do not accumulate; the decode order puts every reference first.
    """
    n = len(planes)
    h, w = planes[0].shape
    targets = [np.asarray(p)[::-1].astype(np.int32) for p in planes]
    reference, transform = [-1] * n, [0] * n
    for plane, (ref, invert) in dict(predict or {}).items():
        reference[plane], transform[plane] = int(ref), _PLANE_INVERSION if invert else 0

    def depth(i, seen=()):
        if reference[i] < 0:
            return 0
        if i in seen:
            raise ValueError(f"prediction cycle through plane {i}")
        return 1 + depth(reference[i], seen + (i,))

    # Decode rank: depth in the prediction chain (references first), ties by plane index.
    ranked = sorted(range(n), key=lambda i: (depth(i), i))
    order = [ranked.index(i) for i in range(n)]

    def encode(plane):
        buf = io.BytesIO()
        Image.fromarray(plane.astype(np.uint8), mode="L").save(buf, format="JPEG", quality=quality)
        blob = buf.getvalue()
        with Image.open(io.BytesIO(blob)) as im:
            return blob, np.asarray(im, dtype=np.int32)

    streams: list = [None] * n
    decoded: list = [None] * n
    for i in ranked:
        if reference[i] >= 0:
            base = decoded[reference[i]]
            base = 255 - base if transform[i] else base
            streams[i], dec = encode(np.clip(targets[i] - base + 128, 0, 255))
            decoded[i] = np.clip(dec - 128 + base, 0, 255)
        else:
            streams[i], decoded[i] = encode(targets[i])
    zeros = " ".join(["0"] * n)
    lines = [str(quality), " ".join(map(str, transform)), zeros, zeros, " ".join(map(str, order)),
             " ".join(map(str, reference)), " ".join(str(len(s)) for s in streams), zeros]
    blob = _header(fmt, w, h, scale, bias) + ("\n".join(lines) + "\n").encode() + b"".join(streams)
    return atomic_write_bytes(path, blob, overwrite=overwrite)
