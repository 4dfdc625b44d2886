"""UBO2014 DFMF / FMF reader and writer.

The first tests build tiny files byte by byte with ``struct`` right here (independent of our writer) and compare
the decoded values with products and colour-model inverses written out by hand from the format description
(btflib ``read_ubo_dfmf.m`` / ``read_ubo_fmf.m`` / ``undecorrelate.m``); round trips through our writer follow.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from btfbench.data.directions import Sampling, ubo2014
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import detect_layout, open_btf
from btfbench.data.io.ubo2014 import read_ubo2014
from btfbench.data.io.ubo2014_write import write_factors, write_ubo2014

EPS = 1e-5
YUV = [[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]]
YCOCG = [[1, 1, -1], [1, 0, 1], [1, -1, -1]]

# one view (theta 0.2, phi 0.1 rad), two lights (theta 0.3 / 1.0 rad), texture W = 2, H = 1
VIEW = (0.2, 0.1)
LIGHTS = [(0.3, 0.5), (1.0, -2.0)]
W, H = 2, 1


def meta_block(version=4, cosine=1):
    body = b"setup".ljust(80, b"\0") + b"sensor".ljust(80, b"\0") + b"light".ljust(80, b"\0")
    body += struct.pack("<f3f", 1.5, 1, 1, 1)
    if version > 1:
        body += struct.pack("<I", cosine)
    if version > 2:
        body += struct.pack("<I", 3) + b"<x>"
    if version > 3:
        body += struct.pack("<I", 3) + b"".join(struct.pack("<I", 1) + c for c in (b"R", b"G", b"B"))
    return struct.pack("<II", 8 + len(body), version) + body


def common(sig, version=4, cosine=1):
    out = sig + meta_block(version, cosine) + struct.pack("<I", 1) + struct.pack("<2f", *VIEW)
    out += struct.pack("<I", len(LIGHTS)) + b"".join(struct.pack("<2f", *l) for l in LIGHTS)
    out += struct.pack("<II", W, H)
    if sig.endswith(b"R"):
        out += struct.pack("<I", 1) + struct.pack("<9f", *range(9))  # one rotation matrix
    return out


def matrices(fmt, U, SxV, size_byte=True):
    """S, U [rows][k], SxV [cols][k] with struct format ``fmt`` ('e' half, 'f', 'd')."""
    k = len(U[0])
    size = struct.calcsize(fmt)
    out = struct.pack("<B", size) if size_byte else b""
    out += struct.pack("<III", k, len(U), len(SxV))
    out += struct.pack(f"<{k}{fmt}", *([9.0] * k))
    for row in U + SxV:
        out += struct.pack(f"<{k}{fmt}", *row)
    return out


# per channel: U [2 rows = lights][k], SxV [2 cols = x][k]; exactly representable in half precision
CH_U = [[[0.5, 0.25], [1.0, -0.5]], [[0.25], [0.75]], [[-0.5], [1.5]]]
CH_SXV = [[[1.0, 2.0], [0.5, -1.0]], [[1.0], [-0.25]], [[0.125], [0.5]]]


def dfmf_bytes(model=1, fmt="f", cosine=1, mean=(0.0, 0.0, 0.0), matrix=(1, 0, 0, 0, 1, 0, 0, 0, 1), version=4):
    out = common(b"!DFMF08FCR", version, cosine) + struct.pack("<Ii", 2, model)
    out += struct.pack("<3f", *mean) + struct.pack("<9f", *matrix)
    for c in range(3):
        out += matrices(fmt, CH_U[c], CH_SXV[c])
    return out


def hand_channels(light, x):
    """Channel values at (view 0, ``light``, y 0, ``x``): sum_k U[row, k] * SxV[col, k], row = light, col = x."""
    return [sum(u * s for u, s in zip(CH_U[c][light], CH_SXV[c][x])) for c in range(3)]


def mat3(m, v):
    return [sum(m[i][j] * v[j] for j in range(3)) for i in range(3)]


def hand_rgb(model, ch, mean=(0, 0, 0), matrix=None):
    a, b, c = ch
    if model == 0:
        return [a, b, c]
    if model == 1:
        return mat3(YUV, [a, b, c])
    if model == 3:  # row vector times matrix plus mean
        return [a * matrix[0][j] + b * matrix[1][j] + c * matrix[2][j] + mean[j] for j in range(3)]
    if model == 4:
        return mat3(YCOCG, [a, b, c])
    y = math.exp(a) - EPS
    if model == 9:
        return mat3(YUV, [y, b, c])
    if model == 10:
        return mat3(YUV, [y, math.copysign(EPS * math.exp(abs(b)), b), math.copysign(EPS * math.exp(abs(c)), c)])
    if model == 11:
        return mat3(YUV, [y, b * (y + EPS), c * (y + EPS)])
    if model == 12:
        return [math.exp(a) - EPS, math.exp(b) - EPS, math.exp(c) - EPS]
    raise AssertionError(model)


@pytest.mark.parametrize("model", [0, 1, 3, 4, 9, 10, 11, 12])
@pytest.mark.parametrize("fmt", ["e", "f", "d"])
def test_dfmf_hand_built_every_colour_model(tmp_path, model, fmt):
    mean, matrix = (0.1, -0.2, 0.3), [[0.6, 0.5, 0.2], [-0.3, 0.7, 0.1], [0.2, -0.1, 0.9]]
    path = tmp_path / "hand.btf"
    path.write_bytes(dfmf_bytes(model, fmt, mean=mean, matrix=[v for r in matrix for v in r]))
    btf = read_ubo2014(path)
    assert btf.data.shape == (1, 2, 1, 2, 3)
    got = np.asarray(btf.data)
    for light in range(2):
        for x in range(2):
            want = hand_rgb(model, hand_channels(light, x), mean, matrix)
            np.testing.assert_allclose(got[0, light, 0, x], want, rtol=2e-6, atol=1e-7)


def test_dfmf_cosine_flag_zero_multiplies_cos_theta_l(tmp_path):
    path = tmp_path / "nocos.btf"
    path.write_bytes(dfmf_bytes(model=0, cosine=0))
    btf = read_ubo2014(path)
    assert btf.meta["ubo2014"]["cosine_in_file"] is False
    for light in range(2):
        want = [v * math.cos(LIGHTS[light][0]) for v in hand_channels(light, 1)]
        np.testing.assert_allclose(btf.data[0, light, 0, 1], want, rtol=2e-6)
    # meta version 1 has no flag: read as "not included" (btflib's default), so the cosine is multiplied too
    path.write_bytes(dfmf_bytes(model=0, version=1))
    np.testing.assert_allclose(read_ubo2014(path).data[0, 1, 0, 0],
                               [v * math.cos(LIGHTS[1][0]) for v in hand_channels(1, 0)], rtol=2e-6)


def test_dfmf_truncation_and_directions(tmp_path):
    path = tmp_path / "t.btf"
    path.write_bytes(dfmf_bytes(model=0))
    btf = read_ubo2014(path, components=1)
    assert btf.meta["ubo2014"]["components"] == [1, 1, 1]
    assert btf.meta["ubo2014"]["components_in_file"] == [2, 1, 1]
    want_r = CH_U[0][1][0] * CH_SXV[0][0][0]  # first component only
    assert btf.data[0, 1, 0, 0, 0] == pytest.approx(want_r)
    assert btf.data[0, 1, 0, 0, 1] == pytest.approx(hand_channels(1, 0)[1])
    # directions as stored: theta/phi radians -> tangent-frame vectors, phi -2 rad wraps into [0, 360)
    np.testing.assert_allclose(btf.view_sampling.theta, [math.degrees(0.2)], rtol=1e-6)
    np.testing.assert_allclose(btf.light_sampling.phi[1], math.degrees(-2.0) + 360, rtol=1e-6)
    np.testing.assert_allclose(btf.lights[0], [math.sin(0.3) * math.cos(0.5), math.sin(0.3) * math.sin(0.5),
                                               math.cos(0.3)], rtol=1e-6)


def fmf_bytes(sig=b"!FMF12FCER", fmt="e", header_version=2, drr=0, cosine=1):
    """FMF: rows (v * nL + l) * 3 + c (6 rows), k = 2; U[row] = (row / 4, 1 - row / 8), SxV = [[1, .5], [-2, 1]]."""
    out = common(sig, cosine=cosine)
    if sig == b"!FMF12FCER":
        out += struct.pack("<B", header_version)
        if header_version >= 1:
            out += struct.pack("<I", drr)
        if header_version >= 2:
            out += struct.pack("<II", 2, 1) + struct.pack("<2e", 0.5, 0.25)  # a 2 x 1 height map
    u = [[r / 4, 1 - r / 8] for r in range(6)]
    out += struct.pack("<IB", 2, struct.calcsize(fmt)) + matrices(fmt, u, [[1.0, 0.5], [-2.0, 1.0]], size_byte=False)
    return out


@pytest.mark.parametrize("sig,hv", [(b"!FMF12FCER", 0), (b"!FMF12FCER", 1), (b"!FMF12FCER", 2),
                                    (b"!FMF06FCR", None), (b"!FMF06FC", None)])
@pytest.mark.parametrize("fmt", ["e", "f", "d"])
def test_fmf_hand_built(tmp_path, sig, hv, fmt):
    path = tmp_path / "f.btf"
    path.write_bytes(fmf_bytes(sig, fmt, header_version=hv or 0))
    btf = read_ubo2014(path)
    assert btf.meta["ubo2014"]["signature"] == sig.decode()
    got = np.asarray(btf.data)
    sxv = [[1.0, 0.5], [-2.0, 1.0]]
    for light in range(2):
        for x in range(2):
            for c in range(3):  # R, G, B in that order (not BGR)
                row = light * 3 + c
                want = row / 4 * sxv[x][0] + (1 - row / 8) * sxv[x][1]
                assert got[0, light, 0, x, c] == pytest.approx(want, rel=1e-6)


def test_fmf_dynamic_range_reduction(tmp_path):
    path = tmp_path / "drr.btf"
    path.write_bytes(fmf_bytes(fmt="f", header_version=1, drr=1))
    got = read_ubo2014(path).data[0, 1, 0, 0, 2]  # row 5: 5/4 * 1 + 3/8 * 0.5
    assert got == pytest.approx(math.exp(5 / 4 + 3 / 8 * 0.5) - EPS, rel=1e-6)


# --- round trips through our writer -----------------------------------------------------------------------
def small_dense(rng, nv=3, nl=4, h=3, w=5):
    dome = ubo2014()
    views = Sampling("v", dome.theta[:nv * 7:7], dome.phi[:nv * 7:7])
    lights = Sampling("l", dome.theta[1:nl * 11:11], dome.phi[1:nl * 11:11])
    return rng.uniform(0.05, 1.8, (nv, nl, h, w, 3)), views, lights  # > 1: HDR values must survive (no clamp)


@pytest.mark.parametrize("fmt,model", [("DFMF", m) for m in (0, 1, 3, 4, 9, 10, 11, 12)] + [("FMF", 0)])
@pytest.mark.parametrize("scalar_size,tol", [(2, 3e-3), (4, 2e-5), (8, 3e-7)])  # the output is float32
@pytest.mark.parametrize("cosine", [True, False])
def test_round_trip(tmp_path, rng, fmt, model, scalar_size, tol, cosine):
    data, views, lights = small_dense(rng)
    path = write_ubo2014(tmp_path / "r.btf", data, views, lights, fmt=fmt, colour_model=model,
                         scalar_size=scalar_size, cosine_in_data=cosine)
    btf = open_btf(path)
    assert detect_layout(path) == "ubo2014"
    assert btf.meta["ubo2014"]["cosine_in_file"] is cosine
    rel = tol * (20 if model == 10 else 1)  # Ulog/Vlog amplify the half-precision error by exp(|u|)
    np.testing.assert_allclose(np.asarray(btf.data), data, rtol=rel, atol=rel)
    assert np.asarray(btf.data).max() > 1.5


def test_round_trip_fmf_dynamic_range_and_signatures(tmp_path, rng):
    data, views, lights = small_dense(rng)
    for sig in ("!FMF12FCER", "!FMF06FCR", "!FMF06FC"):
        path = write_ubo2014(tmp_path / f"{sig[1:]}.btf", data, views, lights, fmt="FMF", signature=sig,
                             scalar_size=4, dynamic_range_reduction=int(sig == "!FMF12FCER"))
        np.testing.assert_allclose(np.asarray(read_ubo2014(path).data), data, rtol=3e-5, atol=3e-5)


def test_lazy_indexing_matches_numpy(tmp_path, rng):
    data, views, lights = small_dense(rng, nv=3, nl=4, h=4, w=5)
    btf = read_ubo2014(write_ubo2014(tmp_path / "i.btf", data, views, lights, scalar_size=8))
    keys = [(1,), (slice(None), 2), (..., 1), (0, slice(None), slice(1, 3)), (slice(None, None, -1), [3, 0], 2),
            ([0, 2], [1, 3]), (slice(None), slice(None), [3, 1, 1], slice(4, 0, -2), 2),
            (np.array([True, False, True]), -1, -1, -1), (2, 3, 1, 4, 0)]
    for key in keys:
        np.testing.assert_allclose(btf.data[key], data[key], rtol=3e-7, atol=1e-7, err_msg=str(key))
    np.testing.assert_allclose(btf.texels(1, 3), data[:, :, 1:3], rtol=3e-7)
    np.testing.assert_allclose(btf.texel_brdf(2, 4), data[:, :, 2, 4], rtol=3e-7)
    np.testing.assert_allclose(btf.reflectance_field(1), data[1], rtol=3e-7)
    with pytest.raises(IndexError):
        btf.data[3]


def test_truncation_round_trip(tmp_path, rng):
    data, views, lights = small_dense(rng)
    path = write_ubo2014(tmp_path / "k.btf", data, views, lights, components=[5, 3, 2], scalar_size=8)
    btf = read_ubo2014(path)
    assert btf.meta["ubo2014"]["components"] == [5, 3, 2]
    low = read_ubo2014(path, components=2)
    assert low.meta["ubo2014"]["components"] == [2, 2, 2]
    assert low.content_hash != btf.content_hash
    full_err = np.abs(np.asarray(btf.data) - data).mean()
    low_err = np.abs(np.asarray(low.data) - data).mean()
    assert low_err > full_err


def test_dome1_sampling_is_recognised(tmp_path, rng):
    dome = ubo2014()
    assert len(dome) == 151 and list(dome.ring_counts) == [1, 6, 12, 12, 12, 18, 18, 24, 24, 24]
    assert list(dome.ring_theta) == [0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75]
    assert list(dome.ring_offsets) == [0, 15, 0, 15, 0, 0, 7.5, 0, 7.5, 0]
    k = 2
    u = rng.normal(size=(151 * 151, k))
    sxv = rng.normal(size=(2 * 2, k))
    path = write_factors(tmp_path / "d.btf", dome, dome, 2, 2, [(None, u, sxv)] * 3, scalar_size=4)
    btf = read_ubo2014(path)
    assert btf.view_sampling.name == "ubo2014" and btf.light_sampling.name == "ubo2014"
    # measured directions within 2 degrees keep the ring structure (nearest-4 on Dome 1) and their own angles
    moved = np.deg2rad(np.stack([dome.theta + 0.3 * (dome.theta > 0), dome.phi], 1))
    btf2 = read_ubo2014(write_factors(tmp_path / "m.btf", moved, moved, 2, 2, [(None, u, sxv)] * 3))
    assert btf2.view_sampling.is_ring and btf2.view_sampling.name == "ubo2014-file"
    np.testing.assert_allclose(btf2.view_sampling.theta[5], dome.theta[5] + 0.3, atol=1e-4)


# --- bad input: one BTFFormatError naming the file --------------------------------------------------------
def bad(tmp_path, blob, match):
    path = tmp_path / "bad.btf"
    path.write_bytes(blob)
    with pytest.raises(BTFFormatError, match=match) as info:
        read_ubo2014(path)
    assert str(path) in str(info.value)


def test_truncated_and_trailing(tmp_path):
    good = dfmf_bytes()
    for cut in (5, 20, 300, len(good) - 60, len(good) - 1):
        bad(tmp_path, good[:cut], "truncated|signature|meta block")
    bad(tmp_path, good + b"\0\0\0", "3 trailing bytes")


def test_unknown_and_unsupported_colour_models(tmp_path):
    bad(tmp_path, dfmf_bytes(model=7), "unknown colour model 7")
    bad(tmp_path, dfmf_bytes(model=2), r"colour model 2 \(LAB\) is not supported")


def test_non_finite_components(tmp_path):
    blob = bytearray(dfmf_bytes(fmt="f"))
    nan = struct.pack("<f", float("nan"))
    blob[-4:] = nan  # last SxV value of channel 2
    bad(tmp_path, bytes(blob), "channel 2 SxV holds NaN or Inf")
    blob = bytearray(fmf_bytes(fmt="e"))
    blob[-2:] = struct.pack("<e", float("inf"))
    bad(tmp_path, bytes(blob), "FMF SxV holds NaN or Inf")


def test_unsupported_signatures(tmp_path):
    for sig in (b"!PVF06FCR", b"!PVF06FC", b"!BDIF06R2!"):
        bad(tmp_path, sig + b"\0" * 64, f"signature {sig.decode()} .* is not supported")
    bad(tmp_path, b"JUNKJUNKJUNK", "not a UBO2014 BTF file")
    path = tmp_path / "junk.btf"
    path.write_bytes(b"JUNK")
    with pytest.raises(BTFFormatError, match="not a UBO2014"):
        detect_layout(path)


def test_header_counts_checked_before_allocating(tmp_path):
    good = dfmf_bytes()
    meta_end = len(b"!DFMF08FCR") + len(meta_block())
    huge_views = good[:meta_end] + struct.pack("<I", 2**31) + good[meta_end + 4:]
    bad(tmp_path, huge_views, "truncated file: 2147483648 views")
    # a matrix header claiming more rows than views x lights
    blob = bytearray(good)
    first = blob.index(struct.pack("<BIII", 4, 2, 2, 2))
    blob[first:first + 13] = struct.pack("<BIII", 4, 2, 3, 2)
    bad(tmp_path, bytes(blob), "matrix is 3 x 2, the header implies 2 x 2")
    blob[first:first + 13] = struct.pack("<BIII", 3, 2, 2, 2)
    bad(tmp_path, bytes(blob), "scalar size 3")
    blob[first:first + 13] = struct.pack("<BIII", 4, 2**30, 2, 2)
    bad(tmp_path, bytes(blob), "truncated file: channel 0 factors")


def test_meta_size_mismatch(tmp_path):
    good = dfmf_bytes()
    off = len(b"!DFMF08FCR")
    (size,) = struct.unpack("<I", good[off:off + 4])
    bad(tmp_path, good[:off] + struct.pack("<I", size + 4) + good[off + 4:], "meta block says")


def test_content_hash_without_decoding(tmp_path, rng):
    from btfbench.data.io.native import verify_content

    data, views, lights = small_dense(rng)
    path = write_ubo2014(tmp_path / "h.btf", data, views, lights)
    btf = read_ubo2014(path)
    assert verify_content(btf) == btf.content_hash == read_ubo2014(path).content_hash  # what fit / run call
    assert btf.content_hash.startswith("sha256:")


# --- the fast decode --------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt,model,drr", [("DFMF", m, 0) for m in (0, 1, 3, 4, 9, 10, 11, 12)]
                         + [("FMF", 0, 0), ("FMF", 0, 1)])
@pytest.mark.parametrize("scalar_size", [2, 4, 8])
@pytest.mark.parametrize("cosine", [True, False])
def test_decode_equals_the_reference_decode(tmp_path, rng, fmt, model, drr, scalar_size, cosine):
    """The one-product decode (linear files) and the in-place planes (exp files) give btflib's step-by-step
    values to float32 rounding: |difference| <= 1e-6 of the block's largest value (0 for double factors)."""
    data, views, lights = small_dense(rng)
    path = write_ubo2014(tmp_path / "f.btf", data, views, lights, fmt=fmt, colour_model=model,
                         scalar_size=scalar_size, cosine_in_data=cosine, dynamic_range_reduction=drr)
    a = read_ubo2014(path).data
    assert a.linear is (model in (0, 1, 3, 4) and not drr)
    for key in ([np.arange(n) for n in a.shape[:4]], ([2, 0], [3, 1], [1], [4, 0, 2])):
        ref = a.decode_reference(*key)
        new = a.decode(*key)
        tol = 1e-6 * np.abs(ref).max() if scalar_size != 8 else 1e-12
        assert np.abs(new - ref).max() <= tol
    out = np.full((1,) + a.shape[1:], np.nan, np.float32)
    assert a.decode([1], *[np.arange(n) for n in a.shape[1:4]], out=out) is out
    np.testing.assert_array_equal(out, a.decode([1], *[np.arange(n) for n in a.shape[1:4]]))
    with pytest.raises(ValueError, match="C-contiguous float32"):
        a.decode([1], [0], [0], [0], out=np.zeros((1, 1, 1, 1, 3), np.float64))


