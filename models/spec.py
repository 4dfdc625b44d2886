"""Model specs: what a model is, in plain values, readable without importing the model (or jax).

A :class:`ModelSpec` holds a model's id, citation, parameter layout in words, its options (:class:`Option`:
type, default, allowed range or choices; the *size knobs* among them also carry the range a rate-distortion
study sweeps), the texture storage precisions its renders support, its GLSL hook file and the path of its class,
``"module:Class"``, imported only when the class is needed (:meth:`ModelSpec.load`).  The registry
(:mod:`btfbench.models.registry`), the command line (per-model flags, ``btfbench models``), the config checker
and the report read specs; the model class reads its facts (id, citation, per-view flag, LM preferences) from
its spec, so each is written once.

Each built-in model has one spec module, ``models/<id>_spec.py``, holding ``SPEC``; a plugin names its spec in
the ``btfbench.models`` entry-point group (:mod:`btfbench.models.plugins`).  :meth:`ModelSpec.check` validates
options before any work: one ``ValueError`` line naming the model, the option and what it allows, e.g.
``klobe lobes must be an integer in 1..4, got 2.5``.

This module imports nothing beyond the standard library.
"""

from __future__ import annotations

import dataclasses
import importlib
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["BUILTIN", "KINDS", "PRECISIONS", "FLOAT_PRECISIONS", "ModelSpec", "Option", "builtin_specs", "spec_from_class"]

#: The built-in models, in registration order: each has ``btfbench.models.<id>_spec.SPEC``.
BUILTIN = ("klobe", "lafortune", "neural", "pca", "ptm", "raw")

#: Option kinds and the Python values each accepts (``bool`` is no ``int`` here; ``any``: not checked).
KINDS = ("int", "float", "bool", "str", "any")
#: Texture storage precisions of the renderers (:mod:`btfbench.gpu.storage`): float32, float16 and 8-bit (a scale
#: and offset per parameter channel; a model's hook must read parameters through ``param_fetch``).
PRECISIONS = ("f32", "f16", "u8")
#: The precisions a spec supports unless it lists its own.
FLOAT_PRECISIONS = ("f32", "f16")


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _or_list(values) -> str:
    """``(2, 3)`` -> ``"2 or 3"``; ``("a", "b", "c")`` -> ``"a, b or c"``."""
    words = [str(v) for v in values]
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def _span(lo, hi) -> str:
    """An inclusive range in words: ``1..4``, ``>= 1``, ``<= 2``."""
    if lo is not None and hi is not None:
        return f"{lo:g}..{hi:g}" if isinstance(lo, float) or isinstance(hi, float) else f"{lo}..{hi}"
    if lo is not None:
        return f">= {lo}"
    return f"<= {hi}" if hi is not None else "any value"


