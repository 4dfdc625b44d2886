"""The one model interface.

A model says *what* is fitted (parameter layout, the pure jax evaluation, its citation, its GLSL hook);
:mod:`btfbench.fitting.driver` says *how* (streaming, LM settings, colour, the record).  Two kinds exist, as in
Meseth et al. 2003:

* ``per_view = True``: one parameter set per measured view (reflectance field RF_v) and texel, e.g. ``klobe``,
  ``ptm``, ``pca``, ``raw``.  Parameter arrays of a :class:`btfbench.data.fit.Fit` are ``[V, H, W, *shape]``.
* ``per_view = False``: one parameter set per texel for the whole 4D data, e.g. ``lafortune``.
  Arrays are ``[H, W, *shape]``.

Arrays shared by all texels of a field (the PCA basis) are ``[V, *shape]`` and named in ``shared_shapes``;
a per-texel model has one field, so its shared arrays (the ``neural`` decoder) are ``[*shape]``.

Colour is handled the same way for every luminance model (paper section 4): the model predicts luminance Y
and the RGB reconstruction is ``Y * colour`` with ``colour`` the texel's average chromatic colour in that
field (``[V, H, W, 3]``; ``[H, W, 3]`` for per-texel models), ``colour = mean(RGB) / mean(Y)``, so that
``Y(colour) = 1``.  ``raw`` overrides :meth:`Model.evaluate_rgb` to return the measured RGB.

How a model is fitted (what the driver calls):

* independent texels (``couples_texels = False``): :meth:`Model.fit_chunk` on chunks of texels;
* texels coupled through shared arrays or stored data (``couples_texels = True``, ``pca``, ``raw``):
  :meth:`Model.fit_stream`, which streams the BTF itself (:func:`btfbench.data.chunks.iter_chunks`).

How a model is rendered (what :mod:`btfbench.gpu` asks): :attr:`Model.glsl_hook` (where its GLSL evaluation
hook is) and :meth:`Model.gpu_layout` (its parameters in the order the hook reads them, plus the hook's build
defines).  The GPU code holds no per-model facts; it groups the layout into RGBA texture layers.

Test data: :meth:`Model.random_params` draws plausible random parameters in the model's layout;
:func:`btfbench.models.testing.random_fit` wraps them into a :class:`btfbench.data.fit.Fit`.

Frames: light and view vectors ``[..., 3]`` are unit vectors in the tangent frame (z = normal), pointing
away from the surface.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar, NamedTuple

import numpy as np

__all__ = ["Model", "SPEC_FACTS", "StreamFit", "TextureLayers", "smooth_map"]

#: The class attributes a model with a spec takes from it.
SPEC_FACTS = ("id", "per_view", "citation", "couples_texels", "lm_defaults")


def smooth_map(rng: np.random.Generator, shape: tuple[int, int], scale: float) -> np.ndarray:
    """A spatially smooth random map ``[H, W]`` (float64): three low-frequency cosines over the texel grid,
    ``scale`` times their mean.  Draws 9 uniforms from ``rng`` (for :meth:`Model.random_params`)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    out = np.zeros((h, w))
    for _ in range(3):
        fx, fy, ph = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
        out += np.cos(2 * np.pi * (fx * x + fy * y) + ph)
    return scale * out / 3


class TextureLayers:
    """A texture array ``[layers, h, w, C]`` made one layer at a time: ``layer(i)`` -> ``[h, w, C]``.

    What :meth:`Model.gpu_layout` may return as ``texels`` when the layout is texture layers already (it defines
    ``PARAM_GROUPS``) and too large to build whole beside the fit: ``raw`` at the paper's 256^2 x 81 x 81 is a
    5.2 GB float32 light atlas, on top of the 4.8 GB fit and the 5.2 GB the GL driver allocates for the texture.
    The GL renderer uploads it layer by layer (:class:`btfbench.gpu.renderer.GLRenderer`); ``np.asarray`` builds
    the whole array (the WebGL export, tests).  ``storage``: a function applied to each layer as it is made
    (:func:`btfbench.gpu.packing.to_storage`), with ``dtype`` the dtype it returns.
    """

    def __init__(self, shape, make, dtype=np.float32, storage=None):
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self._make = make
        self._storage = storage

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def nbytes(self) -> int:
        return self.size * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def layer(self, i: int) -> np.ndarray:
        """Layer ``i`` ``[h, w, C]``, C-contiguous, in :attr:`dtype`."""
        a = np.asarray(self._make(int(i)))
        if self._storage is not None:
            a = self._storage(a)
        if a.shape != self.shape[1:]:
            raise ValueError(f"texture layer {i}: shape {a.shape}, expected {self.shape[1:]}")
        return np.ascontiguousarray(a, self.dtype)

    def with_storage(self, storage, dtype) -> "TextureLayers":
        """The same layers passed through ``storage`` (returning ``dtype``) as each is made."""
        first = self._storage
        both = storage if first is None else (lambda a: storage(first(a)))
        return TextureLayers(self.shape, self._make, dtype, both)

    def __array__(self, dtype=None, copy=None):
        out = np.empty(self.shape, self.dtype)
        for i in range(self.shape[0]):
            out[i] = self.layer(i)
        return out if dtype is None else out.astype(dtype, copy=False)


