"""Storage precisions of a fit's textures, and the fit the shader sees at each (what every score is taken on).

The precisions (:data:`btfbench.models.spec.PRECISIONS`):

* ``f32``: float32 textures, the fit as it is.
* ``f16``: float16 textures; every stored array rounded to half (clipped to +-65504 first).
* ``u8``: 8-bit UNORM textures for the per-texel parameters and the average colour, with a float32 scale and
  offset per *parameter channel*: one scalar of a per-texel array's trailing shape, per field of a per-view
  model (``klobe``: lobe i's a, b, c and n, each in every view), and per colour channel and field.  Per channel
  with ``lo``, ``hi`` its minimum and maximum over the texels (float64)::

      scale  = float32(hi - lo),   offset = float32(lo)
      code   = rint((x - offset) / scale * 255)  clipped to 0..255 (round half to even; 0 where scale = 0)
      value  = float32(code) / 255 * scale + offset      (float32, as the shader's UNORM fetch times scale plus offset)

  so a value comes back within half a step, ``scale / 510``, plus float32 rounding.  The channels a model lists
  in its spec's :attr:`~btfbench.models.spec.ModelSpec.log_storage` (lobe exponents, which span decades and whose error matters
  relative to their size: a lobe ``d^n`` moves by at most ``dn / (e n)``) are quantised as ``log2 x`` and read
  back as ``exp2(value)``, code 0 being exactly 0 and codes 1..255 spanning the positive values -- when every
  value of the channel is >= 0 and the positive ones not all equal, else linearly.  The lobes a spec lists in
  :attr:`~btfbench.models.spec.ModelSpec.unit_lobes` (Lafortune's) are first rewritten as the same lobes with
  the largest axis component 1 (:func:`unit_lobes`), so that no lobe holds a tiny ``rho_s`` against a huge
  ``|C| ** n``, which 8-bit rounding of ``C`` would blow up.  The
  table holds two float32 per channel, the offset and the scale, the scale stored negated for a log2 channel
  (a constant channel, scale 0, is always linear); these 8 bytes per channel and field are what
  :func:`btfbench.experiments.ratedistortion.storage_bytes` counts as shared bytes.  Shared arrays (a PCA basis and mean, a neural decoder, per-view tables) are not
  channels of a texel and stay float16 at ``u8``: a decoder's weights have no per-channel range to share.

A model supports ``u8`` when its spec lists it (:attr:`btfbench.models.spec.ModelSpec.precisions`): its GLSL hook
reads parameters through ``param_fetch`` (``gpu/shaders/btf.frag.glsl`` dequantises there, the one place) and
its :meth:`~btfbench.models.base.Model.gpu_layout` puts each parameter scalar in one texture channel, so the
tables follow the parameters through it.  ``raw`` (a light atlas, many lights per channel) stays float.

:func:`stored_fit` is the fit of what the shader sees at a precision, in the fit's own layout: the CPU reference
(:mod:`btfbench.gpu.reference`) renders it and ``btfbench score --precision`` scores it.  :func:`save_stored`
writes a fit in its 8-bit form (codes and tables in ``params.npz``, :class:`btfbench.data.fit.Fit`); read back, it
is that stored fit, and packing it at ``u8`` again gives the same codes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from btfbench.data.fit import dequantise_u8
from btfbench.data.lightsets import light_sampling_of
from btfbench.models import model_of
from btfbench.models.spec import PRECISIONS

__all__ = ["PRECISIONS", "Quantised", "QuantisedFit", "check_precision", "quantise", "quantise_fit", "unit_lobes",
           "stored_fit", "save_stored", "half", "UNIT_PEAK_MAX", "UNIT_TOLERANCE"]

#: Largest code of an 8-bit UNORM texel (the shader's fetch returns ``code / 255``).
CODE_MAX = 255
#: Largest peak :func:`unit_lobes` gives a lobe (2^32: far above any reflectance, well inside float32).
UNIT_PEAK_MAX = 2.0 ** 32
#: :func:`unit_lobes` keeps a lobe whose largest axis component lies within this factor of 1 (2^(1/16), 4.4 %).
UNIT_TOLERANCE = 2.0 ** (1.0 / 16.0)


def half(a) -> np.ndarray:
    """``a`` rounded to float16, clipped to +-65504 first (an out-of-range value becomes the largest half float,
    not Inf, which would turn a lobe into NaN)."""
    return np.clip(np.asarray(a, np.float32), -65504.0, 65504.0).astype(np.float16)


@dataclass(frozen=True)
class Quantised:
    """The 8-bit form of one per-texel array (module docstring).

    ``codes``: uint8 ``[F, H, W, *shape]`` (F fields; 1 for a per-texel model); ``scale``, ``offset``: float32
    ``[F, *shape]``; ``log``: bool ``[F, *shape]``, True where the channel is stored as log2.
    """

    codes: np.ndarray
    scale: np.ndarray
    offset: np.ndarray
    log: np.ndarray

    def values(self) -> np.ndarray:
        """The dequantised values ``[F, H, W, *shape]`` float32, exactly as the shader computes them
        (:func:`btfbench.data.fit.dequantise_u8`, which reads a fit saved in this form)."""
        return dequantise_u8(self.codes, self.table(), per_view=True)

    def table(self) -> np.ndarray:
        """``[2, F, *shape]`` float32 as the shader reads it: the scale (negated for a log2 channel) and the
        offset."""
        return np.stack([np.where(self.log, -self.scale, self.scale), self.offset]).astype(np.float32)


def quantise(a, log=None, name: str = "array") -> Quantised:
    """Quantise ``a`` ``[F, H, W, *shape]`` to 8 bits per channel (one channel per field and trailing index).

    ``log``: bool ``[*shape]`` (or None): channels to quantise as log2 where all their values are >= 0 and the
    positive ones not all equal (code 0 is then exactly 0, codes 1..255 span the positive values' log2 range).
    ``ValueError`` naming ``name`` for a non-finite value.  Works one field at a time (float64 copies of one
    field only).
    """
    a = np.asarray(a)
    if a.ndim < 3:
        raise ValueError(f"cannot quantise {name}: need [fields, H, W, ...], got shape {a.shape}")
    want = np.zeros(a.shape[3:], bool) if log is None else np.broadcast_to(np.asarray(log, bool), a.shape[3:])
    codes = np.empty(a.shape, np.uint8)
    scale = np.empty((a.shape[0],) + a.shape[3:], np.float32)
    offset = np.empty_like(scale)
    use_log = np.empty(scale.shape, bool)
    for f in range(a.shape[0]):
        x = np.asarray(a[f], np.float64)                                    # [H, W, *shape]
        if not np.isfinite(x).all():
            raise ValueError(f"cannot quantise {name}: it holds non-finite values")
        positive = x > 0
        with np.errstate(divide="ignore"):
            y = np.log2(np.where(positive, x, 1.0))
        pos_min = np.where(positive, y, np.inf).min(axis=(0, 1))
        pos_max = np.where(positive, y, -np.inf).max(axis=(0, 1))
        use_log[f] = want & (x.min(axis=(0, 1)) >= 0) & (pos_max > pos_min)
        lo = np.where(use_log[f], pos_min, x.min(axis=(0, 1)))
        hi = np.where(use_log[f], pos_max, x.max(axis=(0, 1)))
        # a log2 channel maps its smallest positive value to code 1 (code 0 is 0): scale 255/254 of the span
        span = np.where(use_log[f], (hi - lo) * CODE_MAX / (CODE_MAX - 1), hi - lo)
        scale[f] = span
        offset[f] = np.where(use_log[f], lo - span / CODE_MAX, lo)
        s = scale[f].astype(np.float64)
        v = np.where(use_log[f], y, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(s > 0, (v - offset[f].astype(np.float64)) / np.where(s > 0, s, 1.0), 0.0)
        c = np.clip(np.rint(t * CODE_MAX), 0, CODE_MAX)
        codes[f] = np.where(use_log[f], np.where(positive, np.maximum(c, 1), 0), c)
    return Quantised(codes, scale, offset, use_log)


def unit_lobes(a, peak: int, axis, exponent: int) -> np.ndarray:
    """Lobes ``peak * max(sum_i axis_i w_i, 0) ** exponent`` rewritten with the largest ``|axis_i|`` 1 (at most
    :data:`UNIT_PEAK_MAX` for the peak): ``a`` ``[..., m]`` float -> ``[..., m]`` float32, the same lobes.

    With ``t = max_i |axis_i|``: ``axis / t`` and ``peak * t ** exponent``.  For a Lafortune lobe (``w`` the
    products ``l_i v_i`` of unit directions, ``sum_i |l_i v_i| <= 1``) the new peak is the lobe's largest value
    over the hemisphere, so it stays near the data: the stored ``peak`` and ``|C|`` of a fit can be 1e-20 and
    795 for a lobe of exponent 83, whose value the rounding of 8-bit ``C`` would move by a factor 1e5.  Where
    ``peak * t ** exponent`` would exceed :data:`UNIT_PEAK_MAX`, ``t`` is lowered to meet it (some
    ``|axis_i|`` then stay above 1).  A lobe with ``t`` within :data:`UNIT_TOLERANCE` of 1 (one read back from
    8-bit storage) is kept as it is, so quantising it again gives the same codes.
    """
    x = np.asarray(a, np.float64).copy()
    axis = list(axis)
    rho, n = x[..., peak], x[..., exponent]
    t = np.max(np.abs(x[..., axis]), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        log_rho = np.log2(np.where(rho > 0, rho, 1.0))
        room = np.where((rho > 0) & (n > 0), (np.log2(UNIT_PEAK_MAX) - log_rho) / np.where(n > 0, n, 1.0), np.inf)
        t = np.minimum(t, np.exp2(room))
        log_t = np.log2(np.where(t > 0, t, 1.0))
    rescale = (t > 0) & (np.abs(log_t) > np.log2(UNIT_TOLERANCE))
    x[..., axis] = np.where(rescale[..., None], x[..., axis] / np.where(rescale, t, 1.0)[..., None], x[..., axis])
    x[..., peak] = np.where(rescale & (rho > 0), np.exp2(log_rho + n * log_t), rho)
    return x.astype(np.float32)


def check_precision(model, precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS` and ``model`` (a model instance) supports it; else one
    ``ValueError`` naming the model and what it supports."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown storage precision {precision!r}; one of {', '.join(PRECISIONS)}")
    spec = getattr(model, "spec", None)
    supported = tuple(spec.precisions) if spec is not None else ("f32", "f16")
    if precision not in supported:
        raise ValueError(f"model {model.id} has no {precision} storage; it stores {', '.join(supported)}")
    return precision


@dataclass(frozen=True)
class QuantisedFit:
    """The 8-bit form of a fit: :class:`Quantised` per per-texel array (``params``, fit order) and for the
    colour (``None`` for RGB-native models); ``fields``: F; ``per_view``: the fit's layout."""

    params: dict
    colour: Quantised | None
    fields: int
    per_view: bool

    def fit_layout(self, q: np.ndarray) -> np.ndarray:
        """An ``[F, H, W, ...]`` array of this form in the fit's layout (per-texel models drop F)."""
        return q if self.per_view else q[0]

    @property
    def table_bytes(self) -> int:
        """Bytes of the quantisation tables (2 float32 per channel and field)."""
        return int(sum(2 * 4 * p.scale.size for p in self.parts()))

    def parts(self) -> list:
        """The :class:`Quantised` arrays: the parameters, then the colour."""
        return list(self.params.values()) + ([self.colour] if self.colour is not None else [])

    @property
    def nbytes(self) -> int:
        """Bytes of the 8-bit form: the codes (one byte per value) and the tables."""
        return int(sum(p.codes.nbytes for p in self.parts())) + self.table_bytes


def _per_texel_names(model, fit) -> list[str]:
    return list(model.param_shapes(len(light_sampling_of(fit))))


def quantise_fit(fit) -> QuantisedFit:
    """The ``u8`` form of ``fit`` (module docstring); ``ValueError`` when its model has no ``u8`` storage."""
    model = model_of(fit)
    check_precision(model, "u8")
    per_view = bool(fit.per_view)
    lead = (lambda a: a) if per_view else (lambda a: a[None])
    log_channels = dict(getattr(model.spec, "log_storage", None) or {})
    lobe_forms = dict(getattr(model.spec, "unit_lobes", None) or {})
    params = {}
    for name in _per_texel_names(model, fit):
        a = lead(np.asarray(fit.params[name], np.float32))
        if name in lobe_forms:
            a = unit_lobes(a, *lobe_forms[name])
        mask = np.zeros(a.shape[3:], bool)
        for index in log_channels.get(name, ()):
            mask[..., index] = True
        params[name] = quantise(a, mask, f"{fit.model_id} parameter {name!r}")
    colour = None if fit.colour is None or model.rgb_native else quantise(
        lead(np.asarray(fit.colour, np.float32)), None, f"{fit.model_id} colour")
    return QuantisedFit(params, colour, int(fit.n_fields), per_view)


def stored_fit(fit, precision: str = "f32"):
    """The fit of what the shader sees at ``precision`` (a :class:`btfbench.data.fit.Fit` in the same layout,
    float32 arrays): ``f32`` the fit itself, ``f16`` every array rounded to half, ``u8`` the per-texel
    parameters and colour dequantised from their 8-bit codes (:func:`quantise_fit`) and the shared arrays
    rounded to half.  ``light_dirs`` (a sampling, not a texture) is kept."""
    model = model_of(fit)
    check_precision(model, precision)
    if precision == "f32":
        return fit
    shared_value = lambda a: half(a).astype(np.float32)  # noqa: E731  (f16 and the shared arrays at u8)
    if precision == "f16":
        params = {k: (v if k == "light_dirs" else shared_value(v)) for k, v in fit.params.items()}
        colour = None if fit.colour is None else shared_value(fit.colour)
    else:
        q = quantise_fit(fit)
        params = {}
        for k, v in fit.params.items():
            if k in q.params:
                params[k] = q.fit_layout(q.params[k].values())
            else:
                params[k] = v if k == "light_dirs" else shared_value(v)
        colour = fit.colour if q.colour is None else q.fit_layout(q.colour.values())
    record = dict(fit.record, storage=precision)
    return dataclasses.replace(fit, params=params, colour=colour, record=record)


def save_stored(fit, path, precision: str = "u8", overwrite: bool = False):
    """Save ``fit`` as stored at ``precision``: ``u8`` writes the per-texel parameters and colour as 8-bit codes
    with their tables (a quarter of the float32 bytes) and the shared arrays rounded to half; ``f16`` / ``f32``
    write :func:`stored_fit` as float arrays.  Returns the path (:meth:`btfbench.data.fit.Fit.save`)."""
    stored = stored_fit(fit, precision)
    if precision != "u8":
        return stored.save(path, overwrite=overwrite)
    q = quantise_fit(fit)
    arrays = {name: (q.fit_layout(a.codes), a.table()) for name, a in q.params.items()}
    if q.colour is not None:
        arrays["colour"] = (q.fit_layout(q.colour.codes), q.colour.table())
    return stored.save(path, overwrite=overwrite, quantised=arrays)
