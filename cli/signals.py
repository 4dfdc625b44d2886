"""SIGINT and SIGTERM stop every command within a few seconds, whatever it is doing.

Python runs a signal handler only between bytecodes of the main thread, so a main thread inside a long C call --
a jitted LM loop, an XLA compile, a join on fit threads that finish their tile first -- would not see Ctrl-C
until that call returns (seconds to minutes).  :func:`install` therefore also watches the signals from a daemon
thread: the C-level handler writes each signal's number to a pipe (``signal.set_wakeup_fd``) even while the main
thread is busy, and the watcher gives the main thread :data:`GRACE_S` seconds to unwind as usual (the atomic
writers remove their temporaries, the handler in :func:`btfbench.cli.main` prints the one line).  If the process
is still alive then -- or at once on a second signal -- the watcher prints that line itself (when not printed
yet), removes every temporary the atomic writers still hold (:func:`btfbench.data.files.remove_live_temporaries`;
finished files, finished tiles of a distributed fit and the run's step cache are kept for a resume) and ends the
process with ``os._exit(128 + signal)``: 130 for SIGINT, 143 for SIGTERM.  Dask worker processes started by
this process end with it (distributed's child processes exit when their parent's pipe closes).

A signal's exception raised where Python can only print it (``Exception ignored in`` a garbage-collector callback
of jax, a ``__del__``) is not printed: the signal is delivered to the main thread again instead.
"""

from __future__ import annotations

import _thread
import os
import select
import signal
import sys
import threading
import time

# btfbench.data.files (numpy) is imported inside _end(), which needs it: `btfbench --help` imports no numpy.

__all__ = ["GRACE_S", "Terminated", "install", "announce", "exit_now"]


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM, so that the atomic writers clean up as for Ctrl-C."""

#: Seconds the main thread has to unwind after SIGINT/SIGTERM before the process is ended from the watcher.
GRACE_S = 3.0

_WATCHED = (signal.SIGINT, signal.SIGTERM)
_announced = threading.Event()
_lock = threading.Lock()


def announce(command: str | None) -> None:
    """Print ``btfbench CMD: error: interrupted`` on stderr, once per process (the main thread's handler and the
    watcher may both get there)."""
    with _lock:
        if _announced.is_set():
            return
        _announced.set()
    try:
        print(f"btfbench{' ' + command if command else ''}: error: interrupted", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr closed: the exit code still tells
        pass


def exit_now(code: int) -> None:
    """Flush stdout and stderr (as far as they can be) and end the process with ``code`` at once, without the
    interpreter's shutdown."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    os._exit(code)


def _end(command: str | None, signum: int) -> None:
    from btfbench.data.files import remove_live_temporaries

    announce(command)
    remove_live_temporaries()
    exit_now(128 + signum)


def _watch(read_fd: int, command: str | None) -> None:
    try:
        _wait(read_fd, command)
    finally:
        os.close(read_fd)


def _wait(read_fd: int, command: str | None) -> None:
    first, deadline = None, None
    while True:
        timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            ready, _, _ = select.select([read_fd], [], [], timeout)
        except (OSError, ValueError):
            return
        if not ready:  # the grace period passed with the process still alive
            _end(command, first)
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:  # the pipe was closed: the command returned
            if first is not None:  # ... on the signal: the exit (joining threads still fitting) gets the grace left
                time.sleep(max(0.0, deadline - time.monotonic()))
                _end(command, first)
            return
        for signum in data:
            if signum not in _WATCHED:
                continue
            if first is not None:  # a second Ctrl-C: stop now
                _end(command, signum)
            first, deadline = signum, time.monotonic() + GRACE_S


def _unraisable(hook):
    """A ``sys.unraisablehook`` for a signal's exception raised where Python can only print it (a garbage-collector
    callback, a ``__del__``): silent, and the signal is delivered to the main thread again, to be raised where it
    can stop the command.  Anything else goes to ``hook``."""
    def on_unraisable(info):
        if isinstance(info.exc_value, (KeyboardInterrupt, Terminated)):
            # from another thread and a moment later: the main thread is out of this hook (and the callback)
            # when it runs the handler again
            signum = signal.SIGTERM if isinstance(info.exc_value, Terminated) else signal.SIGINT
            threading.Timer(0.02, _thread.interrupt_main, args=(signum,)).start()
            return
        hook(info)
    return on_unraisable


def install(command: str | None):
    """Watch SIGINT/SIGTERM for the command ``command`` (see the module docstring); returns a function that stops
    watching (call it when the command returns; after a signal the watcher still ends the process if it is alive
    when the grace period is over).  A no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    _announced.clear()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    try:
        previous = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    except (ValueError, OSError):
        os.close(read_fd)
        os.close(write_fd)
        return lambda: None
    threading.Thread(target=_watch, args=(read_fd, command), name="btfbench-signals", daemon=True).start()
    previous_hook = sys.unraisablehook
    sys.unraisablehook = _unraisable(previous_hook)

    def uninstall() -> None:
        sys.unraisablehook = previous_hook
        try:
            signal.set_wakeup_fd(previous)
        except (ValueError, OSError):
            pass
        os.close(write_fd)  # the watcher reads end-of-file and returns

    return uninstall
