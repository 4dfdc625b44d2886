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

The pinned parameter layouts (the :class:`Fit` arrays) are the models' ``param_shapes`` / ``shared_shapes``,
described in each model's module docstring under ``models/``; the group layouts the built-in hooks
(``gpu/shaders/models/<id>.glsl``) read are documented at each model's ``gpu_layout``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from btfbench.gpu.program import HOOK_INCLUDE, model_hook
from btfbench.models import model_of
from btfbench.models.base import TextureLayers
from btfbench.data.lightsets import light_sampling_of

__all__ = ["PackedFit", "pack_fit", "render_model", "to_storage", "numpy_dtype"]


def render_model(fit):
    """The model instance of ``fit`` (:func:`btfbench.models.model_of`); ``ValueError`` naming the id when
    it is not registered (or its options are invalid)."""
    try:
        return model_of(fit)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"cannot render a fit of model {fit.model_id!r}: {exc}") from None


def numpy_dtype(dtype: str) -> np.dtype:
    """``"f32"`` / ``"f16"`` -> the numpy storage dtype of textures."""
    try:
        return np.dtype({"f32": np.float32, "f16": np.float16}[dtype])
    except KeyError:
        raise ValueError(f"texture dtype {dtype!r} is not f32 or f16") from None


def to_storage(a, dtype: str) -> np.ndarray:
    """``a`` rounded to the texture storage dtype; for f16 clipped to +-65504 first so that an out-of-range
    parameter becomes the largest half float instead of Inf (which would turn a lobe into NaN)."""
    store = numpy_dtype(dtype)
    a = np.asarray(a, np.float32)
    if store == np.float16:
        a = np.clip(a, -65504.0, 65504.0)
    return np.ascontiguousarray(a.astype(store))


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

    @property
    def includes(self) -> dict:
        """Include name -> source for :func:`btfbench.gpu.program.build_program`: the hook of this model."""
        return {} if self.hook is None else {HOOK_INCLUDE.format(**self.defines): self.hook}

    @property
    def nbytes(self) -> int:
        """Bytes of the parameter, colour and shared textures (the view/light cube maps not included)."""
        return sum(int(a.nbytes) for a in (self.params, self.colour, self.shared) if a is not None)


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
    """Pack ``fit`` (a :class:`btfbench.data.fit.Fit` of a registered model) for the shader; ``dtype``: ``f32`` | ``f16``."""
    model = render_model(fit)
    h, w = fit.texel_shape                  # ValueError for a fit without stored layout (use load_fit)
    per_view = bool(fit.per_view)
    if per_view != bool(model.per_view):
        raise ValueError(f"fit of {fit.model_id!r} stores per_view={fit.per_view}, the model is "
                         f"{'per view' if model.per_view else 'per texel'}")
    n_lights = len(light_sampling_of(fit))
    p = {k: np.asarray(v, np.float32) for k, v in fit.params.items() if k != "light_dirs"}
    texels, shared, hook_defines = model.gpu_layout(p, n_lights)
    defines = {"MODEL": fit.model_id, "PER_VIEW": int(per_view), **hook_defines}
    if "PARAM_GROUPS" in hook_defines:      # already texture layers (module docstring)
        params = texels if isinstance(texels, TextureLayers) else np.asarray(texels, np.float32)
    else:
        params, g = _groups(np.asarray(texels, np.float32))
        defines["PARAM_GROUPS"] = max(g, 1)
    if model.rgb_native:
        defines["RGB_NATIVE"] = 1
    defines["N_LIGHT_SAMPLES"] = n_lights
    colour = None if model.rgb_native else _colour(fit.colour)

    def cast(a):
        if isinstance(a, TextureLayers):  # cast layer by layer as they are made
            return a.with_storage(lambda x: to_storage(x, dtype), numpy_dtype(dtype))
        return None if a is None else to_storage(a, dtype)

    return PackedFit(fit.model_id, cast(params), cast(colour), cast(shared), defines, int(fit.n_fields), (h, w),
                     model_hook(model))
