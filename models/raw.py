"""``raw``: the measured data itself, the quality reference and the memory upper bound.

Per view, texel and measured light the RGB sample is stored: ``params["rgb"]`` ``[V, H, W, L, 3]`` (RGB-native,
``Fit.colour`` is None).  At an arbitrary light the stored samples are interpolated with the paper's
4-nearest rule (:func:`btfbench.data.directions.nearest4`, Meseth et al. 2003, section 5.4) on the light set.

Measured light set: shared array ``params["light_dirs"]`` ``[V, L, 3]`` (float32 unit vectors, tangent frame,
z = normal; the same set in every field).  It equals ``Fit.light_sampling`` unless the fit used a light mask,
then it holds only the fitted lights.  :func:`btfbench.data.lightsets.light_sampling_of` turns it (or a whole
fit) back into a :class:`btfbench.data.directions.Sampling` (the ring structure of UBO2003/UBO2014 is
recognised, so the interpolation is the ring-bilinear one; other sets use nearest4's inverse-angle rule); the
GPU renderer builds its light cube maps from ``light_sampling_of(fit)``.

GPU layout (:meth:`Raw.gpu_layout`, hook ``gpu/shaders/models/raw.glsl``): the light dimension is a
``tiles_x x tiles_y`` atlas (``tiles_x = ceil(sqrt(L))``) of ``H x W`` tiles in each field's texture layer,
texel ``(x + (j % tiles_x) W, y + (j // tiles_x) H)`` = ``rgb[field, y, x, j]``, because ``V x L`` layers
would exceed GL_MAX_ARRAY_TEXTURE_LAYERS (2048 on llvmpipe and NVIDIA).

This module also holds the light interpolation used by :mod:`btfbench.models.pca` (same shared array, same rule).
"""

from __future__ import annotations

import functools
import os
import tempfile
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.data.colour import luminance_weights
from btfbench.data.lightsets import SNAP_DEGREES, light_sampling_of, light_weights_host

from btfbench.data.chunks import iter_chunks, light_indices
from btfbench.data.lowrank import linear_factors
from btfbench.models.base import Model, StreamFit, TextureLayers, smooth_map
from btfbench.models.factor_fits import raw_from_factors
from btfbench.models.raw_spec import SPEC
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec

__all__ = ["Raw", "light_sampling_of", "light_weights", "light_weights_host", "atlas_tiles", "SNAP_DEGREES"]

#: A raw fit's ``params["rgb"]`` of more bytes than this is held in an unlinked temporary file (``$TMPDIR``),
#: memory-mapped (:func:`sample_array`): its pages are the page cache's, which the kernel can write out and
#: drop, not anonymous memory.  A 256^2 x 81 x 81 fit is 5.2 GB, and `btfbench run paper` keeps every fit of
#: its materials for the figures and studies: in anonymous memory that copy would be most of the run's.
FILE_BACKED_BYTES = 1 << 30


