"""The ``pca`` and ``raw`` fits straight from a linear low-rank form (:mod:`btfbench.data.lowrank`), no decode pass.

A UBO2014 file with a linear decode (DFMF RGB / YUV / PCA / YCoCg, FMF without dynamic-range reduction) gives
every value as ``direction[v L + l] . (mix[:, ch] * texel[x])`` (``K`` terms, :class:`LinearFactors`).
:meth:`btfbench.models.pca.PCA.fit_stream` and :meth:`btfbench.models.raw.Raw.fit_stream` call the functions
here for such data; files whose decode applies ``exp`` (logarithmic colour models, dynamic-range reduction) are
not low rank in their values and go through the decoded texel-row chunks as any other BTF.

**pca** (the model's definition: per view, the luminance ``Y [N, L']`` of the fitted lights, mean-centred over
the ``N`` texels, population covariance, its leading eigenvectors): with ``Dy = direction_v * (mix @ w_Y)``
``[L', K]`` (``w_Y`` the Rec.709 luminance weights; the light cosine is already in ``direction``) and the
texel factor ``T [N, K]``, ``Y = T Dy^T``, so

    mean = Dy tbar,   cov = Dy G Dy^T,   G = (T - tbar)^T (T - tbar) / N   (``K x K``, once per file),

the basis is the top ``c`` eigenvectors of that ``L' x L'`` matrix (as in the decoded fit), the weights are
``(T - tbar) (basis Dy)^T`` and the per-texel loss (mean squared residual over the fitted lights) is the
quadratic form ``(t - tbar)^T R^T R (t - tbar) / L'`` with ``R = Dy - basis^T basis Dy``; the field colour is
``mean_l rgb / mean_l Y`` from the light-averaged direction row.  Everything is float64 and equal to the
decoded fit up to its float32 rounding of the decoded values; eigenvectors are unique only up to sign (and
within repeated eigenvalues), so basis rows may flip sign between the two; reconstructions and losses agree.
Cost per view: ``O(L'^2 K + L'^3 + N K^2)``, against ``O(N L'^2)`` plus the decode for the decoded fit;
memory: the texel factor (``N K`` float64, 83 MB at 400^2 with K = 65) and the fit's own arrays.

**raw** stores the decoded values ``rgb [V, H, W, L', 3]``; per view they are one matrix product
``T @ C_v`` (:meth:`LinearFactors.view_matrix`) written straight into the (file-backed above 1 GiB) array, in
the working precision of the file (float32 for half and float factors).
"""

from __future__ import annotations

import numpy as np

from btfbench.data.blas import one_blas_thread
from btfbench.data.chunks import DARK_LUMINANCE, light_indices
from btfbench.data.colour import luminance_weights
from btfbench.data.lowrank import LinearFactors
from btfbench.models.base import StreamFit

# optax and tqdm are imported inside the functions that fit the factors: importing the module loads neither.

__all__ = ["pca_from_factors", "raw_from_factors", "TEXEL_BLOCK"]

#: Texels per block of the per-texel products (bounds the temporaries to a few MB).
TEXEL_BLOCK = 16384


def _views(n_views: int, progress: bool, desc: str):
    if not progress:
        return range(n_views)
    from tqdm import tqdm

    return tqdm(range(n_views), unit="view", desc=desc, leave=False, disable=None)


def _stats(v: int, h: int, w: int, loss, iterations: int) -> dict:
    return {"converged": np.ones((v, h, w), bool), "iterations": np.full((v, h, w), iterations, np.int32),
            "loss": loss, "fallback": np.zeros((v, h, w), bool)}


def pca_from_factors(components: int, btf, lf: LinearFactors, options) -> StreamFit:
    """:class:`StreamFit` of ``pca`` with ``components`` terms from ``lf`` (module docstring); the arrays and
    statistics of :meth:`btfbench.models.pca.PCA.fit_stream`.  Its products and ``eigh`` calls are small and
    run on one BLAS thread (:func:`btfbench.data.blas.one_blas_thread`)."""
    with one_blas_thread():
        return _pca_from_factors(components, btf, lf, options)


