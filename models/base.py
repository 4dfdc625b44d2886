"""The one model interface.

A model says *what* is fitted (parameter layout, the pure jax evaluation, its citation, its GLSL hook);
:mod:`btfbench.fitting.driver` says *how* (streaming, LM settings, colour, the record).  Two kinds exist, as in
Meseth et al. 2003:

* ``per_view = True``: one parameter set per measured view (reflectance field RF_v) and texel, e.g. ``klobe``,
  ``ptm``, ``pca``, ``raw``.  Parameter arrays of a :class:`btfbench.data.fit.Fit` are ``[V, H, W, *shape]``.
* ``per_view = False``: one parameter set per texel for the whole 4D data, e.g. ``lafortune``.
  Arrays are ``[H, W, *shape]``.

Arrays shared by all texels of a field (the PCA basis) are ``[V, *shape]`` and named in ``shared_shapes``.

Colour is handled the same way for every luminance model (paper section 4): the model predicts luminance Y
and the RGB reconstruction is ``Y * colour`` with ``colour`` the texel's average chromatic colour in that
field (``[V, H, W, 3]``; ``[H, W, 3]`` for per-texel models), ``colour = mean(RGB) / mean(Y)``, so that
``Y(colour) = 1``.  ``raw`` overrides :meth:`Model.evaluate_rgb` to return the measured RGB.

How a model is fitted (what the driver calls):

* independent texels (``couples_texels = False``): :meth:`Model.fit_chunk` on chunks of texels;
* texels coupled through shared arrays or stored data (``couples_texels = True``, ``pca``, ``raw``):
  :meth:`Model.fit_stream`, which streams the BTF itself (:func:`btfbench.data.chunks.iter_chunks`).

Frames: light and view vectors ``[..., 3]`` are unit vectors in the tangent frame (z = normal), pointing
away from the surface.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar, NamedTuple

import numpy as np

__all__ = ["Model", "StreamFit"]


class StreamFit(NamedTuple):
    """What :meth:`Model.fit_stream` returns: the arrays of a :class:`btfbench.data.fit.Fit` and the number of
    non-finite input samples it replaced (the driver adds the record)."""

    params: dict
    stats: dict
    colour: Any
    nonfinite: int


class Model(abc.ABC):
    """Abstract base of every reflectance model.  Subclasses are frozen dataclasses whose fields are options."""

    id: ClassVar[str]
    per_view: ClassVar[bool]
    citation: ClassVar[str]
    #: Levenberg-Marquardt preferences filling the ``"auto"`` / ``None`` fields of ``LMOptions`` (keys
    #: ``solver``, ``tol``, ``damping``); empty: ``btfbench.fitting.options.GENERIC_LM``.  Resolved once, by
    #: the driver (:func:`btfbench.fitting.driver.resolved_fit_options`).
    lm_defaults: ClassVar[dict] = {}
    #: True when texels cannot be fitted independently (a basis shared by all texels, stored data): the
    #: driver calls :meth:`fit_stream` instead of :meth:`fit_chunk`.
    couples_texels: ClassVar[bool] = False

    @abc.abstractmethod
    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        """Per-texel (per texel and field for per-view models) parameter arrays: name -> trailing shape."""

    def shared_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        """Per-field arrays shared by all texels of the field (stored once per view): name -> shape."""
        return {}

    def param_count(self, n_lights: int = 81) -> int:
        """Floats stored per texel (per texel and field for per-view models), the average colour included."""
        per_texel = sum(int(np.prod(s)) for s in self.param_shapes(n_lights).values())
        return per_texel + (0 if self.rgb_native else 3)

    @property
    def rgb_native(self) -> bool:
        """True when the model stores RGB itself (``raw``) instead of luminance times average colour."""
        return False

    def memory_bytes(self, height: int, width: int, n_views: int = 81, n_lights: int = 81,
                     dtype="float32") -> int:
        """Texture memory in bytes for an ``height x width`` BTF with ``n_views`` x ``n_lights`` samples."""
        itemsize = np.dtype(dtype).itemsize
        fields = n_views if self.per_view else 1
        texel_floats = self.param_count(n_lights) * height * width * fields
        shared_floats = sum(int(np.prod(s)) for s in self.shared_shapes(n_lights).values()) * fields
        return int((texel_floats + shared_floats) * itemsize)

    def options(self) -> dict[str, Any]:
        return dataclasses.asdict(self) if dataclasses.is_dataclass(self) else {}

    @property
    def label(self) -> str:
        opts = ",".join(f"{k}={v}" for k, v in self.options().items())
        return f"{self.id}({opts})" if opts else self.id

    @abc.abstractmethod
    def evaluate(self, params: dict, light, view):
        """Luminance predicted for one texel (and field): jax, pure.

        ``params``: this model's arrays for one texel (``param_shapes``; for per-view models of one field,
        plus ``shared_shapes`` arrays of that field).  Leading batch dimensions may be added with ``vmap``.
        ``light``: ``[..., 3]``; ``view``: ``[..., 3]`` (ignored by per-view models).  Returns ``[...]``.
        """

    def evaluate_rgb(self, params: dict, colour, light, view):
        """RGB ``[..., 3]``: luminance times the average colour ``[3]`` (see module docstring)."""
        y = self.evaluate(params, light, view)
        return y[..., None] * colour

    def fit_chunk(self, lum, views, lights, options) -> tuple[dict, dict]:
        """Fit ``N`` texels at once (the unit the streaming driver calls).

        ``lum``: ``[V, L, N]`` float32 luminance (lights already restricted to the fitted ones);
        ``views`` ``[V, 3]``, ``lights`` ``[L, 3]``; ``options``: :class:`btfbench.fitting.options.FitOptions`.
        Returns ``(params, stats)``: params name -> ``[V, N, *shape]`` (per-view) or ``[N, *shape]``;
        stats ``converged``, ``iterations``, ``loss``, ``fallback`` -> ``[V, N]`` or ``[N]``.
        Never raises for a bad texel.
        """
        raise NotImplementedError(f"{type(self).__name__} does not fit by texel chunks")

    def fit_stream(self, btf, options) -> StreamFit:
        """Fit the whole BTF at once (``couples_texels`` models): streams texel-row chunks itself
        (:func:`btfbench.data.chunks.iter_chunks`); ``options`` are resolved
        :class:`btfbench.fitting.options.FitOptions`.  Arrays as in :class:`btfbench.data.fit.Fit`."""
        raise NotImplementedError(f"{type(self).__name__} fits independent texels (fit_chunk)")
