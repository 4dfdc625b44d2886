"""``btfbench`` command line: the top layer of btfbench.

One module per subcommand, ``btfbench.cli.<module>``, holding its arguments and its handler:

* ``HELP``: the one-line help (the same text as in :data:`COMMANDS`);
* ``add_arguments(parser)``: adds the subcommand's arguments to its subparser;
* ``run(args) -> int``: the handler; its heavy imports (numpy, jax, OpenGL) are inside it;
* ``USES_JAX = True`` where the handler compiles with jax: :func:`main` then turns on the persistent
  compilation cache (:mod:`btfbench.cli.jaxcache`) first.

:data:`COMMANDS` maps each name to ``(module, one-line help)`` without importing any subcommand module, and
:func:`main` imports only the module of the subcommand being run, so ``btfbench --help`` imports neither numpy
nor jax (``tests/cli/test_main.py`` checks that).

Errors: :func:`main` turns every failure into one line ``btfbench <cmd>: error: <msg>`` on stderr and an exit
code per class (:data:`EXIT_CODES`, :func:`exit_code_for`); a traceback is printed only with the global
``--debug`` flag (accepted before or after the subcommand: ``btfbench --debug fit ...``, ``btfbench fit ... --debug``).

====  ==========================================================================================
code  meaning
====  ==========================================================================================
0     success
1     unexpected internal error (a bug: rerun with ``--debug`` and report the traceback)
2     bad input or usage: BTFFormatError, ValueError, FileExistsError, FileNotFoundError,
      argparse usage errors
3     I/O or resource error: any other OSError (permission denied, not a directory, disk full
      ``ENOSPC``, read-only file system), MemoryError
130   interrupted (Ctrl-C / SIGINT; 143 for SIGTERM); partial output is removed by the atomic writers
====  ==========================================================================================
"""

from __future__ import annotations

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")

import argparse
import errno
import importlib
import os
import signal
import sys
import traceback

from btfbench.cli.jaxcache import enable_compilation_cache
from btfbench.cli.signals import Terminated, announce, exit_now, install
from btfbench.data.errors import BTFFormatError

# btfbench.data.files and btfbench.models.plugins (numpy) are imported inside the functions that need them:
# `btfbench --help` imports neither numpy nor jax.

__all__ = ["COMMANDS", "PLUGIN_COMMANDS", "EXIT_CODES", "build_parser", "command_module", "entry", "exit_code_for", "main"]

#: subcommand -> (module under btfbench.cli, one-line help); in the order ``btfbench --help`` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("info", "describe a BTF data source (native, UBO2003, UBO2014 .btf, UTIA, RTI folder, .ptm)"),
    "generate": ("generate", "render a synthetic BTF material"),
    "fit": ("fit", "fit a model to a data source"),
    "score": ("score", "score a fit against data"),
    "render": ("render", "render a fit (or a data source, as the raw model) on a scene"),
    "view": ("view", "view fits in a browser (WebGL2): serve the viewer, write it as a static page, or take a screenshot"),
    "synthesize": ("synthesize", "BTF texture synthesis (Tong et al. 2002): write an index texture"),
    "run": ("run", "run an experiment config (TOML) and write tables, figures and a report"),
    "verify": ("verify", "check a native store's data against its recorded content hash"),
    "convert": ("convert", "convert a data source (e.g. a UBO2014 .btf) to .npy, a native store, a UBO2003 folder or a UBO2014 .btf"),
    "evaluate": ("evaluate", "render fits at unmeasured directions and score them against the truth (FLIP, SSIM, PSNR, |dY|, Delta E)"),
    "leaderboard": ("leaderboard", "merge image-space result files into one table per dataset, sorted by FLIP"),
    "models": ("models", "list the models with their size knobs, options, storage precisions and citations (no jax needed)"),
}

#: Exit codes of :func:`main`, one per class of failure (see the module docstring).
EXIT_CODES: dict[str, int] = {"ok": 0, "internal": 1, "usage": 2, "io": 3, "interrupted": 130, "broken_pipe": 141,
                              "terminated": 143}


#: Subcommands that take ``--plugin MODULE:CLASS`` (models from other packages, :mod:`btfbench.models.plugins`).
PLUGIN_COMMANDS = ("fit", "score", "render", "view", "run", "evaluate", "models")


def command_module(name: str):
    """The module ``btfbench.cli.<module>`` of subcommand ``name`` (imported now)."""
    return importlib.import_module(f"{__name__}.{COMMANDS[name][0]}")


def _command_in(argv) -> str | None:
    """The subcommand named in ``argv``: its first positional token (the top level has no other option than -h)."""
    for token in argv:
        if not token.startswith("-"):
            return token if token in COMMANDS else None
    return None


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line too: ``btfbench <cmd>: error: <msg>``, exit code 2."""

    def error(self, message):
        self.exit(EXIT_CODES["usage"], f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(*with_arguments: str) -> argparse.ArgumentParser:
    """The ``btfbench`` parser: every subcommand with its help line; those named in ``with_arguments`` also get
    their arguments (importing their modules).  ``build_parser(*COMMANDS)`` is the full parser."""
    p = _Parser(prog="btfbench", description="Fit, score and render BTF reflectance models.")
    p.add_argument("--debug", action="store_true", help="print the traceback of an error (any subcommand)")
    sub = p.add_subparsers(dest="command", required=True)
    for name, (_module, help_line) in COMMANDS.items():
        s = sub.add_parser(name, help=help_line)
        # SUPPRESS: a subparser's own default would overwrite a --debug given before the subcommand.
        s.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="print the traceback of an error")
        if name in with_arguments:
            command_module(name).add_arguments(s)
            if name in PLUGIN_COMMANDS:
                s.add_argument("--plugin", action="append", default=[], metavar="MODULE:CLASS",
                               help="register a model class from another package first (repeatable; installed "
                                    "plugins of the btfbench.models entry-point group need no flag)")
    return p


def _on_sigterm(signum, frame):
    raise Terminated()


def exit_code_for(exc: BaseException) -> int:
    """The exit code of :func:`main` for ``exc`` (:data:`EXIT_CODES`)."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_CODES["interrupted"]
    if isinstance(exc, Terminated):
        return EXIT_CODES["terminated"]
    if isinstance(exc, (BTFFormatError, FileExistsError, FileNotFoundError, ValueError)):
        return EXIT_CODES["usage"]
    if isinstance(exc, (OSError, MemoryError)):
        return EXIT_CODES["io"]
    return EXIT_CODES["internal"]


