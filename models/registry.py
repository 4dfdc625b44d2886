"""The model registry: model ids -> specs (:mod:`btfbench.models.spec`) and the classes loaded from them.

Every model has a spec, read without importing the model: the built-ins' from ``models/<id>_spec.py``
(:data:`btfbench.models.spec.BUILTIN`), registered when this module is imported; a model class is imported the
first time it is needed (:func:`model_class`, from its spec's class path) and registers itself with
:func:`register`.  Models
from other packages register through the ``btfbench.models`` entry-point group (a spec, or a class as before) or
an explicit ``module:Class`` (:func:`btfbench.models.plugins.load_plugin`); a class registered without a spec
gets one read from its dataclass fields (:func:`btfbench.models.spec.spec_from_class`).
"""

from __future__ import annotations

from importlib import metadata

from btfbench.data.errors import BTFFormatError
from btfbench.data.fit import Fit
from btfbench.models.base import Model
from btfbench.models.spec import BUILTIN, ModelSpec, builtin_specs, spec_from_class

__all__ = ["MODELS", "SPECS", "BUILTIN", "register", "register_spec", "spec_of", "all_specs", "check_options",
           "model_class", "load_builtins", "get_model", "model_of", "load_fit", "check_fit", "ENTRY_POINT_GROUP",
           "entry_point_names", "load_entry_points"]

#: Entry-point group of installed plugin models (see :mod:`btfbench.models.plugins`).
ENTRY_POINT_GROUP = "btfbench.models"

_loaded_entry_points = False

#: id -> model class (the classes loaded so far; ``btfbench.models.MODELS`` loads every built-in first).
MODELS: dict[str, type] = {}

#: id -> spec of every known model (built-ins, registered plugins).
SPECS: dict[str, ModelSpec] = {}


def register_spec(spec: ModelSpec) -> ModelSpec:
    """Add ``spec`` to :data:`SPECS`; raises on a second, different spec of one id."""
    if not isinstance(spec, ModelSpec):
        raise TypeError(f"{spec!r} is not a btfbench.models.spec.ModelSpec")
    known = SPECS.get(spec.id)
    if known is not None and known is not spec and known.class_path != spec.class_path:
        raise ValueError(f"model id {spec.id!r} registered twice ({known.class_path}, {spec.class_path})")
    SPECS.setdefault(spec.id, spec)
    return SPECS[spec.id]


for _spec in builtin_specs().values():
    register_spec(_spec)


def register(cls: type) -> type:
    """Add a model class to :data:`MODELS` under ``cls.id`` (and its spec, ``cls.spec`` or one read from the
    class, to :data:`SPECS`); raises on a duplicate id."""
    model_id = getattr(cls, "id", None)
    if not model_id:
        raise TypeError(f"{cls.__name__} has no id")
    if model_id in MODELS and MODELS[model_id] is not cls:
        raise ValueError(f"model id {model_id!r} registered twice ({MODELS[model_id].__name__}, {cls.__name__})")
    own = getattr(cls, "spec", None)
    spec = own if isinstance(own, ModelSpec) and own.id == model_id else None
    if model_id not in SPECS:
        register_spec(spec or spec_from_class(cls))
    elif spec is not None and SPECS[model_id] is not spec:
        register_spec(spec)
    MODELS[model_id] = cls
    return cls


def spec_of(model_id: str) -> ModelSpec:
    """The spec of ``model_id``; an id not known yet is looked up among the installed plugins
    (:func:`load_entry_points`) before it is called unknown (``ValueError``).  Imports no model."""
    if model_id not in SPECS and not _loaded_entry_points:
        load_entry_points()
    try:
        return SPECS[model_id]
    except KeyError:
        raise ValueError(f"unknown model {model_id!r}; known: {', '.join(sorted(SPECS))}") from None


def all_specs() -> dict[str, ModelSpec]:
    """Every model's spec (the installed plugins' included), by id."""
    if not _loaded_entry_points:
        load_entry_points()
    return dict(sorted(SPECS.items()))


def check_options(model_id: str, options: dict) -> dict:
    """``options`` checked against the spec of ``model_id`` (:meth:`ModelSpec.check`), before any work."""
    return spec_of(model_id).check(dict(options))


def model_class(model_id: str) -> type:
    """The class of ``model_id``, imported from its spec's class path the first time (:func:`spec_of`)."""
    cls = MODELS.get(model_id)
    if cls is None:
        cls = spec_of(model_id).load()
        if MODELS.get(model_id) is not cls:
            register(cls)
    return cls


def load_builtins() -> dict[str, type]:
    """Import every built-in model class; returns :data:`MODELS`."""
    for model_id in BUILTIN:
        model_class(model_id)
    return MODELS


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


def load_entry_points() -> list:
    """Load and register every installed ``btfbench.models`` entry point (once); returns what they name.

    An entry point names a :class:`ModelSpec` (registered without importing the model) or a model class.  A
    broken plugin raises one ``ValueError`` naming its distribution and entry point.
    """
    global _loaded_entry_points
    loaded = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep.dist, "name", "?") if getattr(ep, "dist", None) else "?"
        where = f"plugin entry point {ep.name!r} = {ep.value!r} of {dist}"
        try:
            target = ep.load()
        except Exception as exc:  # a third-party import can fail in any way; report it as one error
            raise ValueError(f"{where}: {type(exc).__name__}: {exc}") from None
        if isinstance(target, ModelSpec):
            if target.id != ep.name:
                raise ValueError(f"{where}: spec id {target.id!r} differs from the entry point's name")
            register_spec(target)
        elif isinstance(target, type) and issubclass(target, Model):
            if getattr(target, "id", None) != ep.name:
                raise ValueError(f"{where}: class id {getattr(target, 'id', None)!r} differs from the entry "
                                 f"point's name")
            if MODELS.get(target.id) is not target:
                register(target)
        else:
            raise ValueError(f"{where}: not a btfbench.models.spec.ModelSpec or a Model subclass")
        loaded.append(target)
    _loaded_entry_points = True
    return loaded
