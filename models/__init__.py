"""Reflectance models, one per file, each described by a spec (``<id>_spec.py``) and registered by id.

Importing this package imports nothing but the standard library: its names are loaded on first use (PEP 562),
the registry's specs (:data:`btfbench.models.registry.SPECS`) without any model, and a model's class the first
time it is needed (:func:`model_class`, :func:`get_model`).  :data:`MODELS` (id -> class) imports every built-in
model first.
"""

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")

import importlib

#: name -> the module of this package that defines it.
_NAMES = {"Model": "base", "StreamFit": "base", "ModelSpec": "spec", "Option": "spec",
          "SPECS": "registry", "all_specs": "registry", "check_fit": "registry", "check_options": "registry",
          "get_model": "registry", "load_builtins": "registry", "load_fit": "registry", "model_class": "registry",
          "model_of": "registry", "register": "registry", "spec_of": "registry",
          "load_plugin": "plugins", "load_plugins": "plugins"}

__all__ = ["MODELS", *sorted(_NAMES)]


def __getattr__(name):
    """A name of :data:`__all__`, its module imported now; ``MODELS`` with every built-in model imported."""
    if name == "MODELS":
        return importlib.import_module(f"{__name__}.registry").load_builtins()
    if name in _NAMES:
        return getattr(importlib.import_module(f"{__name__}.{_NAMES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