@dataclass(frozen=True)
class Option:
    """One option of a model (a field of its class).

    ``kind``: one of :data:`KINDS` (a ``float`` option accepts an integer); ``default``: the class's default;
    ``range``: ``(lo, hi)`` inclusive bounds of a number (``None``: open), ``positive``: a number must be > 0;
    ``choices``: the allowed values; ``nullable``: ``None`` is allowed too.  ``knob``: a size knob (it sets how
    many floats a texel stores or how large the model is) and ``sweep``: the inclusive range a rate-distortion
    study sweeps it over (a number range) or the values it tries.  ``flag``: the command line's ``btfbench fit
    --<name>`` sets it.
    """

    name: str
    kind: str
    default: Any
    help: str = ""
    range: tuple | None = None
    positive: bool = False
    choices: tuple | None = None
    nullable: bool = False
    knob: bool = False
    sweep: tuple | None = None
    flag: bool = False
    #: Values a label leaves out (:meth:`ModelSpec.label_options`); ``None``: the default.  An option whose
    #: default changed keeps its old default here, so a label names the same model as before.
    label_omits: tuple | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"option {self.name}: kind {self.kind!r} is not one of {KINDS}")

    def allowed(self) -> str:
        """What the option allows, in words: ``an integer in 1..4``, ``fixed or cv``, ``a number > 0``."""
        if self.choices is not None:
            text = _or_list(self.choices)
        else:
            text = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
                    "any": "any value"}[self.kind]
            if self.positive:
                text += " > 0"
            elif self.range is not None:
                lo, hi = self.range
                text += f" in {_span(lo, hi)}" if lo is not None and hi is not None else f" {_span(lo, hi)}"
        return text + (" (or null)" if self.nullable else "")

    def problem(self, value) -> str | None:
        """None when ``value`` is allowed, else what the option allows (:meth:`allowed`)."""
        if value is None:
            return None if self.nullable else self.allowed()
        ok = {"int": _is_int, "float": _is_real, "bool": lambda v: isinstance(v, bool),
              "str": lambda v: isinstance(v, str), "any": lambda v: True}[self.kind](value)
        if ok and self.kind in ("int", "float"):
            ok = value == value and abs(value) != float("inf")
            if ok and self.positive:
                ok = value > 0
            if ok and self.range is not None:
                lo, hi = self.range
                ok = (lo is None or value >= lo) and (hi is None or value <= hi)
        if ok and self.choices is not None:
            ok = value in self.choices
        return None if ok else self.allowed()

    def describe(self) -> dict:
        """The option as JSON-able values (``btfbench models --json``)."""
        out = {"name": self.name, "kind": self.kind, "default": self.default, "allowed": self.allowed()}
        for key in ("range", "choices", "sweep"):
            value = getattr(self, key)
            if value is not None:
                out[key] = list(value)
        out.update(knob=self.knob, help=self.help)
        return out


@dataclass(frozen=True)
class ModelSpec:
    """A model described by plain values (module docstring).

    ``class_path``: ``"module:Class"`` of the model class; ``layout``: its stored parameters in words (names and
    trailing shapes per texel and field); ``shader``: its GLSL hook file, relative to the btfbench package for
    a built-in model (``gpu/shaders/models/<id>.glsl``) or as a path / ``importlib.resources`` Traversable for a
    plugin; ``lm_defaults``: its Levenberg-Marquardt preferences (:attr:`btfbench.models.base.Model.lm_defaults`).
    """

    id: str
    citation: str
    class_path: str
    per_view: bool
    layout: str
    options: tuple[Option, ...] = ()
    precisions: tuple[str, ...] = FLOAT_PRECISIONS
    shader: Any = None
    couples_texels: bool = False
    lm_defaults: dict = field(default_factory=dict)
    summary: str = ""
    #: ``u8`` storage: per-texel array -> indices along its last axis quantised as log2 (exponents spanning
    #: decades, :mod:`btfbench.gpu.storage`), e.g. ``{"lobes": (3,)}``.
    log_storage: dict = field(default_factory=dict)
    #: ``u8`` storage: per-texel array -> ``(peak, (axis indices), exponent)`` along its last axis of lobes
    #: ``peak * max(sum_i axis_i w_i, 0) ** exponent`` (one lobe per index of the second-last axis), stored
    #: rewritten with the largest ``|axis_i|`` 1 (:mod:`btfbench.gpu.storage`), e.g. ``{"lobes": (0, (1, 2, 3), 4)}``.
    unit_lobes: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.id:
            raise ValueError("a model spec needs an id")
        bad = [p for p in self.precisions if p not in PRECISIONS]
        if bad:
            raise ValueError(f"model spec {self.id}: precisions {bad} not among {PRECISIONS}")

    def option(self, name: str) -> Option | None:
        return next((o for o in self.options if o.name == name), None)

    @property
    def knobs(self) -> tuple[Option, ...]:
        """The size knobs (:attr:`Option.knob`)."""
        return tuple(o for o in self.options if o.knob)

    def defaults(self) -> dict:
        return {o.name: o.default for o in self.options}

    def label_options(self, options: dict) -> dict:
        """``options`` as a label shows them: for an option with :attr:`Option.label_omits`, its value (the
        default where it is not given) unless it is one of those, e.g. klobe's ``select`` shown when it is
        ``cv``, also by default, and left out when it is ``fixed``; every other option as given."""
        out = dict(options)
        for o in self.options:
            if o.label_omits is not None:
                value = out.pop(o.name, o.default)
                if value not in o.label_omits:
                    out[o.name] = value
        return out

    def check(self, options: dict) -> dict:
        """``options`` when every key is an option of this model and every value one it allows; else one
        ``ValueError`` naming the model, the option and what it allows."""
        names = [o.name for o in self.options]
        for key, value in options.items():
            opt = self.option(key)
            if opt is None:
                raise ValueError(f"{self.id} has no option {key!r} ({self.options_text()})")
            problem = opt.problem(value)
            if problem:
                raise ValueError(f"{self.id} {key} must be {problem}, got {value!r}")
        return options

    def options_text(self) -> str:
        """``its options: lobes (an integer in 1..4), ...`` or ``it has no options``."""
        if not self.options:
            return "it has no options"
        return "its options: " + ", ".join(f"{o.name} ({o.allowed()})" for o in self.options)

    def load(self) -> type:
        """The model class (its module imported now)."""
        module, _, attr = self.class_path.partition(":")
        cls = getattr(importlib.import_module(module), attr)
        if getattr(cls, "id", None) != self.id:
            raise ValueError(f"model spec {self.id}: {self.class_path} has id {getattr(cls, 'id', None)!r}")
        return cls

    def shader_file(self):
        """The GLSL hook as a path (or Traversable): a built-in's resolved inside the btfbench package."""
        if self.shader is None or isinstance(self.shader, str) and not self.shader.startswith("/"):
            return Path(__file__).resolve().parent.parent / (self.shader or f"gpu/shaders/models/{self.id}.glsl")
        return self.shader

    def describe(self) -> dict:
        """The spec as JSON-able values (``btfbench models --json``)."""
        return {"id": self.id, "summary": self.summary, "citation": self.citation, "class": self.class_path,
                "per_view": self.per_view, "couples_texels": self.couples_texels, "layout": self.layout,
                "knobs": [o.name for o in self.knobs], "options": [o.describe() for o in self.options],
                "precisions": list(self.precisions), "shader": str(self.shader_file()),
                "lm_defaults": dict(self.lm_defaults)}


