"""The generated reference pages of the documentation site: command line, config schema, model options.

Both pages are written from the code that parses and checks the input, so they cannot drift from it:

* ``reference/cli.md`` from the ``btfbench`` argparse parser (:func:`btfbench.cli.build_parser` with every
  subcommand's arguments), one section per subcommand in :data:`btfbench.cli.COMMANDS` order;
* ``reference/config.md`` from :mod:`btfbench.experiments.config_schema` (every section, key, kind and range
  :func:`~btfbench.experiments.config_schema.check_config` enforces) and the shipped ``quick.toml`` as an example;
* ``reference/model-options.md`` from the built-in models' specs (:mod:`btfbench.models.spec`).

The MkDocs hook ``docs/hooks.py`` adds them to every site build (``mkdocs build``), so the site always shows the
parser and schema of the code it is built from; ``python -m btfbench.cli.reference_pages DIR`` writes the same
pages as files (for reading them without MkDocs).
"""

from __future__ import annotations

if not (__name__.startswith("btfbench.") or __package__ == "btfbench.cli"):  # the second: python -m btfbench.cli.reference_pages
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")

import argparse
import json
import os
import sys
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

from btfbench.cli import COMMANDS, EXIT_CODES, PLUGIN_COMMANDS, build_parser
from btfbench.data.files import atomic_file
from btfbench.experiments import config_schema
from btfbench.models.spec import builtin_specs

__all__ = ["PAGES", "cli_page", "config_page", "write_pages"]

#: Width of the usage lines in the CLI page (argparse wraps at the terminal width otherwise).
_WIDTH = "100"


@contextmanager
def _columns(width: str):
    """Fix argparse's wrapping width (it reads ``COLUMNS``) for the duration of the block."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = width
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def _cell(text) -> str:
    """``text`` as one Markdown table cell: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommand parsers of the ``btfbench`` parser, by name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("the btfbench parser has no subcommands")


def _argument_rows(sub: argparse.ArgumentParser) -> list[str]:
    """One Markdown table row per argument of ``sub``: names, value (metavar or choices), default, help.

    The help text is argparse's own expansion (``%(default)s`` and the like filled in), so a row reads as
    ``btfbench COMMAND --help`` does."""
    formatter = sub._get_formatter()
    rows = []
    for action in sub._actions:
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS or action.dest == "debug":
            continue  # -h and --debug: the same for every subcommand, described once at the top
        if action.option_strings:
            names = ", ".join(f"`{s}`" for s in action.option_strings)
        else:
            names = f"`{action.metavar or action.dest}`" + (" (repeatable)" if action.nargs in ("+", "*") else "")
        if action.nargs == 0 or not action.option_strings and action.choices is None:
            value = ""
        elif action.choices is not None:
            value = " \\| ".join(f"`{c}`" for c in action.choices)
        else:
            value = f"`{formatter._metavar_formatter(action, action.dest.upper())(1)[0]}`"
        if action.required and action.option_strings:
            value = (value + " (required)").strip()
        default = action.default
        shown = "" if default in (None, False, [], argparse.SUPPRESS) or not action.option_strings else f"`{default}`"
        text = formatter._expand_help(action) if action.help else ""
        rows.append(f"| {names} | {_cell(value)} | {_cell(shown)} | {_cell(text)} |")
    return rows


def cli_page() -> str:
    """The Markdown of ``reference/cli.md``: every subcommand's usage line and arguments.

    Returns:
        The page text, generated from :func:`btfbench.cli.build_parser` with every subcommand's arguments.
    """
    with _columns(_WIDTH):
        parser = build_parser(*COMMANDS)
        subs = _subparsers(parser)
        lines = [
            "# Command line",
            "",
            "<!-- generated from the argparse parsers in cli/ by btfbench.cli.reference_pages; do not edit -->",
            "",
            "`btfbench [--debug] COMMAND ...`: one subcommand per task. `--debug` (before or after the subcommand) "
            "prints the traceback of an error; without it an error is one line, "
            "`btfbench COMMAND: error: MESSAGE`, and an exit code per class of failure "
            f"({', '.join(f'{code} {name}' for name, code in EXIT_CODES.items())}; see "
            "[errors and exit codes](exit-codes.md)). "
            f"`--plugin MODULE:CLASS` (commands {', '.join(f'`{c}`' for c in PLUGIN_COMMANDS)}) registers a model "
            "class from another package first ([adding a model](../guide/plugins.md)).",
            "",
            "| command | what it does |",
            "|---|---|",
        ]
        lines += [f"| [`{name}`](#{name}) | {_cell(help_line)} |" for name, (_m, help_line) in COMMANDS.items()]
        for name, (_module, help_line) in COMMANDS.items():
            sub = subs[name]
            usage = sub.format_usage().removeprefix("usage: ").rstrip()
            lines += ["", f"## {name}", "", help_line[:1].upper() + help_line[1:] + ".", "",
                      "```text", usage, "```", ""]
            if sub.description:
                lines += [sub.description, ""]
            lines += ["| argument | value | default | meaning |", "|---|---|---|---|"] + _argument_rows(sub)
            if sub.epilog:
                lines += ["", sub.epilog]
    return "\n".join(lines) + "\n"


def _range_text(kind: str, spec) -> str:
    """The allowed values of a schema entry ``(kind, spec)`` in words: choices, ``> 0`` or an inclusive range."""
    if not spec:
        return ""
    if kind in ("str", "strs"):
        return "one of " + ", ".join(f"`{c}`" for c in spec)
    lo, hi = spec
    if kind == "float" and lo == 0.0 and hi is None:
        return "> 0"
    return f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"


