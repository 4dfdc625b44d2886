"""``pca``: a per-view linear basis of the reflectance field (Sattler, Sarlette, Klein 2003 style).

Per measured view v, the luminance of the field is a ``[N_texels, L]`` matrix (one row per texel, one column
per fitted light).  Its mean row ``mean[v] [L]`` and the first ``c`` principal directions ``basis[v] [c, L]``
(orthonormal rows, eigenvectors of the ``L x L`` covariance, largest eigenvalue first) are shared by all
texels of the field; each texel stores ``weights [c]``:

    Y(v, x, l_j) = mean[v, j] + sum_i weights[v, x, i] * basis[v, i, j]

Layout (pinned): ``params["weights"]`` ``[V, H, W, c]``; shared ``params["basis"]`` ``[V, c, L]``,
``params["mean"]`` ``[V, L]`` and ``params["light_dirs"]`` ``[V, L, 3]`` (the measured light set the columns
belong to, see :mod:`btfbench.models.raw`).  At an arbitrary light, ``mean`` and ``basis`` columns are interpolated
with :func:`btfbench.data.directions.nearest4` on that light set.

The fit couples texels, so :meth:`PCA.fit_stream` replaces the chunked driver with two streaming passes: accumulate
the per-view sums and ``L x L`` cross products (float64), eigendecompose, then project each chunk.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from btfbench.data.chunks import field_colour, iter_chunks, light_indices
from btfbench.data.lowrank import linear_factors
from btfbench.models.base import Model, StreamFit, smooth_map
from btfbench.models.factor_fits import pca_from_factors
from btfbench.models.pca_spec import SPEC
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec
from btfbench.models.raw import interpolate_lights, light_weights

__all__ = ["PCA"]


@register
@dataclass(frozen=True)
class PCA(Model):
    """Per-view principal component basis of the luminance reflectance field, ``components`` terms."""

    components: int = 8

    spec: ClassVar[ModelSpec] = SPEC

    def __post_init__(self):
        if int(self.components) < 1:
            raise ValueError(f"pca needs components >= 1, got {self.components}")

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"weights": (int(self.components),)}

    def shared_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        c = int(self.components)
        return {"basis": (c, n_lights), "mean": (n_lights,), "light_dirs": (n_lights, 3)}

    def gpu_defines(self, n_lights: int) -> dict:
        return {"COMPONENTS": int(self.components), "LIGHT_INTERP": 1}

    def gpu_layout(self, params: dict, n_lights: int):
        """Hook ``models/pca.glsl``: texels = ``weights`` (``G = ceil(c / 4)`` RGBA groups); shared
        ``[V * (G + 1), L, 4]``: row ``field * (G + 1) + g``, column j = ``basis[field, 4g:4g+4, j]`` (zero
        padded), row ``field * (G + 1) + G`` = ``(mean[field, j], 0, 0, 0)``; light cube maps (``LIGHT_INTERP``)."""
        texels, _, defines = super().gpu_layout(params, n_lights)
        v, c = texels.shape[0], texels.shape[-1]
        g = -(-c // 4)
        basis = np.zeros((v, 4 * g, n_lights), np.float32)
        basis[:, :c] = np.asarray(params["basis"], np.float32)
        rows = basis.reshape(v, g, 4, n_lights).transpose(0, 1, 3, 2)  # [V, G, L, 4]
        mean = np.zeros((v, 1, n_lights, 4), np.float32)
        mean[:, 0, :, 0] = np.asarray(params["mean"], np.float32)
        shared = np.concatenate([rows, mean], axis=1).reshape(v * (g + 1), n_lights, 4)
        return texels, shared, defines

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Weights ~ N(0, 0.3), basis ~ N(0, 1/sqrt(L)), mean ``0.3 + 0.2 lz`` + U(0, 0.1); smooth: the weights a
        smooth map, basis and mean those of field 0 in every field."""
        c, h, w = int(self.components), height, width
        lights = np.asarray(lights, np.float64)
        v_n, l_n = len(views), len(lights)
        weights = rng.normal(0.0, 0.3, (v_n, h, w, c)).astype(np.float32)
        basis = rng.normal(0.0, 1.0 / np.sqrt(l_n), (v_n, c, l_n)).astype(np.float32)
        mean = (0.3 + 0.2 * lights[None, :, 2] + rng.uniform(0, 0.1, (v_n, l_n))).astype(np.float32)
        if smooth_base is not None:
            weights = np.broadcast_to(0.3 * smooth_map(rng, (h, w), 1.0)[None, :, :, None],
                                      weights.shape).astype(np.float32)
            basis = np.broadcast_to(basis[:1], basis.shape).copy()
            mean = np.broadcast_to(mean[:1], mean.shape).copy()
        dirs = np.broadcast_to(lights.astype(np.float32), (v_n, l_n, 3)).copy()
        return {"weights": weights, "basis": basis, "mean": mean, "light_dirs": dirs}

    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` at ``light [..., 3]`` (``view`` unused): interpolated mean + weights . basis."""
        ids, w = light_weights(light, params["light_dirs"])
        mean = interpolate_lights(jnp.asarray(params["mean"], jnp.float32), ids, w)
        basis_t = jnp.asarray(params["basis"], jnp.float32).T  # [L, c]
        basis = interpolate_lights(basis_t, ids, w)  # [..., c]
        return mean + jnp.sum(basis * jnp.asarray(params["weights"], jnp.float32), axis=-1)

    def fit_chunk(self, lum, views, lights, options):
        raise NotImplementedError("pca couples texels through its basis: it fits by fit_stream (two streaming passes)")

    def fit_stream(self, btf, options) -> StreamFit:
        """Two passes over texel-row chunks: per-view covariance -> eigenbasis -> projected weights.  Data with a
        linear low-rank form (a UBO2014 file with a linear decode) is fitted from its factors instead, without
        decoding (:func:`btfbench.models.factor_fits.pca_from_factors`)."""
        factors = linear_factors(btf)
        if factors is not None:
            return pca_from_factors(self.components, btf, factors, options)
        lights = light_indices(btf.n_lights, options.light_mask)
        n_l = len(lights)
        c = int(self.components)
        if c > n_l:
            raise ValueError(f"pca components={c} exceeds the {n_l} fitted lights")
        v, h, w = btf.n_views, btf.height, btf.width
        n_total = h * w
        sums = np.zeros((v, n_l))
        cross = np.zeros((v, n_l, n_l))
        for chunk in iter_chunks(btf, lights, options.chunk_texels, options.progress, desc="pca pass 1/2"):
            x = chunk.lum.astype(np.float64)  # [V, L, N]
            sums += x.sum(axis=2)
            cross += np.einsum("vln,vmn->vlm", x, x)
        mean = sums / n_total
        cov = cross / n_total - np.einsum("vl,vm->vlm", mean, mean)
        _, eigvec = np.linalg.eigh(cov)  # ascending eigenvalues, orthonormal columns
        basis = np.ascontiguousarray(eigvec[:, :, ::-1][:, :, :c].transpose(0, 2, 1))  # [V, c, L]
        weights = np.zeros((v, h, w, c), np.float32)
        colour = np.zeros((v, h, w, 3), np.float32)
        loss = np.zeros((v, h, w), np.float32)
        nonfinite = 0
        for chunk in iter_chunks(btf, lights, options.chunk_texels, options.progress, desc="pca pass 2/2"):
            rows = chunk.y1 - chunk.y0
            x = chunk.lum.astype(np.float64) - mean[:, :, None]  # [V, L, N]
            wts = np.einsum("vcl,vln->vnc", basis, x)
            resid = np.einsum("vcl,vnc->vln", basis, wts) - x
            weights[:, chunk.y0:chunk.y1] = wts.reshape(v, rows, w, c)
            loss[:, chunk.y0:chunk.y1] = np.mean(resid * resid, axis=1).reshape(v, rows, w)
            colour[:, chunk.y0:chunk.y1] = field_colour(chunk.rgb, chunk.lum, (1,)).reshape(v, rows, w, 3)
            nonfinite += chunk.nonfinite
        dirs = np.broadcast_to(btf.lights[lights].astype(np.float32), (v, n_l, 3)).copy()
        stats = {"converged": np.ones((v, h, w), bool), "iterations": np.ones((v, h, w), np.int32),
                 "loss": loss, "fallback": np.zeros((v, h, w), bool)}
        params = {"weights": weights, "basis": basis.astype(np.float32), "mean": mean.astype(np.float32),
                  "light_dirs": dirs}
        return StreamFit(params, stats, colour, nonfinite)