_KIND_OF = {int: "int", float: "float", bool: "bool", str: "str", "int": "int", "float": "float", "bool": "bool",
            "str": "str"}


def spec_from_class(cls: type) -> ModelSpec:
    """A spec read from a model class that has none (a plugin class registered as ``module:Class``): its
    dataclass fields as options (kind from the annotation where it is a plain ``int`` / ``float`` / ``bool`` /
    ``str``, else from the default; no ranges: the class checks its own values)."""
    options = []
    for f in dataclasses.fields(cls) if dataclasses.is_dataclass(cls) else ():
        annotation = f.type if not isinstance(f.type, str) else f.type.split("|")[0].strip()
        kind = _KIND_OF.get(annotation) or _KIND_OF.get(type(f.default), "any")
        nullable = f.default is None or isinstance(f.type, str) and "None" in f.type
        options.append(Option(f.name, kind, f.default, nullable=nullable))
    hook = getattr(cls, "glsl_hook", None)
    return ModelSpec(id=cls.id, citation=getattr(cls, "citation", ""),
                     class_path=f"{cls.__module__}:{cls.__qualname__}", per_view=bool(cls.per_view), layout="",
                     options=tuple(options), shader=hook,
                     couples_texels=bool(getattr(cls, "couples_texels", False)),
                     lm_defaults=dict(getattr(cls, "lm_defaults", {})),
                     summary=(cls.__doc__ or "").strip().split("\n")[0])


def builtin_specs() -> dict[str, ModelSpec]:
    """The built-in models' specs by id (their spec modules imported, no model)."""
    return {model_id: importlib.import_module(f"btfbench.models.{model_id}_spec").SPEC for model_id in BUILTIN}
