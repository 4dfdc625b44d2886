"""Synthesis step on the plane (Tong et al. 2002 sec. 5 restricted to a plane, as Meseth et al. 2003 sec. 6).

The output stores, per texel, **texture coordinates into the sample** (Tong's indirection), not values.
Texels are grown in scanline order; each new texel takes the sample position whose texton neighbourhood
best matches the already synthesised causal L-shaped neighbourhood::

    rows y-w .. y-1, columns x-w .. x+w     and     row y, columns x-w .. x-1      (2 w^2 + 2 w texels)

with cost ``sum_o dist_texton[T(src(p + o)), T((s + o) mod S)]`` over the synthesised neighbours ``p + o``
(the sample indexed toroidally with ``wrap = True`` for a tileable sample; by default only candidates whose
neighbourhood lies inside the sample are admitted).  Candidates ``s`` (no exhaustive search): the k-coherence
set (Tong et al. 2002; Ashikhmin 2001 for k = 1) of every neighbour -- the neighbour's source shifted back by
its offset, ``b = src(p + o) - o``, and the ``k - 1`` sample positions (more than ``w`` texels away from
``b``) whose full ``(2w+1)^2`` texton neighbourhoods are most similar to ``b``'s -- plus ``n_random``
uniformly random sample positions.  Two penalties (not in Tong et al.; see :func:`synthesize_index`) counter
the garbage growth of greedy scanline synthesis: over-used textons and over-used sample positions.  Among
equal costs the candidate continuing the most synthesised neighbours coherently wins (then the first one).

Vectorisation: with this L-shape, texel ``(y, x)`` depends only on texels with a smaller wavefront number
``t = x + (w + 1) y``, so all texels of one wavefront are solved at once, in ``W + (w + 1) (H - 1)`` numpy
steps instead of ``H W``.  Without the penalties this is exactly the scanline result (each texel's random
candidates are drawn up front from the seeded generator); the penalties' usage counts are updated once per
wavefront, i.e. they count the texels of earlier wavefronts instead of the earlier texels in scanline order.
"""

from __future__ import annotations

import numpy as np

from btfbench.data.texsynth.analysis import TextonAnalysis

__all__ = ["causal_offsets", "coherence_sets", "synthesize_index"]


def causal_offsets(half_width: int, dilations=(1,)) -> np.ndarray:
    """``[n, 2]`` ``(dy, dx)`` of the causal L-shaped neighbourhood (``2 w^2 + 2 w`` texels), row-major order.

    With several ``dilations`` ``d`` it is the union of the L-shapes scaled by each ``d`` (a sparse neighbourhood
    that also sees structure ``w * max(d)`` texels away; every offset keeps ``dx < (w + 1) |dy|`` or ``dy = 0,
    dx < 0``, so the wavefront order below stays valid).
    """
    w = int(half_width)
    offs = [(dy, dx) for dy in range(-w, 0) for dx in range(-w, w + 1)] + [(0, dx) for dx in range(-w, 0)]
    scaled = {(dy * d, dx * d) for d in dilations for dy, dx in offs}
    return np.array(sorted(scaled), dtype=np.int64)


def _full_window(half_width: int, dilations) -> np.ndarray:
    w = int(half_width)
    return np.array(sorted({(dy * d, dx * d) for d in dilations for dy in range(-w, w + 1)
                            for dx in range(-w, w + 1)}), dtype=np.int64)


def _shift_table(size: int, offsets: np.ndarray) -> np.ndarray:
    """``[n_offsets, S*S]``: flat index of ``(s + o) mod S`` for every flat sample position ``s``."""
    yy, xx = np.divmod(np.arange(size * size), size)
    return ((yy[None, :] + offsets[:, :1]) % size) * size + (xx[None, :] + offsets[:, 1:]) % size


def _inside(size: int, y_range, x_range) -> np.ndarray:
    """``[S*S]`` bool: flat positions with ``y`` in ``[y_range)`` and ``x`` in ``[x_range)``."""
    yy, xx = np.divmod(np.arange(size * size), size)
    return (yy >= y_range[0]) & (yy < y_range[1]) & (xx >= x_range[0]) & (xx < x_range[1])


