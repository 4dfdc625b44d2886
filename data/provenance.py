"""Provenance: which code produced a result (package version, git describe, a hash of the library sources)."""

from __future__ import annotations

import functools
import hashlib
import subprocess
import tomllib
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

__all__ = ["code_version", "source_hash"]

#: The btfbench package folder (the repository root in a checkout, site-packages/btfbench when installed).
PACKAGE_ROOT = Path(__file__).resolve().parents[1]

_SOURCE_DIRS = ("data", "models", "fitting", "gpu")


def source_hash() -> str:
    """SHA-256 of the library sources (``.py`` and ``.glsl`` under data/, models/, fitting/, gpu/).

    Identifies the code that produced a fit even outside a git checkout; the experiment cache keys on it.
    """
    root = PACKAGE_ROOT
    h = hashlib.sha256()
    for d in _SOURCE_DIRS:
        for f in sorted((root / d).rglob("*")):
            if f.suffix in (".py", ".glsl") and "__pycache__" not in f.parts:
                h.update(f.relative_to(root).as_posix().encode())
                h.update(f.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """``{"package": version, "git": describe, "source": source_hash()}`` (git only inside a git checkout)."""
    try:
        try:
            pkg = version("btfbench")
        except PackageNotFoundError:
            pkg = None
    except ImportError:  # pragma: no cover
        pkg = None
    if pkg is None:
        pyproject = PACKAGE_ROOT / "pyproject.toml"
        try:
            pkg = tomllib.loads(pyproject.read_text())["project"]["version"]
        except (OSError, KeyError, ValueError):
            pkg = "unknown"
    git = None
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], capture_output=True,
                             text=True, timeout=5, cwd=PACKAGE_ROOT)
        if out.returncode == 0:
            git = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {"package": pkg, "git": git, "source": source_hash()}
