"""GLSL source loader with ``#include "file.glsl"`` and build-time ``#define`` s, and the program builder.

Shaders live as ``.glsl`` files under ``gpu/shaders/``.  ``#include "name.glsl"`` is resolved relative to the
including file first, then to the shader root, and replaced by the file's (recursively included) text; a file
that includes itself, directly or through others, raises :class:`ShaderIncludeError` naming the chain (the
moderngl-window loader pattern).  A file already included once is not included again (include-once), so a
shared helper may be included by several hooks.  ``defines`` are inserted right after the ``#version`` line,
which GLSL requires to come first.  An include name may contain ``{NAME}``, replaced by the value of define
``NAME``: this is how the shared program selects a model's hook, ``#include "models/{MODEL}.glsl"``.
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["SHADER_DIR", "ShaderIncludeError", "load_source", "build_program"]

SHADER_DIR = Path(__file__).resolve().parent / "shaders"

_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"([^"]+)"[ \t]*$', re.MULTILINE)
_VERSION = re.compile(r"^[ \t]*#version[^\n]*\n", re.MULTILINE)


class ShaderIncludeError(RuntimeError):
    """An ``#include`` that cannot be resolved, or an include cycle."""


def _resolve(name: str, including: Path | None, root: Path) -> Path:
    candidates = ([including.parent / name] if including is not None else []) + [root / name]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    where = f" (included from {including})" if including is not None else ""
    raise ShaderIncludeError(f"shader file {name!r} not found under {root}{where}")


def _expand(path: Path, root: Path, stack: tuple[Path, ...], done: set[Path], defines: dict) -> str:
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
        target = _resolve(name, path, root)
        if target in stack + (path,):
            chain = " -> ".join(p.name for p in stack + (path, target))
            raise ShaderIncludeError(f"#include cycle: {chain}")
        if target in done:
            return f"// (already included: {name})"
        return f"// begin {name}\n{_expand(target, root, stack + (path,), done, defines)}\n// end {name}"

    return _INCLUDE.sub(repl, text)


def load_source(name: str, defines: dict | None = None, root: Path | str = SHADER_DIR) -> str:
    """GLSL source of shader file ``name`` (relative to ``root``) with includes expanded and ``defines`` added.

    ``defines``: macro name -> value (``True`` gives a bare ``#define NAME``; ``None``/``False`` are skipped).
    """
    root = Path(root).resolve()
    text = _expand(_resolve(name, None, root), root, (), set(), dict(defines or {}))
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


def build_program(ctx, vertex: str, fragment: str, defines: dict | None = None, root: Path | str = SHADER_DIR):
    """A ``moderngl.Program`` from the shader files ``vertex`` and ``fragment`` with the given ``defines``."""
    return ctx.program(vertex_shader=load_source(vertex, defines, root),
                       fragment_shader=load_source(fragment, defines, root))
