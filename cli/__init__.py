"""``btfbench`` command line: the top layer of btfbench.

One module per subcommand, ``btfbench.cli.<module>``, holding its arguments and its handler:

* ``HELP``: the one-line help (the same text as in :data:`COMMANDS`);
* ``add_arguments(parser)``: adds the subcommand's arguments to its subparser;
* ``run(args) -> int``: the handler; its heavy imports (numpy, jax, OpenGL) are inside it;
* ``USES_JAX = True`` where the handler compiles with jax: :func:`main` then turns on the persistent
  compilation cache (:mod:`btfbench.cli.jaxcache`) first.

:data:`COMMANDS` maps each name to ``(module, one-line help)`` without importing any subcommand module, and
:func:`main` imports only the module of the subcommand being run, so ``btfbench --help`` imports neither numpy
nor jax (``tests/cli/test_main.py`` checks that).  Bad input raises one of BTFFormatError / FileExistsError /
FileNotFoundError / ValueError; :func:`main` prints ``btfbench <cmd>: error: <msg>`` on stderr and returns 2.
"""

from __future__ import annotations

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")

import argparse
import importlib
import sys

__all__ = ["COMMANDS", "PLUGIN_COMMANDS", "build_parser", "command_module", "main"]

#: subcommand -> (module under btfbench.cli, one-line help); in the order ``btfbench --help`` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("info", "describe a BTF data source (native, UBO2003, UTIA, RTI folder, .ptm)"),
    "generate": ("generate", "render a synthetic BTF material"),
    "fit": ("fit", "fit a model to a data source"),
    "score": ("score", "score a fit against data"),
    "render": ("render", "render a fit (or a data source, as the raw model) on a scene"),
    "synthesize": ("synthesize", "BTF texture synthesis (Tong et al. 2002): write an index texture"),
    "run": ("run", "run an experiment config (TOML) and write tables, figures and a report"),
}


#: Subcommands that take ``--plugin MODULE:CLASS`` (models from other packages, :mod:`btfbench.models.plugins`).
PLUGIN_COMMANDS = ("fit", "score", "render", "run")


def command_module(name: str):
    """The module ``btfbench.cli.<module>`` of subcommand ``name`` (imported now)."""
    return importlib.import_module(f"{__name__}.{COMMANDS[name][0]}")


def _command_in(argv) -> str | None:
    """The subcommand named in ``argv``: its first positional token (the top level has no other option than -h)."""
    for token in argv:
        if not token.startswith("-"):
            return token if token in COMMANDS else None
    return None


def build_parser(*with_arguments: str) -> argparse.ArgumentParser:
    """The ``btfbench`` parser: every subcommand with its help line; those named in ``with_arguments`` also get
    their arguments (importing their modules).  ``build_parser(*COMMANDS)`` is the full parser."""
    p = argparse.ArgumentParser(prog="btfbench", description="Fit, score and render BTF reflectance models.")
    sub = p.add_subparsers(dest="command", required=True)
    for name, (_module, help_line) in COMMANDS.items():
        s = sub.add_parser(name, help=help_line)
        if name in with_arguments:
            command_module(name).add_arguments(s)
            if name in PLUGIN_COMMANDS:
                s.add_argument("--plugin", action="append", default=[], metavar="MODULE:CLASS",
                               help="register a model class from another package first (repeatable; installed "
                                    "plugins of the btfbench.models entry-point group need no flag)")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    name = _command_in(argv)
    args = build_parser(*([name] if name else [])).parse_args(argv)
    module = command_module(args.command)
    if getattr(module, "USES_JAX", False):
        from btfbench.cli.jaxcache import enable_compilation_cache

        enable_compilation_cache()
    from btfbench.data.errors import BTFFormatError

    try:
        if getattr(args, "plugin", None):
            from btfbench.models.plugins import load_plugins

            load_plugins(args.plugin)
        return int(module.run(args) or 0)
    except (BTFFormatError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"btfbench {args.command}: error: {exc}", file=sys.stderr)
        return 2