def test_linear_factors_reproduce_the_values(tmp_path, rng):
    """value[v, l, y, x, :] = direction[v L + l] . (mix * texel[y W + x]), cosine and PCA mean included."""
    data, views, lights = small_dense(rng)
    path = write_ubo2014(tmp_path / "p.btf", data, views, lights, colour_model=3, scalar_size=8,
                         cosine_in_data=False)
    a = read_ubo2014(path).data
    lf = a.linear_factors()
    v_n, l_n, h, w, _ = a.shape
    d = lf.direction(np.arange(v_n * l_n))
    t = lf.texel(None)
    values = np.einsum("rj,jc,nj->rnc", d, lf.mix, t).reshape(a.shape)
    np.testing.assert_allclose(values, data, rtol=1e-6, atol=1e-6)
    c = lf.view_matrix(1, [0, 2])
    np.testing.assert_allclose((t @ c).reshape(h, w, 2, 3), np.moveaxis(data[1, [0, 2]], 0, 2), rtol=1e-6, atol=1e-6)
    log_file = write_ubo2014(tmp_path / "q.btf", data, views, lights, colour_model=9, scalar_size=4)
    assert read_ubo2014(log_file).data.linear_factors() is None


def test_stream_to_native_equals_the_decode_and_its_hash(tmp_path, rng):
    from btfbench.data.io.native import verify_content
    from btfbench.data.io.ubo2014 import stream_to_native

    data, views, lights = small_dense(rng)
    for model in (1, 9):
        btf = read_ubo2014(write_ubo2014(tmp_path / f"s{model}.btf", data, views, lights, colour_model=model,
                                         scalar_size=4))
        seen = []
        out = stream_to_native(btf, tmp_path / f"s{model}.btfn", progress=lambda i, n: seen.append((i, n)))
        store = open_btf(out)
        # the same values; the row blocking of the product (one view against all) may move the last bit
        np.testing.assert_allclose(np.asarray(store.data), np.asarray(btf.data), rtol=1e-6, atol=1e-6)
        verify_content(store)
        assert seen == [(i + 1, 3) for i in range(3)]