class StreamFit(NamedTuple):
    """What :meth:`Model.fit_stream` returns: the arrays of a :class:`btfbench.data.fit.Fit`, the number of
    non-finite input samples it replaced and, optionally, model-specific entries for the fit record (e.g. the
    ``neural`` model's ``training``: optimiser, schedule, seed, loss curve); the driver adds the rest of the
    record, and its own keys win over these."""

    params: dict
    stats: dict
    colour: Any
    nonfinite: int
    record: dict | None = None


class Model(abc.ABC):
    """Abstract base of every reflectance model.  Subclasses are frozen dataclasses whose fields are options."""

    #: The model's spec (:class:`btfbench.models.spec.ModelSpec`): its facts as plain values, read without
    #: importing the model.  A class that sets it takes :data:`SPEC_FACTS` (``id``, ``per_view``, ``citation``,
    #: ``couples_texels``, ``lm_defaults``) from it (:meth:`__init_subclass__`).  ``None``: the registry reads a
    #: spec from the class.
    spec: ClassVar[Any] = None
    id: ClassVar[str]
    per_view: ClassVar[bool]
    citation: ClassVar[str]
    #: Levenberg-Marquardt preferences filling the ``"auto"`` / ``None`` fields of ``LMOptions`` (keys
    #: ``solver``, ``tol``, ``damping``, ``scaling``); empty: ``btfbench.fitting.options.GENERIC_LM``.  Resolved once, by
    #: the driver (:func:`btfbench.fitting.driver.resolved_fit_options`).
    lm_defaults: ClassVar[dict] = {}
    #: True when texels cannot be fitted independently (a basis shared by all texels, stored data): the
    #: driver calls :meth:`fit_stream` instead of :meth:`fit_chunk`.
    couples_texels: ClassVar[bool] = False
    #: Where the model's GLSL evaluation hook is: the file the shared program ``gpu/shaders/btf.frag.glsl``
    #: includes as ``models/{MODEL}.glsl``.  ``None`` (built-in models): ``btfbench/gpu/shaders/models/<id>.glsl``.
    #: A plugin model sets it to the ``.glsl`` file it ships: a path (``str`` / ``os.PathLike``) or an
    #: ``importlib.resources`` Traversable, e.g. ``importlib.resources.files("my_pkg") / "my_model.glsl"``.
    #: The hook defines ``void model_load(int field, ivec2 texel)`` and
    #: ``float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w)`` (RGB-native models:
    #: ``vec3 model_rgb(...)``), reading the textures :meth:`gpu_layout` fills; its own ``#include`` s resolve
    #: next to it first, then in ``gpu/shaders`` (e.g. ``lobe.glsl``, the overflow-safe power).
    glsl_hook: ClassVar[Any] = None
    #: Order in which the default :meth:`gpu_layout` concatenates the per-texel parameter arrays (the order the
    #: GLSL hook reads them); empty: the order of :meth:`param_shapes`.
    gpu_params: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        spec = cls.__dict__.get("spec")
        if spec is not None:
            for name in SPEC_FACTS:
                if name not in cls.__dict__:
                    setattr(cls, name, getattr(spec, name))

    @classmethod
    def legacy_options(cls, options: dict) -> dict:
        """``options`` of a stored fit completed with what an option added later meant before it existed
        (e.g. ``lafortune``'s ``cosine``); default: unchanged."""
        return options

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

    @property
    def eval_floats(self) -> int:
        """Floats per (texel, light) sample in the widest intermediate array of :meth:`evaluate` (a decoder's
        hidden width, a lobe sum's terms).  Scoring sizes its evaluation calls by it
        (:func:`btfbench.fitting.evaluation.eval_rows`), so that a call's intermediates stay in the CPU's cache;
        the values do not depend on it."""
        return 4

    def memory_bytes(self, height: int, width: int, n_views: int = 81, n_lights: int = 81,
                     dtype="float32") -> int:
        """Texture memory in bytes for an ``height x width`` BTF with ``n_views`` x ``n_lights`` samples."""
        itemsize = np.dtype(dtype).itemsize
        fields = n_views if self.per_view else 1
        texel_floats = self.param_count(n_lights) * height * width * fields
        shared_floats = sum(int(np.prod(s)) for s in self.shared_shapes(n_lights).values()) * fields
        return int((texel_floats + shared_floats) * itemsize)

    # --- rendering (btfbench.gpu) ---------------------------------------------------------------------
    def gpu_defines(self, n_lights: int) -> dict[str, Any]:
        """The GLSL hook's own build defines (e.g. ``LOBES``), used by the default :meth:`gpu_layout`."""
        return {}

    def gpu_layout(self, params: dict, n_lights: int) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]]:
        """The fit's parameters as the GLSL hook reads them: ``(texels, shared, defines)``.

        ``params``: the fit's arrays (:class:`btfbench.data.fit.Fit` layout, float32; ``light_dirs`` left out);
        ``n_lights``: lights the light dimension refers to.  Returns

        * ``texels`` ``[F, H, W, P]`` float32: per field (F = the views of a per-view model, 1 otherwise) and
          texel the ``P`` floats in hook order.  The GPU code zero-pads them to ``ceil(P / 4)`` RGBA groups,
          texture layer ``field * groups + g`` holding floats ``4g .. 4g + 3`` (define ``PARAM_GROUPS``).
          When ``defines`` holds ``PARAM_GROUPS`` itself, ``texels`` is already the texture array
          ``[F * PARAM_GROUPS, h, w, C]`` (``C <= 4``) and is stored as it is (``raw``'s light atlas), either
          an array or a :class:`TextureLayers` made one layer at a time.
        * ``shared`` ``[rows, L, 4]`` float32 per-field arrays for the 2D texture ``u_shared``, or ``None``.
        * ``defines``: the hook's build defines (:meth:`gpu_defines` by default); the GPU code adds ``MODEL``,
          ``PER_VIEW``, ``PARAM_GROUPS``, ``N_LIGHT_SAMPLES`` and, for RGB-native models, ``RGB_NATIVE``.

        The default concatenates the per-texel arrays of :attr:`gpu_params` (default: :meth:`param_shapes`
        order), each flattened per texel (C order); override it only where the hook reads another layout.
        """
        names = self.gpu_params or tuple(self.param_shapes(n_lights))
        lead = 3 if self.per_view else 2
        parts = []
        for name in names:
            a = np.asarray(params[name], np.float32)
            parts.append(a.reshape(a.shape[:lead] + (-1,)))
        texels = np.concatenate(parts, axis=-1)
        if not self.per_view:
            texels = texels[None]
        return texels, None, dict(self.gpu_defines(n_lights))

    # --- the fit record -------------------------------------------------------------------------------
    def record_entries(self, params: dict) -> dict[str, Any]:
        """Model-specific entries for the fit record, computed from the fitted ``params`` (the fit layout,
        :meth:`param_shapes`); JSON-able.  :func:`btfbench.fitting.driver.assemble_fit` adds them under the
        driver's own keys (e.g. ``klobe``'s ``lobes_used`` histogram).  Default: none."""
        return {}

    # --- test data ------------------------------------------------------------------------------------
    def random_params(self, rng: np.random.Generator, views, lights, height: int, width: int,
                      smooth_base=None, colour=None) -> dict[str, np.ndarray]:
        """Plausible random parameters of an ``height x width`` fit: name -> array in the fit layout
        (``[V, H, W, *shape]`` / ``[H, W, *shape]`` per texel, ``[V, *shape]`` shared), for tests, benchmarks
        and golden images (:func:`btfbench.models.testing.random_fit`).

        ``views`` ``[V, 3]`` / ``lights`` ``[L, 3]``: the measured directions (V fields; L lights of the light
        dimension).  ``smooth_base``: ``None`` for independent values per field and texel, or a smooth map
        ``[H, W]`` (:func:`smooth_map`) the parameters should vary with, slowly over texels and views, like
        real fits.  ``colour``: the fit's average colour ``[V, H, W, 3]``, already drawn (RGB-native models
        may build their RGB from it).  Draws from ``rng`` only, in a fixed order.

        The default draws uniform ``[0, 1)`` values for every :meth:`param_shapes` and :meth:`shared_shapes`
        array, in that order (``light_dirs`` is set to ``lights``); models override it with values their
        evaluation and GLSL hook handle well.
        """
        v, n_lights = len(views), len(lights)
        lead = (v, height, width) if self.per_view else (height, width)
        out = {k: rng.uniform(0.0, 1.0, lead + tuple(s)).astype(np.float32)
               for k, s in self.param_shapes(n_lights).items()}
        for k, s in self.shared_shapes(n_lights).items():
            if k == "light_dirs":
                out[k] = np.broadcast_to(np.asarray(lights, np.float32), (v, n_lights, 3)).copy()
            else:
                out[k] = rng.uniform(0.0, 1.0, (v,) + tuple(s)).astype(np.float32)
        return out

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
