"""Cube maps of the 4-nearest interpolation ids and weights (Meseth et al. 2003, sections 5.2 and 5.4).

For every texel of a cube map indexed by a direction in the tangent frame (z = normal), the 4 nearest
measured directions and their bilinear weights are precomputed with :func:`btfbench.data.directions.nearest4`.  As in
the paper two RGBA cube maps hold the four pairs: ``A = (id0, w0, id1, w1)``, ``B = (id2, w2, id3, w3)``.
Ids are stored as float32 (exact below 2^24) and sampled with NEAREST filtering so they stay integers.

Directions below the horizon are folded onto it by ``nearest4`` itself (z clamped to 0), so the lower faces
of the cube are valid too.

Texels whose footprint contains a measured direction store that direction alone (weight 1): a render at a
measured view (or light) then reproduces the measured reflectance field exactly instead of being off by the
half-texel sampling error (the pole direction (0, 0, 1) sits on a texel corner of the +Z face, for example).

Face order and (s, t) parametrisation follow the OpenGL cube-map rule (GL 4.5 spec, table 8.19):
faces +X, -X, +Y, -Y, +Z, -Z; texel (row j, column i) of a face has s = (i + 0.5)/R, t = (j + 0.5)/R.
"""

from __future__ import annotations

import numpy as np

from btfbench.data.directions import Sampling, nearest4

__all__ = ["cube_directions", "direction_to_cube", "interpolation_cubemaps", "cube_texels", "cube_lookup", "FACES"]

FACES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")


def _face_vectors(face: int, sc, tc):
    one = np.ones_like(sc)
    return {
        0: (one, -tc, -sc),
        1: (-one, -tc, sc),
        2: (sc, one, tc),
        3: (sc, -one, -tc),
        4: (sc, -tc, one),
        5: (-sc, -tc, -one),
    }[face]


def cube_directions(resolution: int) -> np.ndarray:
    """Unit directions of the texel centres, ``[6, R, R, 3]`` (face, row j = t, column i = s)."""
    r = int(resolution)
    c = (np.arange(r) + 0.5) / r * 2.0 - 1.0
    sc, tc = np.meshgrid(c, c)  # sc varies along columns, tc along rows
    dirs = np.stack([np.stack(_face_vectors(f, sc, tc), axis=-1) for f in range(6)])
    return dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)


def direction_to_cube(vectors, eps: float = 1e-9):
    """Faces and (s, t) in [0, 1] where a direction lands; ``[N, 3]`` -> list of ``(n, face, s, t)``.

    A direction on a face edge (a tie of the major axis, e.g. theta = 45 deg, phi = 0) is listed on every
    face it touches, because which face the sampler picks for a tie is implementation-defined.
    """
    v = np.asarray(vectors, dtype=np.float64)
    ma = np.abs(v).max(axis=1)
    out = []
    # (face, major axis, sign, sc, tc) with sc, tc given as (component, sign)
    table = [(0, 0, 1, (2, -1), (1, -1)), (1, 0, -1, (2, 1), (1, -1)), (2, 1, 1, (0, 1), (2, 1)),
             (3, 1, -1, (0, 1), (2, -1)), (4, 2, 1, (0, 1), (1, -1)), (5, 2, -1, (0, -1), (1, -1))]
    for n in range(len(v)):
        for face, axis, sign, (ca, sa), (cb, sb) in table:
            if sign * v[n, axis] >= ma[n] - eps and ma[n] > 0:
                s = (sa * v[n, ca] / ma[n] + 1.0) / 2.0
                t = (sb * v[n, cb] / ma[n] + 1.0) / 2.0
                out.append((n, face, s, t))
    return out


def _containing(coord: float, r: int, eps: float = 1e-6) -> list[int]:
    x = coord * r
    cells = {int(np.clip(np.floor(x), 0, r - 1))}
    if abs(x - np.round(x)) < eps:  # on a texel border: both sides may be sampled
        cells |= {int(np.clip(np.round(x) - 1, 0, r - 1)), int(np.clip(np.round(x), 0, r - 1))}
    return sorted(cells)


