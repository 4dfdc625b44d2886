"""Seconds jax spends compiling while a block of code runs, from ``jax.monitoring`` duration events.

Fit times in the records and tables exclude compilation: the first fit of a shape in a process pays for tracing,
lowering and XLA's compile (seconds on CPU), every later fit of that shape does not, so a wall time with the
compile inside compares a material fitted first with one fitted second (a klobe fit of the first material of a
run would look several times slower than the same fit of the second).  Counted events:
:data:`COMPILE_EVENTS`; a compile served by the persistent compilation cache counts its (short) load only.
Clocks are per thread and nest (each open clock on the thread counts the event); a worker thread counts into
the clocks open on the thread that started it through :func:`counting_into` (the driver's fit threads).  With
several threads compiling at once, ``seconds`` is wall time: the length of the union of the compile intervals,
not their sum (nor does a trace nested in another trace count twice).
"""

from __future__ import annotations

import contextlib
import threading
import time

# jax.monitoring is imported inside the function that registers the listener: importing the clock loads no jax.

__all__ = ["CompileClock", "compile_clock", "counting_into", "open_clocks", "COMPILE_EVENTS", "BACKEND_COMPILE_EVENT"]

#: The ``jax.monitoring`` duration events that make up a compilation (jax 0.4.30 - 0.10).
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")

_local = threading.local()
_install_lock = threading.Lock()
_installed = False


#: The event of one XLA backend compilation, or its load from the persistent cache (counted in
#: :attr:`CompileClock.compiles`).
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileClock:
    """Compile seconds (``seconds``: the wall time covered by compile events, overlapping ones counted once) and
    the number of XLA backend compilations (``compiles``; one served by the persistent cache counts too) of one
    :func:`compile_clock` block, from every thread counting into it."""

    def __init__(self):
        self.compiles = 0
        self._intervals: list[tuple[float, float]] = []
        self._lock = threading.Lock()

    def _add(self, event: str, duration: float) -> None:
        end = time.perf_counter()
        with self._lock:
            self._intervals.append((end - float(duration), end))
            if event == BACKEND_COMPILE_EVENT:
                self.compiles += 1

    @property
    def seconds(self) -> float:
        with self._lock:
            spans = sorted(self._intervals)
        total, stop = 0.0, -float("inf")
        for a, b in spans:
            if b > stop:
                total += b - max(a, stop)
                stop = b
        return total


def _listener(event: str, duration: float, **_kwargs) -> None:
    if event in COMPILE_EVENTS:
        for clock in getattr(_local, "clocks", ()):
            clock._add(event, duration)


def _install() -> None:
    global _installed
    with _install_lock:
        if not _installed:
            import jax.monitoring

            jax.monitoring.register_event_duration_secs_listener(_listener)
            _installed = True


@contextlib.contextmanager
def compile_clock():
    """``with compile_clock() as clock: ...``; afterwards ``clock.seconds`` is the compile time inside and
    ``clock.compiles`` the number of backend compilations."""
    _install()
    clock = CompileClock()
    stack = getattr(_local, "clocks", None)
    if stack is None:
        stack = _local.clocks = []
    stack.append(clock)
    try:
        yield clock
    finally:
        stack.remove(clock)


def open_clocks() -> tuple[CompileClock, ...]:
    """The clocks open on this thread (hand them to :func:`counting_into` in a worker thread)."""
    return tuple(getattr(_local, "clocks", ()))


@contextlib.contextmanager
def counting_into(clocks):
    """In a worker thread: count this thread's compile events into ``clocks`` (from :func:`open_clocks` on the
    thread that started the worker) as long as the block runs."""
    _install()
    stack = getattr(_local, "clocks", None)
    if stack is None:
        stack = _local.clocks = []
    added = [c for c in clocks if c not in stack]
    stack.extend(added)
    try:
        yield
    finally:
        for c in added:
            stack.remove(c)
