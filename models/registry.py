"""The model registry: model ids -> classes, filled explicitly by :func:`register`.

Built-in models register when :mod:`btfbench.models` is imported (one import per model file).  Models from
other packages register through the ``btfbench.models`` entry-point group or an explicit ``module:Class``
spec (:func:`load_plugin`); see :mod:`btfbench.models.plugins`.
"""

from __future__ import annotations

from importlib import metadata

from btfbench.data.errors import BTFFormatError
from btfbench.data.fit import Fit
from btfbench.models.base import Model

__all__ = ["MODELS", "register", "model_class", "get_model", "model_of", "load_fit", "check_fit", "ENTRY_POINT_GROUP",
           "entry_point_names", "load_entry_points"]

#: Entry-point group of installed plugin models (see :mod:`btfbench.models.plugins`).
ENTRY_POINT_GROUP = "btfbench.models"

_loaded_entry_points = False

#: id -> model class.
MODELS: dict[str, type] = {}


def register(cls: type) -> type:
    """Add a model class to :data:`MODELS` under ``cls.id``; raises on a duplicate id."""
    model_id = getattr(cls, "id", None)
    if not model_id:
        raise TypeError(f"{cls.__name__} has no id")
    if model_id in MODELS and MODELS[model_id] is not cls:
        raise ValueError(f"model id {model_id!r} registered twice ({MODELS[model_id].__name__}, {cls.__name__})")
    MODELS[model_id] = cls
    return cls


def model_class(model_id: str) -> type:
    """The class registered as ``model_id``; an id not registered yet is looked up among the installed plugins
    (:func:`load_entry_points`) before it is called unknown (``ValueError``)."""
    if model_id not in MODELS and not _loaded_entry_points:
        load_entry_points()
    try:
        return MODELS[model_id]
    except KeyError:
        raise ValueError(f"unknown model {model_id!r}; known: {', '.join(sorted(MODELS))}") from None


def get_model(model_id: str, **options):
    """An instance of the model ``model_id`` (:func:`model_class`) with ``options``."""
    return model_class(model_id)(**options)


def model_of(fit: Fit):
    """The model instance a :class:`Fit` was made with (options missing from older files read as the model's
    :meth:`btfbench.models.base.Model.legacy_options` says)."""
    cls = model_class(fit.model_id)
    return cls(**cls.legacy_options(dict(fit.options)))


def check_fit(fit: Fit, path=None) -> Fit:
    """``fit`` checked against its model's declared layout (per-view flag, parameter names and trailing
    shapes); fills in the layout of a version-1 file.  Raises :class:`BTFFormatError` naming ``path``."""
    where = path if path is not None else f"fit of {fit.model_id!r}"
    try:
        model = model_of(fit)
    except (ValueError, TypeError) as exc:
        raise BTFFormatError(where, f"model {fit.model_id!r} with options {fit.options}: {exc}") from None
    if fit.per_view is None:
        fit.per_view = bool(model.per_view)
        fit.shared = tuple(k for k in fit.params if k in model.shared_shapes(1))
    if fit.per_view != bool(model.per_view):
        raise BTFFormatError(where, f"stored per_view={fit.per_view} but {fit.model_id} is "
                                    f"{'per view' if model.per_view else 'per texel'}")
    lead = 3 if fit.per_view else 2
    names = dict.fromkeys(model.param_shapes(1))
    missing = [k for k in names if k not in fit.params]
    if missing:
        raise BTFFormatError(where, f"{model.label} needs parameter arrays {missing}; found {sorted(fit.params)}")
    for name in names:
        arr = fit.params[name]
        n_lights = _light_count(fit, model)
        want = tuple(model.param_shapes(n_lights)[name])
        if arr.ndim != lead + len(want) or tuple(arr.shape[lead:]) != want:
            raise BTFFormatError(where, f"parameter {name!r} has shape {tuple(arr.shape)}; {model.label} "
                                        f"stores [{'V, ' if fit.per_view else ''}H, W, {', '.join(map(str, want))}]")
    return fit


def _light_count(fit: Fit, model) -> int:
    """Lights the light dimension of the parameters refers to (the fitted ones)."""
    dirs = fit.params.get("light_dirs")
    if dirs is not None:
        return int(dirs.shape[-2])
    return len(fit.record.get("fitted_lights", ())) or len(fit.light_sampling)


def load_fit(path) -> Fit:
    """:meth:`Fit.load` followed by :func:`check_fit` (a clear error naming ``path`` for any mismatch)."""
    return check_fit(Fit.load(path), path)


def entry_point_names() -> list[str]:
    """Names in the ``btfbench.models`` entry-point group of the installed distributions (nothing imported)."""
    return sorted({ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)})


def load_entry_points() -> list[type]:
    """Load and register every installed ``btfbench.models`` entry point (once); returns the classes.

    A broken plugin raises one ``ValueError`` naming its distribution and entry point.
    """
    global _loaded_entry_points
    classes = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep.dist, "name", "?") if getattr(ep, "dist", None) else "?"
        try:
            cls = ep.load()
        except Exception as exc:  # a third-party import can fail in any way; report it as one error
            raise ValueError(f"plugin entry point {ep.name!r} = {ep.value!r} of {dist}: {type(exc).__name__}: "
                             f"{exc}") from None
        if not (isinstance(cls, type) and issubclass(cls, Model)):
            raise ValueError(f"plugin entry point {ep.name!r} = {ep.value!r} of {dist}: not a Model subclass")
        if getattr(cls, "id", None) != ep.name:
            raise ValueError(f"plugin entry point {ep.name!r} = {ep.value!r} of {dist}: class id "
                             f"{getattr(cls, 'id', None)!r} differs from the entry point's name")
        if MODELS.get(cls.id) is not cls:
            register(cls)
        classes.append(cls)
    _loaded_entry_points = True
    return classes
