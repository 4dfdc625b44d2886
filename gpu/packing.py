"""Packing of a :class:`btfbench.data.fit.Fit` into texture arrays (paper 5.2), model-independent.

The model facts come from the model (:func:`btfbench.models.model_of`): :meth:`btfbench.models.base.Model.gpu_layout`
gives, per reflectance field and texel, the parameters in the order its GLSL hook reads them (plus shared
per-field arrays and the hook's defines), :attr:`~btfbench.models.base.Model.glsl_hook` where the hook is.
Here they are grouped into textures:

* ``params``: the ``P`` floats of a texel zero padded to ``G = ceil(P / 4)`` RGBA groups in one 2D texture
  array, layer ``field * G + g`` holding floats ``4g .. 4g + 3`` (the paper's "3D texture indexed by the
  reflectance-field id"; a texture array avoids filtering across fields).  A model whose layout is already
  texture layers (defines ``PARAM_GROUPS`` itself: ``raw``'s light atlas) is stored as it is.
* ``colour``: the average colour, RGB + 1, layer = field (none for RGB-native models).
* ``shared``: the model's per-field shared rows (pca basis and mean) as one 2D texture.
* ``quant`` (``u8`` only): the quantisation table ``[2, columns, 4]`` float32 of :mod:`btfbench.gpu.storage`,
  rows scale (negated: a log2 channel) and offset; column = parameter layer, then ``QUANT_COLOUR + field`` for
  the colour.
  The shader dequantises in ``param_fetch`` / ``colour_fetch`` (``gpu/shaders/btf.frag.glsl``).

Storage precisions: ``f32``, ``f16`` and ``u8`` (:mod:`btfbench.gpu.storage`: 8-bit parameters and colour with a
scale and offset per channel, shared arrays float16).

The pinned parameter layouts (the :class:`Fit` arrays) are the models' ``param_shapes`` / ``shared_shapes``,
described in each model's module docstring under ``models/``; the group layouts the built-in hooks
(``gpu/shaders/models/<id>.glsl``) read are documented at each model's ``gpu_layout``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from btfbench.gpu.program import HOOK_INCLUDE, model_hook
from btfbench.gpu.storage import check_precision, half, quantise_fit
from btfbench.models import model_of
from btfbench.models.base import TextureLayers
from btfbench.data.lightsets import light_sampling_of

__all__ = ["PackedFit", "pack_fit", "render_model", "to_storage", "numpy_dtype"]

#: numpy dtype of the parameter and colour textures per storage precision (shared arrays: float16 at u8).
_TEXTURE_DTYPES = {"f32": np.float32, "f16": np.float16, "u8": np.uint8}


def render_model(fit):
    """The model instance of ``fit`` (:func:`btfbench.models.model_of`); ``ValueError`` naming the id when
    it is not registered (or its options are invalid)."""
    try:
        return model_of(fit)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"cannot render a fit of model {fit.model_id!r}: {exc}") from None


def numpy_dtype(dtype: str) -> np.dtype:
    """``"f32"`` / ``"f16"`` / ``"u8"`` -> the numpy dtype of the parameter and colour textures."""
    try:
        return np.dtype(_TEXTURE_DTYPES[dtype])
    except KeyError:
        raise ValueError(f"texture dtype {dtype!r} is not f32, f16 or u8") from None


def to_storage(a, dtype: str) -> np.ndarray:
    """``a`` rounded to a float texture dtype (``f32`` | ``f16``); for f16 clipped to +-65504 first so that an
    out-of-range parameter becomes the largest half float instead of Inf (which would turn a lobe into NaN).
    8-bit storage needs its tables: :func:`btfbench.gpu.storage.quantise_fit`."""
    store = numpy_dtype(dtype)
    if store == np.float16:
        return np.ascontiguousarray(half(a))
    if store == np.uint8:
        raise ValueError("u8 storage needs a scale and offset per channel: use btfbench.gpu.storage.quantise_fit")
    return np.ascontiguousarray(np.asarray(a, np.float32))


@dataclass
class PackedFit:
    """Texture-ready arrays of a fit (storage dtype applied) and the GLSL defines that select its hook.

    ``params``: ``[layers, h, w, C]``, an array or :class:`btfbench.models.base.TextureLayers` (made one layer at
    a time as they are uploaded: ``raw``'s light atlas); ``colour``: ``[fields, H, W, 4]`` or None (RGB-native); ``shared``:
    ``[rows, L, 4]`` or None; ``defines``: name -> value for the program; ``fields``: number of reflectance
    fields; ``texels``: ``(H, W)``.
    """

    model_id: str
    params: Any
    colour: np.ndarray | None
    shared: np.ndarray | None
    defines: dict
    fields: int
    texels: tuple[int, int]
    #: The model's GLSL hook source (:func:`btfbench.gpu.program.model_hook`).
    hook: Any = None
    #: ``u8``: the quantisation table ``[2, columns, 4]`` float32 (module docstring); else None.
    quant: np.ndarray | None = None

    @property
    def includes(self) -> dict:
        """Include name -> source for :func:`btfbench.gpu.program.build_program`: the hook of this model."""
        return {} if self.hook is None else {HOOK_INCLUDE.format(**self.defines): self.hook}

    @property
    def nbytes(self) -> int:
        """Bytes of the parameter, colour and shared textures (the view/light cube maps not included)."""
        return sum(int(a.nbytes) for a in (self.params, self.colour, self.shared, self.quant) if a is not None)


def _groups(flat: np.ndarray) -> tuple[np.ndarray, int]:
    """``[F, H, W, P]`` -> ``[F * G, H, W, 4]`` (zero padded, group-major within a field)."""
    f, h, w, p = flat.shape
    g = -(-p // 4)
    pad = np.zeros((f, h, w, 4 * g), np.float32)
    pad[..., :p] = flat
    return pad.reshape(f, h, w, g, 4).transpose(0, 3, 1, 2, 4).reshape(f * g, h, w, 4), g


def _colour(colour: np.ndarray) -> np.ndarray:
    c = np.asarray(colour, np.float32)
    if c.ndim == 3:
        c = c[None]
    return np.concatenate([c, np.ones(c.shape[:-1] + (1,), np.float32)], axis=-1)


def pack_fit(fit, dtype: str = "f32") -> PackedFit:
    """Pack ``fit`` (a :class:`btfbench.data.fit.Fit` of a registered model) for the shader; ``dtype``: ``f32`` |
    ``f16`` | ``u8`` (:mod:`btfbench.gpu.storage`; ``ValueError`` for a model that does not store it)."""
    model = render_model(fit)
    numpy_dtype(dtype)
    check_precision(model, dtype)
    h, w = fit.texel_shape                  # ValueError for a fit without stored layout (use load_fit)
    per_view = bool(fit.per_view)
    if per_view != bool(model.per_view):
        raise ValueError(f"fit of {fit.model_id!r} stores per_view={fit.per_view}, the model is "
                         f"{'per view' if model.per_view else 'per texel'}")
    n_lights = len(light_sampling_of(fit))
    p = {k: np.asarray(v, np.float32) for k, v in fit.params.items() if k != "light_dirs"}
    if dtype != "f32":  # the shared arrays as stored (half), for a hook that writes them into its defines (neural)
        p.update({k: half(p[k]).astype(np.float32) for k in model.shared_shapes(n_lights) if k in p})
    texels, shared, hook_defines = model.gpu_layout(p, n_lights)
    defines = {"MODEL": fit.model_id, "PER_VIEW": int(per_view), **hook_defines}
    if "PARAM_GROUPS" in hook_defines:      # already texture layers (module docstring)
        if dtype == "u8":
            raise ValueError(f"model {fit.model_id} lays its parameters out as texture layers; it has no u8 storage")
        params = texels if isinstance(texels, TextureLayers) else np.asarray(texels, np.float32)
    else:
        params, g = _groups(np.asarray(texels, np.float32))
        defines["PARAM_GROUPS"] = max(g, 1)
    if model.rgb_native:
        defines["RGB_NATIVE"] = 1
    defines["N_LIGHT_SAMPLES"] = n_lights
    colour = None if model.rgb_native else _colour(fit.colour)
    hook = model_hook(model)
    if dtype == "u8":
        params, colour, quant = _quantised_textures(model, fit, p, n_lights, len(params))
        defines["PARAM_QUANT"] = 1
        defines["QUANT_COLOUR"] = int(len(params))
        shared = None if shared is None else np.ascontiguousarray(half(shared))
        return PackedFit(fit.model_id, params, colour, shared, defines, int(fit.n_fields), (h, w), hook, quant)

    def cast(a):
        if isinstance(a, TextureLayers):  # cast layer by layer as they are made
            return a.with_storage(lambda x: to_storage(x, dtype), numpy_dtype(dtype))
        return None if a is None else to_storage(a, dtype)

    return PackedFit(fit.model_id, cast(params), cast(colour), cast(shared), defines, int(fit.n_fields), (h, w),
                     hook)


def _quantised_textures(model, fit, p: dict, n_lights: int, layers: int):
    """``(params uint8 [layers, H, W, 4], colour uint8 [F, H, W, 4] | None, quant [2, columns, 4] float32)``.

    The codes and the tables of :func:`btfbench.gpu.storage.quantise_fit` go through the model's own
    :meth:`~btfbench.models.base.Model.gpu_layout`, so they land in the channels its hook reads: the codes as
    they are (integers 0..255 are exact in float32), each table as a fit of 1 x 1 texels whose "parameters" are
    the table row.  Padding channels get scale 0, offset 0 (value 0).
    """
    q = quantise_fit(fit)
    shared_p = {k: v for k, v in p.items() if k not in q.params}
    one = (lambda t: t[:, None, None]) if q.per_view else (lambda t: t[0][None, None])

    def layout(arrays: dict) -> np.ndarray:
        texels, _, _ = model.gpu_layout({**shared_p, **arrays}, n_lights)
        return _groups(np.asarray(texels, np.float32))[0]

    codes = layout({k: q.fit_layout(v.codes.astype(np.float32)) for k, v in q.params.items()})
    if len(codes) != layers:
        raise ValueError(f"model {fit.model_id}: its u8 layout has {len(codes)} layers, its float one {layers}")
    params = np.ascontiguousarray(np.rint(codes).astype(np.uint8))
    rows = [layout({k: one(v.table()[r]) for k, v in q.params.items()})[:, 0, 0] for r in range(2)]  # [layers, 4]
    colour = None
    if q.colour is not None:
        fields = q.colour.codes.shape[0]
        colour = np.zeros(q.colour.codes.shape[:3] + (4,), np.uint8)
        colour[..., :3] = q.colour.codes
        ctab = np.zeros((2, fields, 4), np.float32)
        ctab[:, :, :3] = q.colour.table()
        ctab[1, :, 3] = 1.0                 # alpha: scale 0, offset 1
        rows = [np.concatenate([rows[r], ctab[r]]) for r in range(2)]
    return params, colour, np.ascontiguousarray(np.stack(rows).astype(np.float32))