def _pca_from_factors(components: int, btf, lf: LinearFactors, options) -> StreamFit:
    lights = light_indices(btf.n_lights, options.light_mask)
    n_l, c = len(lights), int(components)
    if c > n_l:
        raise ValueError(f"pca components={c} exceeds the {n_l} fitted lights")
    v_n, h, w = btf.n_views, btf.height, btf.width
    n = h * w
    t = np.asarray(lf.texel(None), np.float64)  # [N, K]
    tbar = t.mean(axis=0)
    gram = np.zeros((lf.rank, lf.rank))
    for i in range(0, n, TEXEL_BLOCK):
        tc = t[i:i + TEXEL_BLOCK] - tbar
        gram += tc.T @ tc
    gram /= n
    w_y = lf.mix @ luminance_weights()  # [K]: luminance of the mixed channels
    weights = np.zeros((v_n, h, w, c), np.float32)
    colour = np.zeros((v_n, h, w, 3), np.float32)
    loss = np.zeros((v_n, h, w), np.float32)
    basis_all = np.zeros((v_n, c, n_l))
    mean_all = np.zeros((v_n, n_l))
    for v in _views(v_n, options.progress, "pca (factors)"):
        d = np.asarray(lf.direction(lf.rows(v, lights)), np.float64)  # [L', K]
        dy = d * w_y
        mean = dy @ tbar
        cov = dy @ gram @ dy.T
        _, eigvec = np.linalg.eigh(cov)  # ascending eigenvalues, orthonormal columns
        basis = np.ascontiguousarray(eigvec[:, ::-1][:, :c].T)  # [c, L']
        proj = basis @ dy  # [c, K]
        resid = dy - basis.T @ proj  # [L', K]
        quad = resid.T @ resid / n_l  # [K, K]
        rgb_mix = d.mean(axis=0)[:, None] * lf.mix  # [K, 3]: light-averaged RGB = t @ rgb_mix
        wv, lv, cv = weights[v].reshape(n, c), loss[v].reshape(n), colour[v].reshape(n, 3)
        for i in range(0, n, TEXEL_BLOCK):
            tb = t[i:i + TEXEL_BLOCK]
            tc = tb - tbar
            wv[i:i + TEXEL_BLOCK] = tc @ proj.T
            lv[i:i + TEXEL_BLOCK] = np.maximum(np.einsum("nk,nk->n", tc @ quad, tc), 0.0)
            mean_rgb = tb @ rgb_mix  # [n, 3]
            mean_y = (mean_rgb @ luminance_weights())[:, None]
            dark = mean_y <= DARK_LUMINANCE
            cv[i:i + TEXEL_BLOCK] = np.where(dark, 1.0, mean_rgb / np.where(dark, 1.0, mean_y))
        basis_all[v], mean_all[v] = basis, mean
    dirs = np.broadcast_to(btf.lights[lights].astype(np.float32), (v_n, n_l, 3)).copy()
    params = {"weights": weights, "basis": basis_all.astype(np.float32), "mean": mean_all.astype(np.float32),
              "light_dirs": dirs}
    return StreamFit(params, _stats(v_n, h, w, loss, 1), colour, 0)


def raw_from_factors(btf, lf: LinearFactors, options, sample_array) -> StreamFit:
    """:class:`StreamFit` of ``raw`` from ``lf``: per view ``rgb[v] = T @ C_v`` (module docstring) into the
    array ``sample_array(shape)`` gives (:func:`btfbench.models.raw.sample_array`); a non-finite value (an
    overflow of float32 factors) is set to 0 and counted, as the decoded fit does."""
    lights = light_indices(btf.n_lights, options.light_mask)
    v_n, h, w = btf.n_views, btf.height, btf.width
    n, n_l = h * w, len(lights)
    rgb = sample_array((v_n, h, w, n_l, 3))
    t = np.ascontiguousarray(lf.texel(None))  # [N, K], working dtype
    nonfinite = 0
    for v in _views(v_n, options.progress, "raw (factors)"):
        cmat = lf.view_matrix(v, lights)  # [K, L' * 3]
        out = rgb[v].reshape(n, n_l * 3)
        if t.dtype == np.float32:
            np.matmul(t, cmat, out=out)
        else:
            for i in range(0, n, TEXEL_BLOCK):
                out[i:i + TEXEL_BLOCK] = t[i:i + TEXEL_BLOCK] @ cmat
        if not np.isfinite(np.add.reduce(out.reshape(-1))):
            bad = ~np.isfinite(out)
            nonfinite += int(bad.sum())
            out[bad] = 0.0
    dirs = np.broadcast_to(btf.lights[lights].astype(np.float32), (v_n, n_l, 3)).copy()
    stats = _stats(v_n, h, w, np.zeros((v_n, h, w), np.float32), 0)
    return StreamFit({"rgb": rgb, "light_dirs": dirs}, stats, None, nonfinite)
