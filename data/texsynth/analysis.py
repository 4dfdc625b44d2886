"""Analysis step of Tong et al. 2002 as used by Meseth et al. 2003 section 6: appearance vectors -> textons.

The sample crop ``data[:, :, y0:y0+S, x0:x0+S, :]`` is treated as a 2D texture whose entry at texel ``(y, x)``
is the texel's appearance vector: all ``V x L`` measurements (RGB, or luminance Y), ``D = V * L * C`` long.
It is reduced to its ``m`` most significant dimensions by PCA, clustered into ``r`` textons with k-means
(Leung & Malik 2001 textons, as in Tong et al.), the ``r x r`` texton distance matrix is precomputed and
every texel gets its nearest texton.

Memory: the crop is read view by view (``[L, S, S, 3]`` at a time).  The PCA is a randomized range finder
with subspace iterations (Halko, Martinsson, Tropp 2011, algorithms 4.3/4.4) on the texel-by-feature matrix
``X [N, D]`` (``N = S * S``): every pass streams the views and keeps only ``[N, m + p]`` and ``[m + p]^2``
matrices, so a UBO2003 crop (D = 19683) never sits in memory as a whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from btfbench.data.colour import luminance

__all__ = ["TextonAnalysis", "analyse_sample", "appearance_blocks", "streamed_pca", "kmeans"]


def appearance_blocks(btf, origin: tuple[int, int], size: int, features: str = "rgb"):
    """Yield one ``[N, L * C]`` float64 block per view of the crop (texels in row-major ``(y, x)`` order).

    ``features``: ``"rgb"`` (C = 3, linear RGB) or ``"luminance"`` (C = 1, Y from :func:`btfbench.data.colour.luminance`).
    """
    y0, x0 = origin
    n = size * size
    for v in range(btf.n_views):
        # [L, S, S, 3]; a store's crop of every light's image is read from its file (no mapped pages kept)
        block = btf.subset(views=[v], y=slice(y0, y0 + size), x=slice(x0, x0 + size)).data[0]
        if features == "luminance":
            block = luminance(block)[..., None]
        elif features != "rgb":
            raise ValueError(f"features must be 'rgb' or 'luminance', got {features!r}")
        yield block.reshape(block.shape[0], n, -1).transpose(1, 0, 2).reshape(n, -1).astype(np.float64)


def streamed_pca(blocks_factory, m: int, seed: int, oversample: int = 8, power_iters: int = 2):
    """Top-``m`` principal component scores of ``X = [X_0 | X_1 | ...]`` given block by block.

    ``blocks_factory()`` returns a fresh iterator over the column blocks ``X_v [N, d_v]`` (called
    ``1 + power_iters`` times: one pass per call).  Centering by the column means is implicit.

    Returns ``(scores [N, m'], explained, total_variance)``: ``scores = U_m S_m`` (so Euclidean distances
    between rows approximate distances between the centred appearance vectors, projected on the top
    ``m' = min(m, N)`` components), ``explained`` = fraction of the total variance they hold.
    """
    rng = np.random.default_rng(seed)
    y_sketch = None
    col_sums = []
    total_sq = 0.0
    n = None
    for block in blocks_factory():  # pass 1: X Omega and the column means
        n = block.shape[0]
        k = min(m + oversample, n)
        omega = rng.standard_normal((block.shape[1], k))
        y_sketch = block @ omega if y_sketch is None else y_sketch + block @ omega
        col_sums.append((block.sum(axis=0), omega))
        total_sq += float(np.einsum("ij,ij->", block, block))
    means = [s / n for s, _ in col_sums]
    y_sketch -= sum(mu @ om for mu, (_, om) in zip(means, col_sums))[None, :]
    total_var = total_sq - n * sum(float(mu @ mu) for mu in means)
    q, _ = np.linalg.qr(y_sketch)
    gram = None
    for _ in range(max(1, power_iters)):
        # Fused pass: Y = Xc Xc^T Q (next subspace) and Z^T Z = Q^T Xc Xc^T Q (the small SVD of Q^T Xc).
        y_next = np.zeros_like(q)
        gram = np.zeros((q.shape[1], q.shape[1]))
        for block, mu in zip(blocks_factory(), means):
            centred = block - mu
            z = centred.T @ q
            y_next += centred @ z
            gram += z.T @ z
        q_new, _ = np.linalg.qr(y_next)
        q_prev, q = q, q_new
    # gram belongs to the last Q used in the loop (q_prev); its eigenvectors rotate Q onto the singular basis.
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    evecs = evecs[:, order]
    m_eff = min(m, evals.shape[0])
    scores = q_prev @ evecs[:, :m_eff] * np.sqrt(evals[:m_eff])[None, :]
    explained = float(evals[:m_eff].sum() / total_var) if total_var > 0 else 1.0
    return scores, explained, float(total_var)


def kmeans(points, r: int, seed: int, max_iter: int = 100):
    """Seeded k-means (k-means++ seeding, Lloyd iterations) of ``points [N, m]`` into at most ``r`` clusters.

    Seeding stops early when every point already coincides with a centre (a texture with fewer than ``r``
    distinct appearance vectors gets exactly one texton per distinct vector).  Empty clusters are re-seeded
    with the point farthest from its centre.  Returns ``(centres [r', m], labels [N])``.
    """
    x = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    n = x.shape[0]
    sq = np.einsum("ij,ij->i", x, x)
    first = int(rng.integers(n))
    centres = [x[first]]
    d2 = np.maximum(sq - 2 * x @ x[first] + sq[first], 0.0)
    scale = float(d2.sum())
    while len(centres) < min(r, n):
        total = float(d2.sum())
        if total <= 1e-12 * max(scale, 1e-300):
            break
        pick = int(rng.choice(n, p=d2 / total))
        centres.append(x[pick])
        d2 = np.minimum(d2, np.maximum(sq - 2 * x @ x[pick] + sq[pick], 0.0))
    c = np.array(centres)
    labels = np.full(n, -1)
    for _ in range(max_iter):
        dist = np.maximum(sq[:, None] - 2 * x @ c.T + np.einsum("ij,ij->i", c, c)[None, :], 0.0)
        new = np.argmin(dist, axis=1)
        counts = np.bincount(new, minlength=len(c))
        for j in np.flatnonzero(counts == 0):
            far = int(np.argmax(dist[np.arange(n), new]))
            new[far] = j
            dist[far, :] = 0.0
        if np.array_equal(new, labels):
            break
        labels = new
        sums = np.zeros_like(c)
        np.add.at(sums, labels, x)
        c = sums / np.bincount(labels, minlength=len(c))[:, None]
    return c, labels


@dataclass
class TextonAnalysis:
    """Result of the analysis step for an ``S x S`` sample.

    ``features``: ``[S, S, m]`` PCA scores; ``centres``: ``[r, m]`` texton centres; ``labels``: ``[S, S]``
    texton of each texel; ``distances``: ``[r, r]`` squared Euclidean distances between texton centres
    (the precomputed texton similarities); ``explained``: variance fraction kept by the ``m`` components.
    """

    features: np.ndarray
    centres: np.ndarray
    labels: np.ndarray
    distances: np.ndarray
    explained: float
    origin: tuple[int, int]
    size: int

    @property
    def n_textons(self) -> int:
        return int(self.centres.shape[0])


def analyse_sample(btf, origin: tuple[int, int] = (0, 0), size: int = 64, dims: int = 16, textons: int = 128,
                   seed: int = 0, features: str = "rgb") -> TextonAnalysis:
    """PCA to ``dims`` dimensions, k-means into ``textons`` textons, texton distances (Tong et al. 2002 sec. 4).

    ``origin`` ``(y0, x0)`` and ``size`` select the sample crop of ``btf``; raises ``ValueError`` if it does
    not fit.
    """
    y0, x0 = (int(origin[0]), int(origin[1]))
    if size < 2 or y0 < 0 or x0 < 0 or y0 + size > btf.height or x0 + size > btf.width:
        raise ValueError(f"sample crop {size}x{size} at (y, x) = ({y0}, {x0}) does not fit the "
                         f"{btf.height}x{btf.width} BTF")
    scores, explained, _ = streamed_pca(lambda: appearance_blocks(btf, (y0, x0), size, features), dims, seed)
    centres, labels = kmeans(scores, textons, seed + 1)
    cc = np.einsum("ij,ij->i", centres, centres)
    distances = np.maximum(cc[:, None] + cc[None, :] - 2 * centres @ centres.T, 0.0)
    np.fill_diagonal(distances, 0.0)
    return TextonAnalysis(features=scores.reshape(size, size, -1), centres=centres,
                          labels=labels.reshape(size, size), distances=distances, explained=explained,
                          origin=(y0, x0), size=int(size))