def test_stream_to_native_stops_on_a_non_finite_view(tmp_path, rng):
    from btfbench.data.io.ubo2014 import stream_to_native

    data, views, lights = small_dense(rng)
    path = write_ubo2014(tmp_path / "o.btf", data, views, lights, colour_model=12, scalar_size=4)
    btf = read_ubo2014(path)
    f = btf.data.header.factors[0]
    f.direction = np.array(f.direction, copy=True)
    f.direction[2 * 4:3 * 4] *= 1e4  # view 2 overflows in exp
    btf.data._cache.clear()
    with pytest.raises(BTFFormatError, match="view 2 decodes to non-finite values"), \
            np.errstate(over="ignore", invalid="ignore"):
        stream_to_native(btf, tmp_path / "o.btfn")
    assert not (tmp_path / "o.btfn").exists()
    assert not any(p.name.startswith(".o.btfn") for p in tmp_path.iterdir())


def test_value_bound_bounds_every_value(tmp_path, rng):
    data, views, lights = small_dense(rng)
    for model in (0, 1, 3, 4):
        a = read_ubo2014(write_ubo2014(tmp_path / f"b{model}.btf", data, views, lights, colour_model=model,
                                       scalar_size=2, cosine_in_data=False)).data
        bound = a.value_bound()
        assert np.abs(np.asarray(a)).max() <= bound < 50 * np.abs(data).max()
    log = read_ubo2014(write_ubo2014(tmp_path / "l.btf", data, views, lights, colour_model=12, scalar_size=4)).data
    assert log.value_bound() == float("inf")