def sample_array(shape) -> np.ndarray:
    """Zeroed float32 ``[*shape]``: in memory, or above :data:`FILE_BACKED_BYTES` an ``np.memmap`` of an unlinked
    temporary file, its space reserved first (``posix_fallocate``: a full disk is found here, not by a write to
    the map later); where the file cannot be made or reserved, in memory after all.  The file goes with the
    array (the map keeps it open; no name is left on disk)."""
    shape = tuple(int(n) for n in shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * 4
    if nbytes > FILE_BACKED_BYTES:
        try:
            with tempfile.TemporaryFile(prefix="btfbench-raw-") as fh:
                os.posix_fallocate(fh.fileno(), 0, nbytes)
                return np.memmap(fh, dtype=np.float32, mode="w+", shape=shape)
        except (OSError, AttributeError):  # no room, no fallocate on this platform or file system
            pass
    return np.zeros(shape, dtype=np.float32)


def atlas_tiles(n_lights: int) -> int:
    """Tiles per row of the raw light atlas (``ceil(sqrt(L))``)."""
    return int(np.ceil(np.sqrt(n_lights)))


def _host_callback(own_ndim: int, light, dirs):
    light = np.asarray(light)
    dirs = np.asarray(dirs)
    nb = light.ndim - 1 - own_ndim  # vmapped batch dims (size 1 where unbatched, see vmap_method)
    sampling = light_sampling_of(dirs.reshape((-1,) + dirs.shape[-2:])[0])
    ids, w = light_weights_host(sampling, light)
    batch = np.broadcast_shapes(light.shape[:nb], dirs.shape[:nb])
    shape = batch + light.shape[nb:-1] + (4,)
    return np.broadcast_to(ids, shape).copy(), np.broadcast_to(w, shape).copy()


def light_weights(light, light_dirs):
    """jax: 4-nearest light ids ``[..., 4]`` and weights ``[..., 4]`` of ``light [..., 3]`` in ``light_dirs [L, 3]``.

    Calls :func:`btfbench.data.directions.nearest4` on the host (``jax.pure_callback``), so it is jittable and vmappable
    and identical to the numpy rule the renderer packs into textures.
    """
    light = jnp.asarray(light, dtype=jnp.float32)
    shape = light.shape[:-1] + (4,)
    out = (jax.ShapeDtypeStruct(shape, jnp.int32), jax.ShapeDtypeStruct(shape, jnp.float32))
    return jax.pure_callback(functools.partial(_host_callback, light.ndim - 1), out, light,
                             jnp.asarray(light_dirs, dtype=jnp.float32), vmap_method="expand_dims")


def interpolate_lights(table, ids, weights):
    """jax: ``sum_k weights[..., k] * table[..., ids[..., k], :]`` for ``table [L, *tail]`` -> ``[..., *tail]``."""
    picked = table[ids]  # [..., 4, *tail]
    w = weights.reshape(weights.shape + (1,) * (picked.ndim - weights.ndim))
    return jnp.sum(picked * w, axis=ids.ndim - 1)


@register
@dataclass(frozen=True)
class Raw(Model):
    """The measured RGB samples, interpolated over lights with the 4-nearest rule (no fitting)."""

    spec: ClassVar[ModelSpec] = SPEC

    @property
    def rgb_native(self) -> bool:
        return True

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"rgb": (n_lights, 3)}

    def shared_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"light_dirs": (n_lights, 3)}

    def gpu_layout(self, params: dict, n_lights: int):
        """The light atlas (module docstring) ``[V, tiles_y H, tiles_x W, 3]``, one layer per field (so
        ``PARAM_GROUPS = 1``, stored as it is), as :class:`btfbench.models.base.TextureLayers`: each field's
        layer is made when it is uploaded (at 256^2 x 81 x 81 the whole atlas is 5.2 GB of float32, one layer
        64 MB); defines ``RAW_TILES_X`` and ``LIGHT_INTERP``."""
        rgb = params["rgb"]
        v, h, w = rgb.shape[:3]
        tx = atlas_tiles(n_lights)
        ty = -(-n_lights // tx)

        def layer(field: int) -> np.ndarray:
            atlas = np.zeros((ty * h, tx * w, 3), np.float32)
            src = np.asarray(rgb[field], np.float32)  # [H, W, L, 3]
            for j in range(n_lights):
                y0, x0 = (j // tx) * h, (j % tx) * w
                atlas[y0:y0 + h, x0:x0 + w] = src[:, :, j]
            return atlas

        return (TextureLayers((v, ty * h, tx * w, 3), layer), None,
                {"RAW_TILES_X": tx, "LIGHT_INTERP": 1, "PARAM_GROUPS": 1})

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """RGB ~ U(0, 1); smooth: luminance ``0.2 + 0.5 lz (0.5 + 0.5 vz)`` times a smooth map and ``colour``."""
        views, lights = np.asarray(views, np.float64), np.asarray(lights, np.float64)
        v_n, l_n, h, w = len(views), len(lights), height, width
        if smooth_base is not None:
            if colour is None:
                raise ValueError("raw.random_params(smooth) needs the colour [V, H, W, 3] to multiply")
            y = 0.2 + 0.5 * lights[None, :, 2] * (0.5 + 0.5 * views[:, None, 2])     # [V, L]
            rgb = y[:, None, None, :, None] * (1 + smooth_map(rng, (h, w), 0.3))[None, :, :, None, None]
            rgb = rgb * np.asarray(colour)[:, :, :, None, :]
        else:
            rgb = rng.uniform(0.0, 1.0, (v_n, h, w, l_n, 3))
        dirs = np.broadcast_to(lights.astype(np.float32), (v_n, l_n, 3)).copy()
        return {"rgb": rgb.astype(np.float32), "light_dirs": dirs}

    def evaluate_rgb(self, params: dict, colour, light, view):
        """RGB ``[..., 3]`` at ``light [..., 3]``: nearest4-weighted stored samples (``colour`` ignored)."""
        ids, w = light_weights(light, params["light_dirs"])
        return interpolate_lights(params["rgb"], ids, w)

    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` of :meth:`evaluate_rgb` (Rec.709 weights of :func:`btfbench.data.colour.luminance_weights`)."""
        rgb = self.evaluate_rgb(params, None, light, view)
        return rgb @ jnp.asarray(luminance_weights(), dtype=jnp.float32)

    def fit_chunk(self, lum, views, lights, options):
        raise NotImplementedError("raw stores RGB: it fits by fit_stream (it streams the data itself)")

    def fit_stream(self, btf, options) -> StreamFit:
        """Copy the (fitted lights of the) data into ``params["rgb"] [V, H, W, L, 3]``, streamed by texel rows
        (above :data:`FILE_BACKED_BYTES` into a memory-mapped temporary file: :func:`sample_array`).  Data with
        a linear low-rank form (a UBO2014 file with a linear decode) is written view by view from its factors
        (:func:`btfbench.models.factor_fits.raw_from_factors`)."""
        factors = linear_factors(btf)
        if factors is not None:
            return raw_from_factors(btf, factors, options, sample_array)
        lights = light_indices(btf.n_lights, options.light_mask)
        v, h, w = btf.n_views, btf.height, btf.width
        rgb = sample_array((v, h, w, len(lights), 3))
        nonfinite = 0
        for chunk in iter_chunks(btf, lights, options.chunk_texels, options.progress, desc="raw"):
            rows = chunk.y1 - chunk.y0
            rgb[:, chunk.y0:chunk.y1] = chunk.rgb.reshape(v, len(lights), rows, w, 3).transpose(0, 2, 3, 1, 4)
            nonfinite += chunk.nonfinite
        dirs = np.broadcast_to(btf.lights[lights].astype(np.float32), (v, len(lights), 3)).copy()
        stats = {"converged": np.ones((v, h, w), bool), "iterations": np.zeros((v, h, w), np.int32),
                 "loss": np.zeros((v, h, w), np.float32), "fallback": np.zeros((v, h, w), bool)}
        return StreamFit({"rgb": rgb, "light_dirs": dirs}, stats, None, nonfinite)
