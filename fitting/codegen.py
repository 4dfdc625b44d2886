"""XLA compile options of the programs that are compiled often and run at the same speed either way.

On XLA CPU, ``xla_cpu_use_fusion_emitters=False`` (XLA's loop emitter instead of its newer fusion emitters)
compiles the batched LM's lane rounds about twice as fast, while the compiled rounds run in the same time and
give the same fits (Lafortune bit for bit; klobe to round-off, the two emitters round some operations
differently).  Set on *every* program (``XLA_FLAGS``) it makes some warm fits slower, so only the programs named
here use it: the lane rounds and their gathers and scatters (:mod:`btfbench.fitting.solvers.lanes`), the batched
backend's single while loop (so that it and the lanes give the same fits up to their schedules) and klobe's
steps between its solves (:mod:`btfbench.models.klobe`), i.e. what a cold ``btfbench run quick`` compiles most.

``BTFBENCH_FAST_COMPILE=0`` in the environment (read at import) compiles them with XLA's defaults, for
comparisons.  A jax without ``jax.jit(compiler_options=...)`` (before 0.6) compiles them with its defaults too.
"""

from __future__ import annotations

import functools
import inspect
import os

import jax

__all__ = ["FAST_COMPILE", "fast_compile_options", "fast_compile_jit"]

#: The compile options of :func:`fast_compile_jit` (module docstring).
FAST_COMPILE = {"xla_cpu_use_fusion_emitters": False}


def fast_compile_options() -> dict:
    """:data:`FAST_COMPILE`, or ``{}`` where it does not apply (``BTFBENCH_FAST_COMPILE=0``, an older jax)."""
    if os.environ.get("BTFBENCH_FAST_COMPILE", "1").strip() in ("0", "false", "no", "off"):
        return {}
    if "compiler_options" not in inspect.signature(jax.jit).parameters or jax.__version_info__ < (0, 6, 0):
        return {}
    return dict(FAST_COMPILE)


def fast_compile_jit(fun=None, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled with :func:`fast_compile_options`; also a decorator, with or
    without keyword arguments (``@fast_compile_jit`` or ``@fast_compile_jit(static_argnames=...)``)."""
    if fun is None:
        return functools.partial(fast_compile_jit, **jit_kwargs)
    options = fast_compile_options()
    if options:
        jit_kwargs = dict(jit_kwargs, compiler_options=options)
    return jax.jit(fun, **jit_kwargs)
