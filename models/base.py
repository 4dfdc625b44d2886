"""The one model interface, the registry and the fitted-model container.

A model says *what* is fitted (parameter layout, the pure jax evaluation, its citation); :mod:`fitting` says
*how*.  Two kinds exist, as in Meseth et al. 2003:

* ``per_view = True``: one parameter set per measured view (reflectance field RF_v) and texel, e.g. ``klobe``,
  ``ptm``, ``pca``, ``raw``.  Parameter arrays of a :class:`Fit` are ``[V, H, W, *shape]``.
* ``per_view = False``: one parameter set per texel for the whole 4D data, e.g. ``lafortune``.
  Arrays are ``[H, W, *shape]``.

Arrays shared by all texels of a field (the PCA basis) are ``[V, *shape]`` and named in ``shared_shapes``.

Colour is handled the same way for every luminance model (paper section 4): the model predicts luminance Y
and the RGB reconstruction is ``Y * colour`` with ``colour`` the texel's average chromatic colour in that
field (``[V, H, W, 3]``; ``[H, W, 3]`` for per-texel models), ``colour = mean(RGB) / mean(Y)``, so that
``Y(colour) = 1``.  ``raw`` overrides :meth:`Model.evaluate_rgb` to return the measured RGB.

Frames: light and view vectors ``[..., 3]`` are unit vectors in the tangent frame (z = normal), pointing
away from the surface.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from btf.directions import Sampling

__all__ = ["Model", "Fit", "MODELS", "register", "get_model", "FIT_FORMAT"]

FIT_FORMAT = "btfbench-fit"


class Model(abc.ABC):
    """Abstract base of every reflectance model.  Subclasses are frozen dataclasses whose fields are options."""

    id: ClassVar[str]
    per_view: ClassVar[bool]
    citation: ClassVar[str]
    #: Levenberg-Marquardt preferences filling the ``"auto"`` / ``None`` fields of ``LMOptions`` (keys
    #: ``solver``, ``tol``, ``damping``); empty: ``fitting.options.GENERIC_LM``.
    lm_defaults: ClassVar[dict] = {}

    def lm_options(self, lm):
        """``lm`` (:class:`fitting.options.LMOptions`) with this model's preferences resolved."""
        return lm.resolved(**self.lm_defaults)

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
        ``views`` ``[V, 3]``, ``lights`` ``[L, 3]``; ``options``: :class:`fitting.options.FitOptions`.
        Returns ``(params, stats)``: params name -> ``[V, N, *shape]`` (per-view) or ``[N, *shape]``;
        stats ``converged``, ``iterations``, ``loss``, ``fallback`` -> ``[V, N]`` or ``[N]``.
        Never raises for a bad texel.
        """
        raise NotImplementedError(f"{type(self).__name__} does not fit by texel chunks")

    def fit(self, btf, options=None) -> "Fit":
        """Fit this model to a :class:`btf.container.BTF`; never raises for a bad texel (see ``Fit.stats``).

        The default streams chunks of texels through :meth:`fit_chunk` (see :func:`fitting.driver.fit_btf`);
        models whose fit couples texels (the PCA basis) override this.
        """
        from fitting.driver import fit_btf

        return fit_btf(self, btf, options)


MODELS: dict[str, type[Model]] = {}


def register(cls: type[Model]) -> type[Model]:
    """Add a model class to :data:`MODELS` under ``cls.id``; raises on a duplicate id."""
    model_id = getattr(cls, "id", None)
    if not model_id:
        raise TypeError(f"{cls.__name__} has no id")
    if model_id in MODELS:
        raise ValueError(f"model id {model_id!r} registered twice ({MODELS[model_id].__name__}, {cls.__name__})")
    MODELS[model_id] = cls
    return cls


def get_model(model_id: str, **options) -> Model:
    import models  # noqa: F401  (fills the registry)

    try:
        cls = MODELS[model_id]
    except KeyError:
        raise ValueError(f"unknown model {model_id!r}; known: {sorted(MODELS)}") from None
    return cls(**options)


@dataclass
class Fit:
    """A fitted model: parameters, average colours, per-texel convergence statistics and a record.

    ``params``: name -> ``[V, H, W, *shape]`` (per-view) or ``[H, W, *shape]``; shared arrays ``[V, *shape]``.
    ``colour``: ``[V, H, W, 3]`` or ``[H, W, 3]`` (``None`` for RGB-native models).
    ``stats``: ``converged`` (bool), ``iterations`` (int), ``loss`` (float; mean squared luminance residual),
    each ``[V, H, W]`` or ``[H, W]``; plus ``fallback`` (bool: non-finite result replaced by the initial guess).
    ``record``: model id, options, data content hash, code version, fit wall time, convergence summary.
    """

    model_id: str
    options: dict[str, Any]
    params: dict[str, np.ndarray]
    colour: np.ndarray | None
    view_sampling: Sampling
    light_sampling: Sampling
    stats: dict[str, np.ndarray] = field(default_factory=dict)
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def model(self) -> Model:
        return get_model(self.model_id, **self.options)

    @property
    def height(self) -> int:
        return int(self._texel_shape()[0])

    @property
    def width(self) -> int:
        return int(self._texel_shape()[1])

    def _texel_shape(self) -> tuple[int, int]:
        model = self.model
        names = list(model.param_shapes(len(self.light_sampling)))
        if not names:
            raise ValueError("model has no per-texel parameters")
        arr = self.params[names[0]]
        return arr.shape[1:3] if model.per_view else arr.shape[0:2]

    def field_params(self, view: int) -> dict[str, np.ndarray]:
        """Parameters of one reflectance field ``view`` (per-view) or the texel arrays (per-texel models)."""
        model = self.model
        if not model.per_view:
            return dict(self.params)
        return {k: v[view] for k, v in self.params.items()}

    # --- persistence -----------------------------------------------------------------------------------
    def save(self, path, overwrite: bool = False) -> Path:
        """Write to folder ``path`` (``params.npz`` + ``fit.json``), atomically."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: already exists (pass --force to replace it)")
        for name, arr in self.params.items():
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{path}: parameter {name!r} holds non-finite values; refusing to save")
        tmp = path.parent / f".{path.name}.partial-{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        try:
            arrays = {f"param__{k}": v for k, v in self.params.items()}
            arrays.update({f"stat__{k}": v for k, v in self.stats.items()})
            if self.colour is not None:
                arrays["colour"] = self.colour
            np.savez(tmp / "params.npz", **arrays)
            meta = {
                "format": FIT_FORMAT,
                "version": 1,
                "model": self.model_id,
                "options": self.options,
                "view_sampling": self.view_sampling.to_json(),
                "light_sampling": self.light_sampling.to_json(),
                "record": self.record,
            }
            (tmp / "fit.json").write_text(json.dumps(meta, indent=1, default=json_default))
            if path.exists():
                old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @staticmethod
    def is_fit(path) -> bool:
        p = Path(path) / "fit.json"
        if not p.is_file():
            return False
        try:
            return json.loads(p.read_text()).get("format") == FIT_FORMAT
        except ValueError:
            return False

    @staticmethod
    def load(path) -> "Fit":
        from btf.errors import BTFFormatError

        path = Path(path)
        try:
            meta = json.loads((path / "fit.json").read_text())
        except FileNotFoundError:
            raise BTFFormatError(path / "fit.json", "missing (not a btfbench fit)") from None
        except ValueError as exc:
            raise BTFFormatError(path / "fit.json", f"unparsable JSON: {exc}") from None
        if meta.get("format") != FIT_FORMAT:
            raise BTFFormatError(path / "fit.json", f"format {meta.get('format')!r} is not {FIT_FORMAT!r}")
        with np.load(path / "params.npz") as z:
            params = {k[len("param__"):]: z[k] for k in z.files if k.startswith("param__")}
            stats = {k[len("stat__"):]: z[k] for k in z.files if k.startswith("stat__")}
            colour = z["colour"] if "colour" in z.files else None
        return Fit(
            model_id=meta["model"],
            options=meta.get("options", {}),
            params=params,
            colour=colour,
            view_sampling=Sampling.from_json(meta["view_sampling"]),
            light_sampling=Sampling.from_json(meta["light_sampling"]),
            stats=stats,
            record=meta.get("record", {}),
        )


def json_default(obj):
    """``json.dumps(default=...)`` for numpy scalars/arrays, paths and objects with ``to_json()``."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "to_json"):
        return obj.to_json()
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")
