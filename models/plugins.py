"""Models from other packages: entry points and ``module:Class`` specs.

A researcher benchmarks their own model without editing btfbench:

* **Installed plugin** -- declare the class in the ``btfbench.models`` entry-point group of the package's
  ``pyproject.toml``::

      [project.entry-points."btfbench.models"]
      hsh = "btfbench_hsh:HSH"

  The entry point's name must equal the class's ``id``.  Installed plugins are found on demand: the first time
  :func:`btfbench.models.get_model` meets an unknown id, or when :func:`load_entry_points` is called
  (``btfbench models`` lists them).
* **Explicit spec** -- ``btfbench fit ... --plugin my_pkg.my_module:MyModel`` (also ``score``, ``render``, ``run``)
  or ``plugins = ["my_pkg.my_module:MyModel"]`` in an experiment config; :func:`load_plugin` imports the module
  and registers the class.

A plugin class is a :class:`btfbench.models.base.Model` subclass like the built-ins (frozen dataclass, ``id``,
``per_view``, ``param_shapes``, ``evaluate``, ``fit_chunk`` or ``fit_stream``); its GLSL hook ships with it
(``glsl_hook``).  ``examples/hsh-plugin`` is a complete one, installed and tested by the test suite.
"""

from __future__ import annotations

import importlib

from btfbench.models.base import Model
from btfbench.models.registry import (ENTRY_POINT_GROUP, MODELS, entry_point_names, load_entry_points,
                                       register)

__all__ = ["ENTRY_POINT_GROUP", "load_plugin", "load_plugins", "load_entry_points", "entry_point_names"]


def load_plugin(spec: str) -> type:
    """Import ``module:Class`` (or a module whose import registers models, ``module``), register the class;
    returns it.  Errors (missing module, attribute, not a Model; a module that raises, has a syntax error or calls
    ``sys.exit`` while imported) are one ``ValueError`` naming ``spec``."""
    module_name, _, attr = spec.partition(":")
    if not module_name:
        raise ValueError(f"plugin {spec!r}: expected 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"plugin {spec!r}: cannot import {module_name!r} ({exc})") from None
    except SyntaxError as exc:
        raise ValueError(f"plugin {spec!r}: syntax error in {exc.filename}, line {exc.lineno}: {exc.msg}") from None
    except SystemExit as exc:  # sys.exit() in a plugin's import would end btfbench silently with its code
        raise ValueError(f"plugin {spec!r}: importing {module_name!r} called sys.exit({exc.code!r})") from None
    except Exception as exc:  # a third-party import can fail in any way: one plugin error naming it
        raise ValueError(f"plugin {spec!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}") from None
    if not attr:
        return None
    try:
        cls = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"plugin {spec!r}: module {module_name!r} has no {attr!r}") from None
    if not (isinstance(cls, type) and issubclass(cls, Model)):
        raise ValueError(f"plugin {spec!r}: {attr} is not a btfbench.models.base.Model subclass")
    if MODELS.get(getattr(cls, "id", None)) is not cls:
        register(cls)
    return cls


def load_plugins(specs) -> list:
    """:func:`load_plugin` for each spec of ``specs`` (a list or a comma-separated string)."""
    if isinstance(specs, str):
        specs = [s for s in specs.split(",") if s.strip()]
    return [load_plugin(s.strip()) for s in specs or ()]