def coherence_sets(analysis: TextonAnalysis, k: int, half_width: int, wrap: bool = True, dilations=(1,),
                   chunk: int = 512) -> np.ndarray:
    """``[S*S, k]`` k-coherence sets: each sample position first, then its ``k - 1`` nearest positions.

    Similarity = sum of texton distances over the full ``(2w+1)^2`` toroidal window (union over ``dilations``,
    as in :func:`causal_offsets`), computed as the squared
    Euclidean distance between concatenated texton centres (identical to summing the texton distance matrix).
    Positions within ``w`` texels (Chebyshev, toroidal) of the set's own position are excluded; with
    ``wrap = False`` the others are chosen among positions whose window lies inside the sample.
    """
    s = analysis.size
    n = s * s
    w = int(half_width)
    window = _full_window(w, dilations)
    reach = w * max(dilations)
    shifted = _shift_table(s, window)  # [n_win, N]
    labels = analysis.labels.reshape(-1)
    vec = analysis.centres[labels[shifted]].transpose(1, 0, 2).reshape(n, -1)  # [N, n_win * m]
    sq = np.einsum("ij,ij->i", vec, vec)
    targets = np.ones(n, bool) if wrap else _inside(s, (reach, s - reach), (reach, s - reach))
    ry, rx = np.divmod(np.arange(n), s)
    k = int(min(max(k, 1), int(targets.sum()) + 1))
    out = np.empty((n, k), dtype=np.int64)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        d = sq[start:stop, None] + sq[None, :] - 2 * vec[start:stop] @ vec.T
        rows = np.arange(stop - start)
        d[:, ~targets] = np.inf
        # Immediate neighbours are trivially similar in smooth regions; as candidates they would copy a texel
        # next to itself (streaks), so the set holds only positions at least w + 1 texels away.
        ddy = np.abs(ry[start:stop, None] - ry[None, :])
        ddx = np.abs(rx[start:stop, None] - rx[None, :])
        near = (np.minimum(ddy, s - ddy) <= w) & (np.minimum(ddx, s - ddx) <= w)
        d[near] = np.inf
        d[rows, np.arange(start, stop)] = -np.inf  # the position itself leads its own set
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (stop - start, 1))
        pd = d[rows[:, None], part]
        order = np.lexsort((part, pd), axis=1)  # by distance, then by position (deterministic ties)
        out[start:stop] = part[rows[:, None], order]
    return out


