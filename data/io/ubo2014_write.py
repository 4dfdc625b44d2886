"""Write small Bonn UBO2014 DFMF / FMF ``.btf`` files (for tests, round trips and benchmarks).

The byte layout is the one :mod:`btfbench.data.io.ubo2014` reads (its module docstring is the specification).
Two entry points:

* :func:`write_ubo2014` from a dense ``[V, L, H, W, 3]`` linear-RGB array in btfbench's convention (values
  include ``cos(theta_l)``): the colour model's forward transform, then a truncated SVD per channel (DFMF) or of
  the ``[3 V L, H W]`` matrix (FMF).  With ``cosine_in_data=False`` the values are divided by ``cos(theta_l)``
  first, so a reader following the flag gets the input back.
* :func:`write_factors` from given factor matrices (``U [rows, k]``, ``S [k]``, ``SxV [cols, k]``), which is
  how a file of the full 400^2 x 151 x 151 size is written without any dense tensor.

Writes are atomic (:func:`btfbench.data.files.atomic_file`).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from btfbench.data.directions import Sampling
from btfbench.data.files import atomic_file
from btfbench.data.io.ubo2014 import COLOUR_MODELS, DRR_EPS, SIGNATURES, colour_forward

__all__ = ["write_ubo2014", "write_factors", "write_btf", "svd_factors"]

_DTYPES = {2: "<f2", 4: "<f4", 8: "<f8"}


def _angles(s) -> np.ndarray:
    """``[N, 2]`` (theta, phi) radians from a :class:`Sampling` (degrees) or an ``[N, 2]`` radians array."""
    if isinstance(s, Sampling):
        return np.deg2rad(np.stack([s.theta, s.phi], axis=1))
    a = np.asarray(s, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"directions must be a Sampling or [N, 2] (theta, phi) radians, got shape {a.shape}")
    return a


def _meta_block(version: int, cosine_in_data: bool, xml: str = "", ppmm: float = 0.0,
                setup: str = "btfbench", sensor: str = "synthetic", light: str = "synthetic") -> bytes:
    def fixed(s):
        return s.encode("latin-1")[:80].ljust(80, b"\0")

    body = fixed(setup) + fixed(sensor) + fixed(light) + struct.pack("<f3f", ppmm, 1.0, 1.0, 1.0)
    if version > 1:
        body += struct.pack("<I", int(bool(cosine_in_data)))
    if version > 2:
        x = xml.encode("utf-8")
        body += struct.pack("<I", len(x)) + x
    if version > 3:
        body += struct.pack("<I", 3) + b"".join(struct.pack("<I", 1) + c for c in (b"R", b"G", b"B"))
    return struct.pack("<II", 8 + len(body), version) + body


def _common_header(signature: bytes, views, lights, width: int, height: int, meta_version: int,
                   cosine_in_data: bool, rotations=None) -> bytes:
    v, l = _angles(views), _angles(lights)
    out = [signature, _meta_block(meta_version, cosine_in_data), struct.pack("<I", len(v))]
    light_bytes = struct.pack("<I", len(l)) + l.astype("<f4").tobytes()
    for t, p in v:
        out.append(struct.pack("<2f", t, p) + light_bytes)
    out.append(struct.pack("<II", width, height))
    if signature.endswith(b"R"):
        rot = np.zeros((0, 3, 3)) if rotations is None else np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        out.append(struct.pack("<I", len(rot)) + rot.astype("<f4").tobytes())
    return b"".join(out)


def _matrices(fh, scalar_size: int, s, u, sxv, with_size_byte: bool = True) -> None:
    dt = _DTYPES[scalar_size]
    u, sxv = np.asarray(u), np.asarray(sxv)
    k = u.shape[1]
    s = np.ones(k) if s is None else np.asarray(s)
    if with_size_byte:
        fh.write(struct.pack("<B", scalar_size))
    fh.write(struct.pack("<III", k, u.shape[0], sxv.shape[0]))
    fh.write(s.astype(dt).tobytes())
    for arr in (u, sxv):  # row-major [rows][k], written in blocks so a large SxV is never copied whole
        step = max(1, (64 << 20) // max(1, arr.shape[1] * 8))
        for i in range(0, arr.shape[0], step):
            fh.write(np.ascontiguousarray(arr[i:i + step], dtype=dt).tobytes())


def write_factors(path, views, lights, width: int, height: int, factors, fmt: str = "DFMF",
                  signature: str | None = None, colour_model: int = 0, colour_mean=(0.0, 0.0, 0.0),
                  colour_matrix=None, scalar_size: int = 2, cosine_in_data: bool = True, meta_version: int = 4,
                  fmf_header_version: int = 2, dynamic_range_reduction: int = 0, rotations=None,
                  overwrite: bool = False) -> Path:
    """Write a DFMF (``factors``: three ``(S, U, SxV)``) or FMF (one ``(S, U, SxV)``) file as given.

    ``scalar_size``: 2 (half), 4 (float) or 8 (double), or one per channel for DFMF.  ``U`` is
    ``[rows, k]`` with ``rows = V * L`` (DFMF) / ``3 V L`` (FMF), ``SxV`` is ``[W * H, k]``; ``S`` may be None.
    """
    fmt = fmt.upper()
    sig = (signature or ("!DFMF08FCR" if fmt == "DFMF" else "!FMF12FCER")).encode()
    if sig not in SIGNATURES or SIGNATURES[sig][0] != fmt:
        raise ValueError(f"signature {sig.decode()} is not a {fmt} signature")
    sizes = list(scalar_size) if isinstance(scalar_size, (list, tuple)) else [scalar_size] * len(factors)
    if any(s not in _DTYPES for s in sizes):
        raise ValueError(f"scalar sizes must be 2, 4 or 8, got {sizes}")
    with atomic_file(path, overwrite=overwrite) as tmp, open(tmp, "wb") as fh:
        fh.write(_common_header(sig, views, lights, width, height, meta_version, cosine_in_data, rotations))
        if fmt == "DFMF":
            if len(factors) != 3:
                raise ValueError("DFMF needs three (S, U, SxV) factorisations, one per channel")
            matrix = np.eye(3) if colour_matrix is None else np.asarray(colour_matrix, dtype=np.float64)
            fh.write(struct.pack("<Ii", max(np.asarray(u).shape[1] for _, u, _ in factors), colour_model))
            fh.write(np.asarray(colour_mean, "<f4").tobytes() + matrix.astype("<f4").tobytes())
            for (s, u, sxv), size in zip(factors, sizes):
                _matrices(fh, size, s, u, sxv)
        else:
            if len(factors) != 1:
                raise ValueError("FMF needs one (S, U, SxV) factorisation")
            s, u, sxv = factors[0]
            if SIGNATURES[sig][1]:
                fh.write(struct.pack("<B", fmf_header_version))
                if fmf_header_version >= 1:
                    fh.write(struct.pack("<I", dynamic_range_reduction))
                if fmf_header_version >= 2:
                    fh.write(struct.pack("<II", 0, 0))
            k = np.asarray(u).shape[1]
            fh.write(struct.pack("<IB", k, sizes[0]))
            _matrices(fh, sizes[0], s, u, sxv, with_size_byte=False)
    return Path(path)


def svd_factors(matrix: np.ndarray, k: int):
    """``(S, U, SxV)`` of the rank-``k`` truncated SVD of ``matrix [rows, cols]`` (``U S V^T``)."""
    u, s, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64), full_matrices=False)
    k = max(1, min(int(k), s.size))
    return s[:k], u[:, :k], vt[:k].T * s[:k]


def write_ubo2014(path, data, views, lights, fmt: str = "DFMF", components=None, colour_model: int = 0,
                  scalar_size: int = 4, cosine_in_data: bool = True, signature: str | None = None,
                  dynamic_range_reduction: int = 0, meta_version: int = 4, fmf_header_version: int = 2,
                  overwrite: bool = False) -> Path:
    """Write dense ``data [V, L, H, W, 3]`` (linear RGB, cosine included) as a DFMF or FMF file.

    ``views`` / ``lights``: :class:`Sampling` or ``[N, 2]`` radians.  ``components``: an int, one int per
    channel (DFMF) or None (full rank, lossless up to the scalar precision).  ``colour_model`` (DFMF): a key of
    :data:`btfbench.data.io.ubo2014.COLOUR_MODELS`; PCA computes the mean and the matrix from the data.
    ``dynamic_range_reduction`` (FMF ``!FMF12FCER`` with header version >= 1): store ``log(x + 1e-5)``.
    """
    x = np.asarray(data, dtype=np.float64)
    if x.ndim != 5 or x.shape[-1] != 3:
        raise ValueError(f"data must be [V, L, H, W, 3], got {x.shape}")
    nv, nl, h, w, _ = x.shape
    la = _angles(lights)
    if len(_angles(views)) != nv or len(la) != nl:
        raise ValueError("views / lights do not match the data's first two axes")
    if not cosine_in_data:
        x = x / np.cos(la[:, 0])[None, :, None, None, None]
    fmt = fmt.upper()
    if fmt == "DFMF":
        if colour_model not in COLOUR_MODELS:
            raise ValueError(f"unknown colour model {colour_model}")
        mean, matrix = np.zeros(3), np.eye(3)
        if colour_model == 3:
            flat = x.reshape(-1, 3)
            mean = flat.mean(axis=0)
            _, vecs = np.linalg.eigh(np.cov((flat - mean).T))
            matrix = vecs[:, ::-1].T  # rows: principal axes, so rgb = v @ matrix + mean
        enc = colour_forward(x, colour_model, mean, matrix)
        ks = components if isinstance(components, (list, tuple)) else [components] * 3
        factors = []
        for c in range(3):
            m = enc[..., c].reshape(nv * nl, h * w)
            factors.append(svd_factors(m, ks[c] if ks[c] is not None else min(m.shape)))
        return write_factors(path, views, lights, w, h, factors, "DFMF", signature, colour_model, mean, matrix,
                             scalar_size, cosine_in_data, meta_version, overwrite=overwrite)
    if dynamic_range_reduction:
        x = np.log(x + DRR_EPS)
    m = np.moveaxis(x, 4, 2).reshape(nv * nl * 3, h * w)  # row (v * L + l) * 3 + c, col y * W + x
    k = components if components is not None else min(m.shape)
    return write_factors(path, views, lights, w, h, [svd_factors(m, k)], "FMF", signature, scalar_size=scalar_size,
                         cosine_in_data=cosine_in_data, meta_version=meta_version,
                         fmf_header_version=fmf_header_version, dynamic_range_reduction=dynamic_range_reduction,
                         overwrite=overwrite)


def write_btf(btf, path, **kwargs) -> Path:
    """:func:`write_ubo2014` of a :class:`btfbench.data.container.BTF` (decoded whole: small BTFs only)."""
    return write_ubo2014(path, np.asarray(btf.data, dtype=np.float32), btf.view_sampling, btf.light_sampling,
                         **kwargs)
