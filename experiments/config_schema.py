"""The schema of an experiment config (:mod:`btfbench.experiments.config`): every section, key, type and range.

:func:`check_config` runs on the raw TOML table before anything is generated or fitted; the first problem
raises :class:`BTFFormatError` naming the config file, the section and the key, e.g.
``quick.toml: [fit] max_iter: expected an integer, got 'fifty'``.  Unknown keys are errors in every section
except ``[paper]`` (free-form notes the report does not read).  No schema library: the sections are flat
tables of a few scalar kinds, and a checker of ~100 lines gives messages in the config's own terms.

A key's kind is one of: ``int``, ``float`` (an int is accepted), ``bool``, ``str``, ``direction`` (``[THETA,
PHI]`` degrees, theta in [0, 90)), ``light`` (the same, theta in [0, 90]), ``directions`` (a list of
``direction``), ``floats``, ``strs`` (lists), ``models`` (a list of ``{id = ..., option = ...}`` tables),
optionally with a range ``(lo, hi)`` (inclusive, None for open) or a set of choices; ``measured`` (a
material's measured-like capture: true/false or a table checked against
:data:`btfbench.data.synthetic.measured.MEASURED_KEYS`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from btfbench.data.errors import BTFFormatError
from btfbench.models.spec import PRECISIONS

# btfbench.data.synthetic (scipy) is imported inside the functions that need it: checking a config stays light.

__all__ = ["SECTIONS", "MATERIAL_KEYS", "check_config", "check_value"]

_SCENES = ("plane", "sphere", "torus")
_SIZE = (1, 8192)

#: section -> key -> (kind, range or choices or None).  ``[materials.*]`` and ``[[models]]`` are checked apart.
SECTIONS: dict[str, dict[str, tuple[str, Any]] | None] = {
    "fit": {"solver": ("str", ("auto", "jaxopt", "optimistix", "batched")),
            "jacobian": ("str", ("analytic", "forward")),
            "linear_solver": ("str", ("cholesky", "lu", "qr", "cg")),
            "max_iter": ("int", (1, None)), "tol": ("float", (0.0, None)), "damping": ("float", (0.0, None)),
            "compact_every": ("int", (1, None)), "lanes": ("int", (1, None)),
            "refill": ("str", ("auto", "host", "device")), "chunk_texels": ("int", (1, None)),
            "seed": ("int", None), "threads": ("int", (0, None))},
    "renders": {"scenes": ("strs", _SCENES), "size": ("int", _SIZE), "view": ("direction", None),
                "light": ("light", None), "frames": ("int", (1, 10000)), "choice_scene": ("str", _SCENES),
                "choice_size": ("int", _SIZE), "filter": ("str", ("bilinear", "nearest")),
                "texel_density": ("float", (0.0, None))},
    "figures": {"figure4_views": ("directions", None), "figure4_light": ("light", None),
                "figure4_models": ("strs", None), "figure5_view": ("direction", None),
                "figure5_models": ("strs", None)},
    "stability": {"texels": ("int", (1, 256)), "noise": ("floats", (0.0, None)), "sparse_lights": ("int", (1, None)),
                  "models": ("strs", None)},
    "budget": {"mean_abs_luminance_error": ("float", (0.0, None)), "delta_e2000": ("float", (0.0, None)),
               "flip": ("float", (0.0, None)), "psnr_db": ("float", (None, None))},
    "real_data": {"enabled": ("bool", None), "root": ("str", None), "holdout": ("float", (0.0, 0.99)),
                  "max_size": ("int", (1, None)), "models": ("models", None),
                  "reject_outliers": ("bool", None)},
    "synthesis": {"sample": ("int", (1, None)), "size": ("int", _SIZE), "seed": ("int", None),
                  "textons": ("int", (1, None))},
    "image_eval": {"enabled": ("bool", None), "frames": ("int", (1, 1000)), "size": ("int", (8, 4096)),
                   "models": ("strs", None), "materials": ("strs", None), "device": ("str", ("auto", "gl", "cpu"))},
    "rate_distortion": {"enabled": ("bool", None), "families": ("strs", None), "knobs": ("table", None),
                        "centre": ("table", None),
                        "combine": ("str", ("axes", "grid")), "precisions": ("strs", PRECISIONS),
                        "frames": ("int", (1, 1000)), "size": ("int", (8, 4096)), "holdout": ("float", (0.01, 0.9)),
                        "materials": ("strs", None), "texels": ("int", (4, 4096)),
                        "device": ("str", ("auto", "gl", "cpu"))},
    "paper": None,  # free-form
}

_TOP_SCALARS = {"name": ("str", None), "description": ("str", None), "table1_models": ("strs", None),
                "plugins": ("strs", None)}

MATERIAL_KEYS = {"synthetic": ("str", None), "path": ("str", None), "texels": ("int", (4, 4096)),
                 "seed": ("int", None), "sampling": ("str", ("ubo2003", "ubo2014")), "measured": ("measured", None)}

_KIND_TEXT = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
              "direction": "[THETA, PHI] in degrees", "light": "[THETA, PHI] in degrees",
              "directions": "a list of [THETA, PHI]", "floats": "a list of numbers", "strs": "a list of strings",
              "models": "a list of {id = ...} tables", "table": "a table",
              "measured": "true, false or a table of capture settings"}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


def _direction(v, closed: bool) -> str | None:
    if not (isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)):
        return "expected [THETA, PHI] in degrees (two finite numbers)"
    hi_ok = v[0] <= 90 if closed else v[0] < 90
    if not (v[0] >= 0 and hi_ok):
        return f"theta {v[0]} lies outside [0, 90{']' if closed else ')'} degrees (the upper hemisphere)"
    return None


def _in_range(v, rng) -> str | None:
    lo, hi = rng
    if lo is not None and v < lo or hi is not None and v > hi:
        return f"{v!r} lies outside [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
    return None


def check_value(kind: str, spec, value) -> str | None:
    """None when ``value`` fits ``(kind, spec)``, else the problem in words."""
    want = f"expected {_KIND_TEXT[kind]}, got {value!r}"
    if kind == "int":
        if not _is_int(value):
            return want
        return _in_range(value, spec) if spec else None
    if kind == "float":
        if not _is_num(value):
            return want
        if spec and spec[0] == 0.0 and spec[1] is None:
            return None if value > 0 else f"must be > 0, got {value!r}"
        return _in_range(value, spec) if spec else None
    if kind == "bool":
        return None if isinstance(value, bool) else want
    if kind == "str":
        if not isinstance(value, str):
            return want
        if spec and value not in spec:
            return f"{value!r} is not one of {list(spec)}"
        return None
    if kind in ("direction", "light"):
        return _direction(value, closed=kind == "light")
    if kind == "directions":
        if not isinstance(value, list):
            return want
        return next((p for p in (_direction(v, False) for v in value) if p), None)
    if kind == "floats":
        if not (isinstance(value, list) and all(_is_num(v) for v in value)):
            return want
        return next((p for p in (_in_range(v, spec) for v in value) if p), None) if spec else None
    if kind == "strs":
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            return want
        bad = [v for v in value if spec and v not in spec]
        return f"{bad} not among {list(spec)}" if bad else None
    if kind == "models":
        if not (isinstance(value, list) and all(isinstance(v, dict) and isinstance(v.get("id"), str)
                                                for v in value)):
            return want
        return None
    if kind == "table":
        return None if isinstance(value, dict) else want
    if kind == "measured":
        if not isinstance(value, (bool, dict)):
            return want
        from btfbench.data.synthetic.measured import measured_settings

        try:
            measured_settings(value)
        except ValueError as exc:  # "measured jpeg_quality: 101 lies outside [0, 100]" -> after the key name
            return str(exc).removeprefix("measured").lstrip(": ")
        return None
    raise AssertionError(kind)


def _check_table(path, where: str, table, schema) -> None:
    if not isinstance(table, dict):
        raise BTFFormatError(path, f"{where}: expected a table, got {table!r}")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise BTFFormatError(path, f"{where}: unknown keys {unknown} (known: {sorted(schema)})")
    for key, value in table.items():
        kind, spec = schema[key]
        problem = check_value(kind, spec, value)
        if problem:
            raise BTFFormatError(path, f"{where} {key}: {problem}")


def check_config(path, raw: dict) -> None:
    """Check every section, key, type and range of the raw config table ``raw`` read from ``path``, and that
    every material ``path`` exists (a relative path is taken from the working folder, as the runner opens it).
    Model ids and options are checked by :func:`btfbench.experiments.config.load_config` itself."""
    path = Path(path)
    _check_table(path, "top level", {k: v for k, v in raw.items() if k in _TOP_SCALARS}, _TOP_SCALARS)
    for section, schema in SECTIONS.items():
        if section in raw:
            if schema is None:
                if not isinstance(raw[section], dict):
                    raise BTFFormatError(path, f"[{section}]: expected a table")
                continue
            _check_table(path, f"[{section}]", raw[section], schema)
    materials = raw.get("materials", {})
    if not isinstance(materials, dict):
        raise BTFFormatError(path, "[materials]: expected tables [materials.NAME]")
    for name, m in materials.items():
        _check_table(path, f"[materials.{name}]", m, MATERIAL_KEYS)
        if ("synthetic" in m) == ("path" in m):
            raise BTFFormatError(path, f"material {name!r}: give exactly one of 'synthetic' or 'path'")
        if "synthetic" in m:
            from btfbench.data.synthetic import MATERIALS

            if m["synthetic"] not in MATERIALS:
                raise BTFFormatError(path, f"[materials.{name}] synthetic: unknown material {m['synthetic']!r} "
                                           f"(known: {list(MATERIALS)})")
        if m.get("measured") and "synthetic" not in m:
            raise BTFFormatError(path, f"[materials.{name}] measured: a measured-like capture is made from a "
                                       f"synthetic material (give 'synthetic', not 'path')")
        if "path" in m:  # read as the runner reads it: relative to the working folder
            if not Path(m["path"]).expanduser().exists():
                raise BTFFormatError(path, f"[materials.{name}] path: {m['path']} does not exist")
    models = raw.get("models", [])
    if not isinstance(models, list) or not all(isinstance(m, dict) for m in models):
        raise BTFFormatError(path, "[[models]]: expected an array of tables")
