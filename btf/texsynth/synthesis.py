"""Synthesis step on the plane (Tong et al. 2002 sec. 5 restricted to a plane, as Meseth et al. 2003 sec. 6).

The output stores, per texel, **texture coordinates into the sample** (Tong's indirection), not values.
Texels are grown in scanline order; each new texel takes the sample position whose texton neighbourhood
best matches the already synthesised causal L-shaped neighbourhood::

    rows y-w .. y-1, columns x-w .. x+w     and     row y, columns x-w .. x-1      (2 w^2 + 2 w texels)

with cost ``sum_o dist_texton[T(src(p + o)), T((s + o) mod S)]`` over the synthesised neighbours ``p + o``
(sample indexed toroidally).  Candidates ``s`` (no exhaustive search): the k-coherence set (Tong et al. 2002;
Ashikhmin 2001 for k = 1) of every neighbour -- the neighbour's source shifted back by its offset,
``b = src(p + o) - o``, and the ``k - 1`` sample positions whose full ``(2w+1)^2`` texton neighbourhoods are
most similar to ``b``'s -- plus ``n_random`` uniformly random sample positions.  Ties go to the first
candidate (coherent ones come first).

Vectorisation: with this L-shape, texel ``(y, x)`` depends only on texels with a smaller wavefront number
``t = x + (w + 1) y``, so all texels of one wavefront are solved at once.  This is *exactly* the scanline
result (each texel's random candidates are drawn up front from the seeded generator), in
``W + (w + 1) (H - 1)`` numpy steps instead of ``H W``.
"""

from __future__ import annotations

import numpy as np

from .analysis import TextonAnalysis

__all__ = ["causal_offsets", "coherence_sets", "synthesize_index"]


def causal_offsets(half_width: int) -> np.ndarray:
    """``[2 w^2 + 2 w, 2]`` ``(dy, dx)`` of the causal L-shaped neighbourhood, row-major order."""
    w = int(half_width)
    offs = [(dy, dx) for dy in range(-w, 0) for dx in range(-w, w + 1)] + [(0, dx) for dx in range(-w, 0)]
    return np.array(offs, dtype=np.int64)


def _shift_table(size: int, offsets: np.ndarray) -> np.ndarray:
    """``[n_offsets, S*S]``: flat index of ``(s + o) mod S`` for every flat sample position ``s``."""
    yy, xx = np.divmod(np.arange(size * size), size)
    return ((yy[None, :] + offsets[:, :1]) % size) * size + (xx[None, :] + offsets[:, 1:]) % size


def coherence_sets(analysis: TextonAnalysis, k: int, half_width: int, chunk: int = 512) -> np.ndarray:
    """``[S*S, k]`` k-coherence sets: each sample position first, then its ``k - 1`` nearest positions.

    Similarity = sum of texton distances over the full ``(2w+1)^2`` toroidal window, computed as the squared
    Euclidean distance between concatenated texton centres (identical to summing the texton distance matrix).
    """
    s = analysis.size
    n = s * s
    w = int(half_width)
    window = np.array([(dy, dx) for dy in range(-w, w + 1) for dx in range(-w, w + 1)], dtype=np.int64)
    shifted = _shift_table(s, window)  # [n_win, N]
    labels = analysis.labels.reshape(-1)
    vec = analysis.centres[labels[shifted]].transpose(1, 0, 2).reshape(n, -1)  # [N, n_win * m]
    sq = np.einsum("ij,ij->i", vec, vec)
    k = int(min(max(k, 1), n))
    out = np.empty((n, k), dtype=np.int64)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        d = sq[start:stop, None] + sq[None, :] - 2 * vec[start:stop] @ vec.T
        rows = np.arange(stop - start)
        d[rows, np.arange(start, stop)] = -np.inf  # the position itself leads its own set
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (stop - start, 1))
        pd = d[rows[:, None], part]
        order = np.lexsort((part, pd), axis=1)  # by distance, then by position (deterministic ties)
        out[start:stop] = part[rows[:, None], order]
    return out


def synthesize_index(analysis: TextonAnalysis, height: int, width: int, seed: int = 0, half_width: int = 2,
                     k: int = 4, n_random: int = 2) -> np.ndarray:
    """Index texture ``[height, width, 2]`` int16 of ``(y, x)`` coordinates into the ``S x S`` sample.

    Deterministic for ``seed`` (and the analysis).  See the module docstring for the algorithm.
    """
    s = analysis.size
    n = s * s
    if s > np.iinfo(np.int16).max:
        raise ValueError(f"sample size {s} does not fit int16 coordinates")
    w = int(half_width)
    offsets = causal_offsets(w)
    n_off = len(offsets)
    shift = _shift_table(s, offsets)  # [n_off, N]
    labels = analysis.labels.reshape(-1)
    dist = analysis.distances
    knn = coherence_sets(analysis, k, w)
    rng = np.random.default_rng(seed)
    # The padding (w rows above, w columns each side) holds random sources: it seeds candidate generation
    # (that is how texel (0, 0) starts from a random texel) but never counts in a cost.
    src = rng.integers(n, size=(height + w, width + 2 * w))
    valid = np.zeros((height + w, width + 2 * w), dtype=bool)
    random_cands = rng.integers(n, size=(height, width, n_random))

    yy, xx = np.mgrid[0:height, 0:width]
    wave = (xx + (w + 1) * yy).reshape(-1)
    order = np.argsort(wave, kind="stable")
    bounds = np.flatnonzero(np.diff(wave[order])) + 1
    oy, ox = offsets[:, 0], offsets[:, 1]
    # Neighbour's source shifted back by its offset: flat (b_y, b_x) = src - o (mod S), via the table of -o.
    back = _shift_table(s, -offsets)  # [n_off, N]
    off_ids = np.arange(n_off)
    for group in np.split(order, bounds):
        py, px = yy.reshape(-1)[group] + w, xx.reshape(-1)[group] + w
        ny, nx = py[:, None] + oy[None, :], px[:, None] + ox[None, :]
        nsrc = src[ny, nx]                                   # [P, n_off] flat sample positions
        nval = valid[ny, nx]                                 # [P, n_off]
        base = back[off_ids[None, :], nsrc]                  # [P, n_off]
        cands = np.concatenate([knn[base].reshape(len(group), -1),
                                random_cands[py - w, px - w]], axis=1)  # [P, C]
        cand_tex = labels[shift[off_ids[None, None, :], cands[:, :, None]]]  # [P, C, n_off]
        ntex = labels[nsrc]                                  # [P, n_off]
        cost = (dist[ntex[:, None, :], cand_tex] * nval[:, None, :]).sum(axis=2)  # [P, C]
        best = cands[np.arange(len(group)), np.argmin(cost, axis=1)]
        src[py, px] = best
        valid[py, px] = True
    flat = src[w:, w:w + width]
    return np.stack(np.divmod(flat, s), axis=-1).astype(np.int16)
