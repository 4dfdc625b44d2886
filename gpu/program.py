"""GLSL source loader with ``#include "file.glsl"`` and build-time ``#define`` s, and the program builder.

Shaders live as ``.glsl`` files under ``gpu/shaders/``.  ``#include "name.glsl"`` is resolved relative to the
including file first, then to the shader root, and replaced by the file's (recursively included) text; a file
that includes itself, directly or through others, raises :class:`ShaderIncludeError` naming the chain (the
moderngl-window loader pattern).  A file already included once is not included again (include-once), so a
shared helper may be included by several hooks.  ``defines`` are inserted right after the ``#version`` line,
which GLSL requires to come first.  An include name may contain ``{NAME}``, replaced by the value of define
``NAME``: this is how the shared program selects a model's hook, ``#include "models/{MODEL}.glsl"``
(:data:`HOOK_INCLUDE`).  ``includes`` maps an (expanded) include name to the source to use instead of a file
under the root: the renderer maps the hook include to the model's ``glsl_hook`` (:func:`model_hook`), so a
plugin model's hook ships with the plugin while built-in hooks stay in ``gpu/shaders/models/``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["SHADER_DIR", "HOOK_INCLUDE", "ShaderIncludeError", "load_source", "build_program", "model_hook"]

SHADER_DIR = Path(__file__).resolve().parent / "shaders"
#: The include of ``btf.frag.glsl`` that is the model's evaluation hook (``MODEL`` = the model id).
HOOK_INCLUDE = "models/{MODEL}.glsl"


def model_hook(model):
    """Where ``model``'s GLSL hook source is: its ``glsl_hook`` (a path or an ``importlib.resources``
    Traversable), or for ``None`` the built-in ``gpu/shaders/models/<id>.glsl``."""
    hook = getattr(model, "glsl_hook", None)
    if hook is None:
        return SHADER_DIR / HOOK_INCLUDE.format(MODEL=model.id)
    if isinstance(hook, (str, os.PathLike)):
        return Path(hook)
    if not (hasattr(hook, "read_text") and hasattr(hook, "name")):
        raise TypeError(f"model {model.id!r}: glsl_hook must be a path or a Traversable, got {type(hook).__name__}")
    return hook

_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"([^"]+)"[ \t]*$', re.MULTILINE)
_VERSION = re.compile(r"^[ \t]*#version[^\n]*\n", re.MULTILINE)


class ShaderIncludeError(RuntimeError):
    """An ``#include`` that cannot be resolved, or an include cycle."""


def _resolve(name: str, including, root: Path, includes: dict):
    if name in includes:
        source = includes[name]
        if isinstance(source, (str, os.PathLike)):
            source = Path(source)
        if not source.is_file():
            raise ShaderIncludeError(f"shader file {name!r} -> {source} not found")
        return source.resolve() if isinstance(source, Path) else source
    parent = including.parent if isinstance(including, Path) else None   # a Traversable: root only
    candidates = ([parent / name] if parent is not None else []) + [root / name]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    where = f" (included from {including})" if including is not None else ""
    raise ShaderIncludeError(f"shader file {name!r} not found under {root}{where}")


def _expand(path, root: Path, stack: tuple, done: set, defines: dict, includes: dict) -> str:
    if path in stack:
        chain = " -> ".join(p.name for p in stack + (path,))
        raise ShaderIncludeError(f"#include cycle: {chain}")
    done.add(path)
    text = path.read_text()

    def repl(match: re.Match) -> str:
        try:
            name = match.group(1).format(**defines)
        except KeyError as exc:
            raise ShaderIncludeError(f"{path.name}: #include {match.group(1)!r} needs define {exc}") from None
        target = _resolve(name, path, root, includes)
        if target in stack + (path,):
            chain = " -> ".join(p.name for p in stack + (path, target))
            raise ShaderIncludeError(f"#include cycle: {chain}")
        if target in done:
            return f"// (already included: {name})"
        return f"// begin {name}\n{_expand(target, root, stack + (path,), done, defines, includes)}\n// end {name}"

    return _INCLUDE.sub(repl, text)


def load_source(name: str, defines: dict | None = None, root: Path | str = SHADER_DIR,
                includes: dict | None = None) -> str:
    """GLSL source of shader file ``name`` (relative to ``root``) with includes expanded and ``defines`` added.

    ``defines``: macro name -> value (``True`` gives a bare ``#define NAME``; ``None``/``False`` are skipped).
    ``includes``: include name (after ``{NAME}`` expansion) -> the file to use for it (a path or an
    ``importlib.resources`` Traversable; its own relative includes resolve next to it when it is a path,
    then under ``root``).
    """
    root = Path(root).resolve()
    includes = dict(includes or {})
    text = _expand(_resolve(name, None, root, includes), root, (), set(), dict(defines or {}), includes)
    lines = []
    for key, value in (defines or {}).items():
        if value is None or value is False:
            continue
        lines.append(f"#define {key}" if value is True else f"#define {key} {value}")
    block = "\n".join(lines) + "\n" if lines else ""
    m = _VERSION.search(text)
    if m is None:
        return "#version 450 core\n" + block + text
    return text[:m.end()] + block + text[m.end():]


def build_program(ctx, vertex: str, fragment: str, defines: dict | None = None, root: Path | str = SHADER_DIR,
                  includes: dict | None = None):
    """A ``moderngl.Program`` from the shader files ``vertex`` and ``fragment`` with the given ``defines`` (and
    ``includes`` overrides, see :func:`load_source`)."""
    return ctx.program(vertex_shader=load_source(vertex, defines, root, includes),
                       fragment_shader=load_source(fragment, defines, root, includes))