def _schema_table(schema: dict) -> list[str]:
    """A Markdown table of a schema section (key -> ``(kind, spec)``): key, value kind, allowed values."""
    rows = ["| key | value | allowed |", "|---|---|---|"]
    for key, (kind, spec) in schema.items():
        rows.append(f"| `{key}` | {_cell(config_schema._KIND_TEXT[kind])} | {_cell(_range_text(kind, spec))} |")
    return rows


def config_page() -> str:
    """The Markdown of ``reference/config.md``: every section and key :func:`check_config` accepts.

    Returns:
        The page text, generated from :mod:`btfbench.experiments.config_schema` (sections, keys, kinds,
        ranges and choices) with ``experiments/quick.toml`` as the example.
    """
    lines = [
        "# Config schema",
        "",
        "<!-- generated from experiments/config_schema.py by btfbench.cli.reference_pages; do not edit -->",
        "",
        "An experiment config is a TOML file run by `btfbench run CONFIG`. Before anything is generated or fitted, "
        "every section, key, type and range below is checked; the first problem stops the run with one line "
        "naming the file, the section and the key, e.g. `quick.toml: [fit] max_iter: expected an integer, got "
        "'fifty'`. Unknown keys are errors in every section except `[paper]` (free-form notes). Directions are "
        "`[THETA, PHI]` in degrees in tangent space (z = normal): a view's theta lies in [0, 90), a light's in "
        "[0, 90]. Ranges are inclusive. See [experiments and configs](../guide/experiments.md) for what each "
        "section makes.",
        "",
        "## Top level",
        "",
    ]
    lines += _schema_table(config_schema._TOP_SCALARS)
    lines += ["", "## `[materials.NAME]`", "",
              "One table per material; give exactly one of `synthetic` (a built-in material) or `path` (any data "
              "source btfbench reads; a relative path is taken from the working folder). `measured` (true or a "
              "table of capture settings) makes a measured-like capture of a synthetic material.", ""]
    lines += _schema_table(config_schema.MATERIAL_KEYS)
    lines += ["", "## `[[models]]`", "",
              "An array of tables, one per model to fit: `id` (a registered model, `btfbench models` lists them) "
              "and the model's options as further keys (e.g. `lobes = 2`); ids and options are checked against "
              "the model's own declaration when the config is loaded."]
    for section, table in config_schema.SECTIONS.items():
        lines += ["", f"## `[{section}]`", ""]
        if table is None:
            lines.append("Free-form: any keys, not read by the runner.")
        else:
            lines += _schema_table(table)
    example = resources.files("btfbench.experiments").joinpath("quick.toml").read_text()
    lines += ["", "## Example: `experiments/quick.toml`", "", "```toml", example.rstrip(), "```"]
    return "\n".join(lines) + "\n"


def model_options_page() -> str:
    """The Markdown of ``reference/model-options.md``: every built-in model's options, from its spec.

    Returns:
        The page text, generated from :func:`btfbench.models.spec.builtin_specs` (the specs the registry, the
        command line and the config checker read): per model its summary, layout, options with kind, default,
        allowed values and help, the size knobs and the texture precisions.  Plugins are left out, so the page
        does not depend on what is installed (``btfbench models`` lists them).
    """
    lines = [
        "# Model options",
        "",
        "<!-- generated from the model specs (models/*_spec.py) by btfbench.cli.reference_pages; do not edit -->",
        "",
        "Every option of every built-in model, as `btfbench fit --model-option KEY=VALUE` and a config's "
        "`[[models]]` tables take them (defaults and values as in TOML); options marked *(flag)* also have their "
        "own `btfbench fit --KEY` flag, and `btfbench models` lists the same. Options are checked before any work. *Size knobs* set how many floats a texel stores "
        "or how large the model is (the rate-distortion studies sweep them over the range given). The "
        "equations, layouts and bytes per texel are in [models](models.md).",
    ]
    for model_id, spec in builtin_specs().items():
        lines += ["", f"## `{model_id}`", "", (spec.summary[:1].upper() + spec.summary[1:] + ".") if spec.summary
                  else "", "",
                  f"- per view: {'yes' if spec.per_view else 'no (one parameter set per texel)'}"
                  + ("; texels coupled (fitted as one)" if spec.couples_texels else ""),
                  f"- layout: {spec.layout}" if spec.layout else "- layout: see [models](models.md)",
                  f"- texture precisions: {', '.join(spec.precisions)}",
                  f"- citation: {spec.citation}", ""]
        if not spec.options:
            lines.append("No options.")
            continue
        lines += ["| option | kind | default | allowed | knob | meaning |", "|---|---|---|---|---|---|"]
        for o in spec.options:
            knob = ""
            if o.knob:
                sweep = (".." if o.kind in ("int", "float") else ", ").join(map(str, o.sweep or ()))
                knob = "size knob" + (f", swept {sweep}" if sweep else "")
            name = f"`{o.name}`" + (" (flag)" if o.flag else "")
            lines.append(f"| {name} | {o.kind} | `{json.dumps(o.default)}` | {_cell(o.allowed())} | {_cell(knob)} | "
                         f"{_cell(o.help)} |")
    return "\n".join(lines) + "\n"


#: page path under docs/ -> function returning its Markdown.
PAGES = {"reference/cli.md": cli_page, "reference/config.md": config_page,
         "reference/model-options.md": model_options_page}


def write_pages(folder) -> list[Path]:
    """Write every page of :data:`PAGES` under ``folder``.

    Arguments:
        folder: the root the page paths are relative to (``docs/`` of a checkout, or any folder).

    Returns:
        The paths written.
    """
    written = []
    for rel, make in PAGES.items():
        path = Path(folder) / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp:
            Path(tmp).write_text(make())
        written.append(path)
    return written


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m btfbench.cli.reference_pages DIR")
    for p in write_pages(sys.argv[1]):
        print(p)
