"""Packing of a :class:`btfbench.models.base.Fit` (pinned layouts, /tmp/common.md) into texture arrays (paper 5.2).

Every per-texel parameter set is flattened per reflectance field into RGBA groups and stored in one 2D
texture array ``params`` with layer ``field * groups + g`` (the paper's "3D texture indexed by the
reflectance-field id", one per lobe; a texture array avoids filtering across fields).  The average colour is a
second array ``colour`` with layer = field.  Shared per-field arrays (the PCA basis and mean) go into a 2D
texture ``shared``.  ``raw`` keeps the light dimension as a 9 x 9 (for 81 lights) atlas of tiles in each
field's layer, because 81 x 81 layers exceed GL_MAX_ARRAY_TEXTURE_LAYERS (2048 on llvmpipe and NVIDIA).

Group layouts (what each GLSL hook reads):
* klobe:     group i = lobe i = (a, b, c, n);                         groups = k
* ptm:       (a0, a1, a2, a3), (a4, a5, 0, 0);                        groups = 2
* lafortune: flat (rho_s, Cx, Cy, Cz, n) * k, then rho_d, zero padded; groups = ceil((5k + 1) / 4), one field
* pca:       weights zero padded to groups = ceil(c / 4);  shared row field * (groups + 1) + g, column j =
             basis[field, 4g:4g+4, j]; row field * (groups + 1) + groups = (mean[field, j], 0, 0, 0)
* raw:       layer = field, texel (x + (j % tiles_x) * W, y + (j // tiles_x) * H) = rgb[field, y, x, j]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from btfbench.data.directions import Sampling, from_vectors

__all__ = ["PackedFit", "pack_fit", "to_storage", "texel_shape", "numpy_dtype", "MODEL_IDS", "is_per_view",
           "light_sampling_of"]

MODEL_IDS = ("klobe", "ptm", "lafortune", "pca", "raw")

_PER_VIEW = {"klobe": True, "ptm": True, "lafortune": False, "pca": True, "raw": True}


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


def is_per_view(model_id: str) -> bool:
    try:
        return _PER_VIEW[model_id]
    except KeyError:
        raise ValueError(f"the renderer has no GLSL hook for model {model_id!r}; known: {list(MODEL_IDS)}") from None


_TEXEL_ARRAY = {"klobe": "lobes", "ptm": "coeffs", "lafortune": "rho_d", "pca": "weights", "raw": "rgb"}


def texel_shape(fit) -> tuple[int, int]:
    """``(H, W)`` of a fit from its pinned parameter arrays (no model registry needed)."""
    per_view = is_per_view(fit.model_id)
    arr = fit.params[_TEXEL_ARRAY[fit.model_id]]
    return tuple(int(s) for s in (arr.shape[1:3] if per_view else arr.shape[0:2]))


def light_sampling_of(fit) -> Sampling:
    """The measured lights the light dimension of pca/raw parameters belongs to.

    ``params["light_dirs"]`` ``[V, L, 3]`` (btfbench.models.raw/pca) when present and different from
    ``fit.light_sampling`` (a fit with held-out lights keeps only the fitted ones); else the fit's sampling.
    """
    dirs = fit.params.get("light_dirs")
    if dirs is None:
        return fit.light_sampling
    d = np.asarray(dirs, np.float64).reshape(-1, np.shape(dirs)[-2], 3)[0]
    s = fit.light_sampling
    if len(s) == len(d) and np.allclose(s.vectors, d, atol=1e-5):
        return s
    return from_vectors(d, name="measured")


@dataclass
class PackedFit:
    """Texture-ready arrays of a fit (storage dtype applied) and the GLSL defines that select its hook.

    ``params``: ``[layers, h, w, C]``; ``colour``: ``[fields, H, W, 4]`` or None (raw); ``shared``: ``[rows, L, 4]``
    or None; ``defines``: name -> value for the program; ``fields``: number of reflectance fields.
    """

    model_id: str
    params: np.ndarray
    colour: np.ndarray | None
    shared: np.ndarray | None
    defines: dict
    fields: int
    texels: tuple[int, int]

    @property
    def nbytes(self) -> int:
        """Bytes of the parameter, colour and shared textures (the view/light cube maps not included)."""
        return sum(int(a.nbytes) for a in (self.params, self.colour, self.shared) if a is not None)


def _groups(flat: np.ndarray) -> np.ndarray:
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


def raw_tiles(n_lights: int) -> int:
    """Tiles per row of the raw light atlas (ceil(sqrt(L)))."""
    return int(np.ceil(np.sqrt(n_lights)))


def pack_fit(fit, dtype: str = "f32") -> PackedFit:
    """Pack ``fit`` (a :class:`btfbench.models.base.Fit` in a pinned layout) for the shader; ``dtype``: ``f32`` | ``f16``."""
    mid = fit.model_id
    per_view = is_per_view(mid)
    h, w = texel_shape(fit)
    p = {k: np.asarray(v, np.float32) for k, v in fit.params.items() if k != "light_dirs"}
    shared = None
    defines = {"MODEL": mid, "PER_VIEW": int(per_view)}
    n_lights = len(light_sampling_of(fit))
    if mid == "klobe":
        lobes = p["lobes"]
        v, k = lobes.shape[0], lobes.shape[3]
        params, g = _groups(lobes.reshape(v, h, w, 4 * k))
        defines["LOBES"] = k
    elif mid == "ptm":
        params, g = _groups(p["coeffs"])
    elif mid == "lafortune":
        k = p["lobes"].shape[2]
        flat = np.concatenate([p["lobes"].reshape(h, w, 5 * k), p["rho_d"].reshape(h, w, 1)], axis=-1)
        params, g = _groups(flat[None])
        defines["LOBES"] = k
    elif mid == "pca":
        weights = p["weights"]
        v, c = weights.shape[0], weights.shape[3]
        params, g = _groups(weights)
        basis = np.zeros((v, 4 * g, n_lights), np.float32)
        basis[:, :c] = p["basis"]
        rows = basis.reshape(v, g, 4, n_lights).transpose(0, 1, 3, 2)  # [V, G, L, 4]
        mean = np.zeros((v, 1, n_lights, 4), np.float32)
        mean[:, 0, :, 0] = p["mean"]
        shared = np.concatenate([rows, mean], axis=1).reshape(v * (g + 1), n_lights, 4)
        defines.update(COMPONENTS=c, LIGHT_INTERP=1)
    else:  # raw (is_per_view rejected unknown ids)
        rgb = p["rgb"]
        v = rgb.shape[0]
        tx = raw_tiles(n_lights)
        ty = -(-n_lights // tx)
        atlas = np.zeros((v, ty * h, tx * w, 3), np.float32)
        for j in range(n_lights):
            y0, x0 = (j // tx) * h, (j % tx) * w
            atlas[:, y0:y0 + h, x0:x0 + w] = rgb[:, :, :, j]
        params, g = atlas, 0
        defines.update(RAW_TILES_X=tx, LIGHT_INTERP=1, RGB_NATIVE=1)
    defines["PARAM_GROUPS"] = max(g, 1)
    defines["N_LIGHT_SAMPLES"] = n_lights
    fields = p[_TEXEL_ARRAY[mid]].shape[0] if per_view else 1
    colour = None if mid == "raw" else _colour(fit.colour)
    cast = (lambda a: None if a is None else to_storage(a, dtype))
    return PackedFit(mid, cast(params), cast(colour), cast(shared), defines, int(fields), (h, w))