_CACHE: dict = {}


def interpolation_cubemaps(sampling: Sampling, resolution: int = 128, snap: bool = True) -> np.ndarray:
    """The two RGBA cube maps of ``sampling``'s 4-nearest ids and weights, ``[2, 6, R, R, 4]`` float32.

    ``[0]`` holds ``(id0, w0, id1, w1)``, ``[1]`` holds ``(id2, w2, id3, w3)``; weights sum to 1 in every
    texel.  ``snap``: texels containing a measured direction store it with weight 1 (module docstring).
    Results are cached per (directions, ring structure, resolution, snap) and returned read-only.
    """
    key = (sampling.vectors.tobytes(), None if sampling.ring_counts is None else
           (np.asarray(sampling.ring_counts).tobytes(), np.asarray(sampling.ring_offsets).tobytes()),
           int(resolution), bool(snap))
    if key not in _CACHE:
        if len(_CACHE) > 8:
            _CACHE.clear()
        maps = _build(sampling, int(resolution), snap)
        maps.flags.writeable = False
        _CACHE[key] = maps
    return _CACHE[key]


def _build(sampling: Sampling, r: int, snap: bool) -> np.ndarray:
    dirs = cube_directions(r)
    ids, w = nearest4(sampling, dirs.reshape(-1, 3))
    ids = ids.reshape(6, r, r, 4).astype(np.float64)
    w = w.reshape(6, r, r, 4)
    if snap:
        for n, face, s, t in direction_to_cube(sampling.vectors):
            for j in _containing(t, r):
                for i in _containing(s, r):
                    ids[face, j, i] = n
                    w[face, j, i] = (1.0, 0.0, 0.0, 0.0)
    pairs = np.stack([ids, w], axis=-1).reshape(6, r, r, 8)  # id0, w0, id1, w1, ...
    return np.stack([pairs[..., :4], pairs[..., 4:]]).astype(np.float32)


def cube_texels(vectors, resolution: int):
    """``(face, row, column)`` ``[N]`` of the cube-map texel a NEAREST lookup of ``vectors`` ``[N, 3]`` reads.

    A CPU model of the sampler (GL 4.5 spec, 8.13): the major axis picks the face (ties resolved towards x,
    then y, which a driver may do differently -- only exact ties, measure zero), then (s, t) -> texel.
    """
    v = np.asarray(vectors, np.float64)
    a = np.abs(v)
    axis = np.where((a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2]), 0, np.where(a[:, 1] >= a[:, 2], 1, 2))
    neg = v[np.arange(len(v)), axis] < 0
    face = 2 * axis + neg
    x, y, z = v.T
    sc = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-z, z, x, x, x], -x)
    tc = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-y, -y, z, -z, -y], -y)
    ma = a[np.arange(len(v)), axis]
    r = int(resolution)
    col = np.clip(np.floor((sc / ma + 1) / 2 * r), 0, r - 1).astype(np.int64)
    row = np.clip(np.floor((tc / ma + 1) / 2 * r), 0, r - 1).astype(np.int64)
    return face, row, col


def cube_lookup(maps: np.ndarray, vectors):
    """``(ids [..., 4] int64, weights [..., 4])`` read from :func:`interpolation_cubemaps` output ``maps``."""
    v = np.asarray(vectors, np.float64)
    shape = v.shape[:-1]
    face, row, col = cube_texels(v.reshape(-1, 3), maps.shape[2])
    a, b = maps[0, face, row, col], maps[1, face, row, col]
    ids = np.stack([a[:, 0], a[:, 2], b[:, 0], b[:, 2]], -1).astype(np.int64)
    w = np.stack([a[:, 1], a[:, 3], b[:, 1], b[:, 3]], -1).astype(np.float64)
    return ids.reshape(shape + (4,)), w.reshape(shape + (4,))