def error_message(exc: BaseException) -> str:
    """One line describing ``exc`` for the user."""
    if isinstance(exc, MemoryError):
        return f"out of memory{': ' + str(exc) if str(exc) else ''}"
    if isinstance(exc, OSError) and exc.errno == errno.EFBIG:  # the process's file-size limit (ulimit -f, RLIMIT_FSIZE)
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}file too large: the file-size limit of this process (ulimit -f) was reached"
    if isinstance(exc, OSError) and exc.strerror and exc.filename and not isinstance(exc, FileExistsError):
        text = f"{exc.filename}: {exc.strerror}"
    elif isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        text = "no space left on device"
    else:
        text = str(exc) or type(exc).__name__
    plugin = _plugin_raising(exc)
    if plugin is not None:
        model_id, module = plugin
        text = (f"plugin model {model_id!r} ({module}) raised {type(exc).__name__}: {text} (an error in the "
                f"plugin; rerun with --debug for the traceback)")
    elif exit_code_for(exc) == EXIT_CODES["internal"]:
        text = f"internal error: {type(exc).__name__}: {text} (rerun with --debug for the traceback)"
    return " ".join(text.split())


def _plugin_raising(exc: BaseException):
    """``(model id, module)`` of the plugin model whose code raised ``exc`` (the innermost traceback frame in a
    module of a registered model class from outside btfbench), else None."""
    registry = sys.modules.get("btfbench.models.registry")
    if registry is None:
        return None
    plugins = {cls.__module__: model_id for model_id, cls in registry.MODELS.items()
               if not cls.__module__.startswith("btfbench.")}
    if not plugins:
        return None
    # a frame counts when its module is the class's module or lies in the same top-level package
    packages = {name.split(".", 1)[0]: model_id for name, model_id in plugins.items()}
    found, tb = None, exc.__traceback__
    while tb is not None:
        module = tb.tb_frame.f_globals.get("__name__", "")
        model_id = plugins.get(module, packages.get(module.split(".", 1)[0]))
        if model_id is not None:
            found = (model_id, module)
        tb = tb.tb_next
    return found


class _ClosedStdout:
    """``sys.stdout`` when the process started with it closed (``btfbench ... >&-``): a write is one error."""

    closed = False

    def write(self, text):
        raise OSError(errno.EBADF, "standard output is closed: nowhere to write the result (run it with stdout open,"
                                   " or >/dev/null to discard it)", "stdout")

    def flush(self):
        pass


def _remove_half_written() -> None:
    """Remove the atomic writers' temporaries still on disk when a command ends on an error or a signal: a
    signal that lands between a temporary's creation and its writer's ``with`` (no cleanup of its own runs
    then) leaves nothing behind either."""
    from btfbench.data.files import remove_live_temporaries

    try:
        remove_live_temporaries()
    except OSError:
        pass


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if sys.stdout is None:
        sys.stdout = _ClosedStdout()
    name = _command_in(argv)
    try:
        args = build_parser(*([name] if name else [])).parse_args(argv)
    except KeyboardInterrupt:
        print(f"btfbench{' ' + name if name else ''}: error: interrupted", file=sys.stderr)
        return EXIT_CODES["interrupted"]
    debug = bool(getattr(args, "debug", False))
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (main() called from a thread): leave SIGTERM alone
        pass
    unwatch = install(args.command)  # ends the process if the main thread cannot unwind in time
    try:
        module = command_module(args.command)
        if getattr(module, "USES_JAX", False):
            enable_compilation_cache()
        if getattr(args, "plugin", None):
            from btfbench.models.plugins import load_plugins

            load_plugins(args.plugin)
        code = int(module.run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows up here, inside the handlers below
        return code
    except BrokenPipeError:  # the reader of stdout went away (`btfbench score ... | head`): quiet, as Unix tools are
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_CODES["broken_pipe"]
    except (KeyboardInterrupt, Terminated) as exc:
        if debug:
            traceback.print_exc()
        announce(args.command)
        _remove_half_written()
        return exit_code_for(exc)
    except Exception as exc:
        if debug:
            traceback.print_exc()
        print(f"btfbench {args.command}: error: {error_message(exc)}", file=sys.stderr)
        _remove_half_written()
        return exit_code_for(exc)
    finally:
        unwatch()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def entry() -> None:
    """The ``btfbench`` console script and ``python -m btfbench.cli``: :func:`main` on ``sys.argv``, then the exit.

    After SIGINT/SIGTERM the process ends without the interpreter's shutdown (``os._exit``, streams flushed first):
    fit threads may still be inside a jitted call, and tearing jax's runtime down under them can crash the process
    (a segmentation fault instead of exit 130/143).  What is half-written has been removed by then."""
    code = main()
    if code in (EXIT_CODES["interrupted"], EXIT_CODES["terminated"]):
        exit_now(code)
    sys.exit(code)
