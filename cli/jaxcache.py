"""Persistent jax compilation cache, so repeated runs and CLI calls do not recompile the LM solvers.

Compiling a batched Levenberg-Marquardt solve costs seconds on a 2-core CPU, often more than the fit of a
small BTF itself; jax can keep compiled executables on disk.  Location: ``$BTFBENCH_JAX_CACHE`` or
``~/.cache/btfbench/jax``; set ``BTFBENCH_JAX_CACHE=off`` to disable.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["enable_compilation_cache"]

_enabled: str | None = None


def enable_compilation_cache(path=None) -> str | None:
    """Turn the cache on (idempotent); returns its folder, or None when disabled."""
    global _enabled
    setting = path or os.environ.get("BTFBENCH_JAX_CACHE") or str(Path.home() / ".cache" / "btfbench" / "jax")
    if str(setting).lower() == "off":
        return None
    if _enabled == setting:
        return _enabled
    import jax

    Path(setting).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(setting))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _enabled = str(setting)
    return _enabled
