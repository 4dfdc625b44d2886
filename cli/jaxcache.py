"""Persistent jax compilation cache, so repeated runs and CLI calls do not recompile the LM solvers.

Compiling a batched Levenberg-Marquardt solve costs seconds on a CPU, often more than the fit of a
small BTF itself; jax can keep compiled executables on disk.  Location: ``$BTFBENCH_JAX_CACHE`` or
``~/.cache/btfbench/jax``; set ``BTFBENCH_JAX_CACHE=off`` to disable.  A folder that cannot be created or
written (read-only HOME) disables the cache silently.

Every program is kept, however quick its compile: a klobe fit's gathers, scatters and jitted steps each compile
in 0.1-0.5 s, and with a floor (jax's default keeps only compiles over 1 s; 0.5 s here before) a warm
``btfbench fit`` of klobe k = 2 on 64^2 x 81 x 81 compiled them again in every process: 4.46 s of compile
against 2.21-2.65 s with every program kept (benchmarks/bench_cli_fit.py, two fit threads; the rest is tracing
and lowering, which jax repeats in each process to find the cache key).
"""

from __future__ import annotations

import os
from pathlib import Path

# jax is imported inside enable_compilation_cache(): `btfbench --help` imports no jax.

__all__ = ["enable_compilation_cache"]

_enabled: str | None = None


def enable_compilation_cache(path=None) -> str | None:
    """Turn the cache on (idempotent); returns its folder, or None when disabled."""
    global _enabled
    try:
        setting = path or os.environ.get("BTFBENCH_JAX_CACHE") or str(Path.home() / ".cache" / "btfbench" / "jax")
    except (RuntimeError, KeyError):  # no HOME and no passwd entry: run without a cache
        return None
    if str(setting).lower() == "off":
        return None
    if _enabled == setting:
        return _enabled
    # The cache is an optimisation: a folder that cannot be created or written (read-only or missing HOME,
    # a file in the way) means no cache, silently, never a failed command.
    try:
        Path(setting).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(setting, os.W_OK | os.X_OK):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(setting))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _enabled = str(setting)
    return _enabled
