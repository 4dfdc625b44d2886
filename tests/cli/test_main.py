"""The ``btfbench`` entry point (:func:`btfbench.cli.main`): help of every subcommand, lazy imports (``btfbench
--help`` imports no subcommand module, numpy or jax), exit code 2 for a bad command line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from btfbench.cli import COMMANDS, build_parser, command_module, main

HEAVY = ("numpy", "jax", "jaxlib", "jaxopt", "moderngl", "PIL", "scipy", "pandas", "matplotlib", "colour")

FIT_FLAGS = ("--model", "--lobes", "--components", "--holdout", "--seed", "--max-iter", "--tol", "--solver",
             "-o", "--output", "--force", "--quiet")


def _exit_code(argv, capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out, err = capsys.readouterr()
    return exc.value.code, out, err


def test_top_level_help_lists_every_subcommand(capsys):
    code, out, _ = _exit_code(["--help"], capsys)
    assert code == 0
    flat = " ".join(out.split())                              # argparse wraps the help lines
    for name, (_module, help_line) in COMMANDS.items():
        assert f" {name} " in flat and help_line in flat
    assert set(COMMANDS) >= {"info", "generate", "fit", "score", "render", "synthesize", "run", "verify"}


def test_fit_help_lists_every_flag(capsys):
    code, out, _ = _exit_code(["fit", "--help"], capsys)
    assert code == 0
    assert out.startswith("usage: btfbench fit ")
    for flag in FIT_FLAGS:
        assert flag in out


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_subcommand_help_lists_its_arguments(name, capsys):
    code, out, _ = _exit_code([name, "--help"], capsys)
    assert code == 0 and out.startswith(f"usage: btfbench {name}")
    sub = next(a for a in build_parser(name)._actions if a.dest == "command").choices[name]
    for action in sub._actions:
        for option in action.option_strings:
            assert option in out
        if not action.option_strings:
            assert action.dest in out


@pytest.mark.parametrize("name", list(COMMANDS))
def test_module_contract(name):
    module = command_module(name)
    assert module.HELP == COMMANDS[name][1]
    assert callable(module.add_arguments) and callable(module.run)
    assert bool(getattr(module, "USES_JAX", False)) == (name in ("fit", "score", "run", "render", "evaluate"))


_PROBE = """
import json, sys
import btfbench.cli as cli
cli.build_parser().format_help()
try:
    cli.main({argv!r})
except SystemExit as exc:
    code = exc.code
print(json.dumps({{"code": code, "modules": sorted(sys.modules)}}))
"""


def _probe(argv) -> tuple[int, set[str]]:
    proc = subprocess.run([sys.executable, "-c", _PROBE.format(argv=argv)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    return result["code"], set(result["modules"])


def _heavy(modules) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in HEAVY)


def test_top_level_help_imports_no_subcommand_numpy_or_jax():
    code, modules = _probe(["--help"])
    assert code == 0
    assert "btfbench.cli" in modules                          # the probe did import the CLI ...
    assert _heavy(modules) == []                              # ... and nothing heavy came with it
    subcommands = {f"btfbench.cli.{module}" for module, _ in COMMANDS.values()}
    assert sorted(subcommands & modules) == []


@pytest.mark.parametrize("name", list(COMMANDS))
def test_subcommand_help_imports_only_its_module(name):
    code, modules = _probe([name, "--help"])
    assert code == 0
    assert _heavy(modules) == []                              # heavy imports belong inside run(args)
    others = {f"btfbench.cli.{m}" for n, (m, _) in COMMANDS.items() if n != name}
    assert f"btfbench.cli.{COMMANDS[name][0]}" in modules and sorted(others & modules) == []


def test_unknown_subcommand_exits_2(capsys):
    code, out, err = _exit_code(["frobnicate"], capsys)
    assert code == 2 and "invalid choice: 'frobnicate'" in err and out == ""
    code, _, err = _exit_code([], capsys)
    assert code == 2 and "required" in err


def test_errors_are_funnelled_to_exit_2(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("btfbench info: error: ") and "missing" in err


def test_python_m_btfbench_cli():
    proc = subprocess.run([sys.executable, "-m", "btfbench.cli", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: btfbench")
    proc = subprocess.run([sys.executable, "-m", "btfbench.cli", "nope"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