def synthesize_index(analysis: TextonAnalysis, height: int, width: int, seed: int = 0, half_width: int = 2,
                     k: int = 4, n_random: int = 2, wrap: bool = False,
                     histogram_weight: float = 1.0, reuse_weight: float = 1.0, dilations=(1,)) -> np.ndarray:
    """Index texture ``[height, width, 2]`` int16 of ``(y, x)`` coordinates into the ``S x S`` sample.

    ``wrap``: the sample is tileable (a periodic tile), so its toroidal neighbourhoods are real.  With the
    default ``False`` (a crop of a larger surface) a candidate is admitted only if its causal neighbourhood
    lies inside the sample: otherwise copying across the crop border would look free to the cost while
    being a visible seam, and the output would degenerate to a plain repetition of the crop.
    ``histogram_weight`` (``lambda``; 0 = plain greedy matching): texton histogram penalty against garbage
    growth, ``lambda * mean(dist_texton) * max(0, f_out(t) / f_sample(t) - 1)`` added to a candidate of texton
    ``t``, with ``f_out`` the frequency of ``t`` among the texels synthesised so far (a prior of 100 texels at the
    sample's frequencies) -- without it a uniform region of the sample, which matches itself at zero cost,
    spreads over the output (measured: knitted wool).  ``reuse_weight`` (``mu``): the same for sample
    *positions*, ``mu * mean(dist_texton) * max(0, (c(s) + 4) / (e + 4) - 1)`` with ``c(s)`` the uses of
    position ``s`` so far and ``e`` its expected uses (texels so far / admissible positions); it stops a row
    from re-copying the row above from the same sources (vertical streaks, measured: proposte).
    Deterministic for ``seed`` (and the analysis).  See the module docstring for the algorithm.
    """
    s = analysis.size
    n = s * s
    if s > np.iinfo(np.int16).max:
        raise ValueError(f"sample size {s} does not fit int16 coordinates")
    w = int(half_width)
    dilations = tuple(int(d) for d in dilations)
    reach = w * max(dilations)  # farthest neighbour offset, per axis
    if not wrap and s < 2 * reach + 2:
        raise ValueError(f"sample size {s} too small for a non-wrapping neighbourhood reaching {reach} texels")
    offsets = causal_offsets(w, dilations)
    n_off = len(offsets)
    shift = _shift_table(s, offsets)  # [n_off, N]
    labels = analysis.labels.reshape(-1)
    dist = analysis.distances
    knn = coherence_sets(analysis, k, w, wrap=wrap, dilations=dilations)
    allowed = np.ones(n, bool) if wrap else _inside(s, (reach, s), (reach, s - reach))
    allowed_ids = np.flatnonzero(allowed)
    positive = dist[dist > 0]
    # A tie-breaker only: 1e-6 of the smallest texton step.
    tie = 1e-6 * float(positive.min()) / (n_off + 1) if positive.size else 0.0
    rng = np.random.default_rng(seed)
    # The padding (reach rows above, reach columns each side) holds random sources: it seeds candidate
    # generation (that is how texel (0, 0) starts from a random texel) but never counts in a cost.
    src = rng.integers(n, size=(height + reach, width + 2 * reach))
    valid = np.zeros((height + reach, width + 2 * reach), dtype=bool)
    random_cands = allowed_ids[rng.integers(len(allowed_ids), size=(height, width, n_random))]

    yy, xx = np.mgrid[0:height, 0:width]
    wave = (xx + (w + 1) * yy).reshape(-1)
    order = np.argsort(wave, kind="stable")
    bounds = np.flatnonzero(np.diff(wave[order])) + 1
    oy, ox = offsets[:, 0], offsets[:, 1]
    # Neighbour's source shifted back by its offset: flat (b_y, b_x) = src - o (mod S), via the table of -o.
    back = _shift_table(s, -offsets)  # [n_off, N]
    off_ids = np.arange(n_off)
    f_sample = np.bincount(labels, minlength=len(dist)) / n
    counts = np.zeros(len(dist))
    prior = 100.0
    penalty_scale = float(histogram_weight) * float(dist.mean())
    reuse_scale = float(reuse_weight) * float(dist.mean())
    uses = np.zeros(n)
    reuse_prior = 4.0
    done = 0
    for group in np.split(order, bounds):
        py, px = yy.reshape(-1)[group] + reach, xx.reshape(-1)[group] + reach
        ny, nx = py[:, None] + oy[None, :], px[:, None] + ox[None, :]
        nsrc = src[ny, nx]                                   # [P, n_off] flat sample positions
        nval = valid[ny, nx]                                 # [P, n_off]
        base = back[off_ids[None, :], nsrc]                  # [P, n_off]
        cands = np.concatenate([knn[base].reshape(len(group), -1),
                                random_cands[py - reach, px - reach]], axis=1)  # [P, C]
        cand_tex = labels[shift[off_ids[None, None, :], cands[:, :, None]]]  # [P, C, n_off]
        ntex = labels[nsrc]                                  # [P, n_off]
        cost = (dist[ntex[:, None, :], cand_tex] * nval[:, None, :]).sum(axis=2)  # [P, C]
        cost[~allowed[cands]] = np.inf  # random candidates are always allowed, so a finite minimum exists
        if penalty_scale > 0:
            f_out = (counts + prior * f_sample) / (done + prior)
            over = np.maximum(f_out / np.maximum(f_sample, 1e-12) - 1.0, 0.0)
            cost = cost + penalty_scale * over[labels[cands]]
        if reuse_scale > 0:
            expected = done / len(allowed_ids)
            cost = cost + reuse_scale * np.maximum((uses[cands] + reuse_prior) / (expected + reuse_prior) - 1.0, 0.0)
        # Equal texton costs are common (flat regions, repeated textons); break ties towards the candidate
        # that continues the most synthesised neighbours coherently, not towards whichever comes first.
        support = ((cands[:, :, None] == base[:, None, :]) & nval[:, None, :]).sum(axis=2)
        best = cands[np.arange(len(group)), np.argmin(cost - tie * support, axis=1)]
        src[py, px] = best
        valid[py, px] = True
        np.add.at(counts, labels[best], 1.0)
        np.add.at(uses, best, 1.0)
        done += len(group)
    flat = src[reach:, reach:reach + width]
    return np.stack(np.divmod(flat, s), axis=-1).astype(np.int16)
