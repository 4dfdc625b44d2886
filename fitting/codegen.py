"""XLA compile options of the programs that are compiled often and run at the same speed either way.

On XLA CPU (jaxlib 0.10, 2-core CPU), ``xla_cpu_use_fusion_emitters=False`` (XLA's loop emitter instead of its
newer fusion emitters) compiled the batched LM's lane rounds 2.0-2.3x faster: klobe k = 1 / 2 / 4 (P = 4 / 8 /
16 parameters, 1024 lanes, 81 lights) in 0.65 / 1.15 / 2.83 s instead of 1.52 / 2.58 / 5.78 s, while the two
compiled programs, called alternately 40 times each in one process, ran a round in the same time (minimum
3.58 / 9.42 / 20.82 ms against 3.58 / 9.56 / 20.26 ms; scratch measurements).  Warm Lafortune and klobe fits whose
rounds were compiled either way, alternated three times in one process, took the same time within the
machine's noise (Lafortune k = 2 at 32^2: 4.2-5.0 s against 3.3-4.9 s; klobe k = 2 at 48^2: 6.2-6.6 s against
6.0-7.7 s) and gave the same Lafortune fit bit for bit and klobe mean losses within 2e-6 relative (the two
emitters round some operations differently).  The lanes' gathers and scatters, alternated the same way, too
(klobe 5.9-7.4 s against 6.1-7.5 s, Lafortune 3.8 s against 3.7-4.1 s, the same fits bit for bit: they copy).
With the option on *every* program (``XLA_FLAGS``), warm Lafortune fits ran up to 1.3x slower, so only the
programs named here use it: the lane rounds and their gathers and scatters
(:mod:`btfbench.fitting.solvers.lanes`), the batched backend's single while loop (so that it and the lanes give
the same fits up to their schedules, as before) and klobe's steps between its solves (:mod:`btfbench.models.klobe`),
i.e. what a cold ``btfbench run quick`` compiles most: there (scratch, cold, no real data) the compile time
fell from 26.0 s to 18.0 s and the run from 93.5 s to 90.2 s, before the gathers and scatters were added.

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
