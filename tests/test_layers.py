"""The import rule of docs/ARCHITECTURE.md, checked on the real tree and shown to fail on a violation.

* ``lint-imports`` (import-linter) keeps the contracts in ``pyproject.toml``: the layers
  data <- fitting's solver-side base (options | codegen | transfer | compile_clock) <- fitting's solver side
  (solvers, init, threads, memo) <- models <- fitting's driver side (driver <- gpu | evaluation | distributed
  <- view_holdout) <- experiments <- cli, and a data core free of optimiser, GL and plotting libraries.
* Every module of the package lies in exactly one layer: none is unchecked.
* No import circle between modules, counting function-level imports too (grimp records them), so no
  function-level import can be there to dodge a circle; the ones left are laziness.
* The generic names ``btf``, ``models``, ``fitting``, ``gpu``, ``experiments`` are not importable.

The violation test copies the package's sources into a scratch ``btfbench`` namespace, adds one upward import and
runs the same ``lint-imports`` on it in a clean interpreter (``-S``: no site-packages ``.pth`` files, so the
editable install cannot redirect ``btfbench`` to the real tree).
"""

from __future__ import annotations

import graphlib
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("data", "fitting", "models", "gpu", "experiments", "cli")
ROOTS = tuple(f"btfbench.{p}" for p in SUBPACKAGES)


def _lint(cwd: Path, pythonpath: str | None = None, isolated: bool = False) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONIOENCODING="utf-8")
    cmd = [sys.executable]
    if isolated:
        cmd.append("-S")
        env["PYTHONPATH"] = pythonpath
    cmd += ["-c", "import sys; from importlinter.cli import lint_imports; "
                  "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True))"]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_contracts_are_kept():
    result = _lint(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Contracts: 2 kept, 0 broken." in result.stdout


def _scratch_copy(tmp_path: Path) -> Path:
    """The package's ``.py`` files under ``tmp_path/src/btfbench/`` and the lint config in ``tmp_path``."""
    dest = tmp_path / "src" / "btfbench"
    for sub in SUBPACKAGES:
        shutil.copytree(REPO / sub, dest / sub, ignore=shutil.ignore_patterns("__pycache__", "*.glsl", "*.toml",
                                                                             "results"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def _isolated_path(tmp_path: Path) -> str:
    # -S drops site-packages; put it back on PYTHONPATH (no .pth processing: no editable finder).
    purelib, platlib = sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]
    return os.pathsep.join([str(tmp_path / "src"), purelib, platlib])


def test_scratch_copy_of_the_tree_passes(tmp_path):
    """The copy procedure itself is sound: the unmodified copy keeps every contract."""
    root = _scratch_copy(tmp_path)
    result = _lint(root, _isolated_path(tmp_path), isolated=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Analyzed" in result.stdout and "Contracts: 2 kept, 0 broken." in result.stdout


def _layers() -> list[list[str]]:
    """The layers contract of ``pyproject.toml``: per layer, its modules (``|`` and ``:`` separated)."""
    import re
    import tomllib

    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]
    layers = next(c for c in config["contracts"] if c["type"] == "layers")["layers"]
    return [[m.strip() for m in re.split(r"[|:]", layer)] for layer in layers]


def test_every_module_lies_in_exactly_one_layer():
    layers = _layers()
    graph = grimp.build_graph(*ROOTS)
    unchecked, twice = [], []
    for module in sorted(m for m in graph.modules if m.startswith("btfbench.")):
        homes = [i for i, layer in enumerate(layers)
                 if any(module == m or module.startswith(m + ".") for m in layer)]
        if not homes:
            unchecked.append(module)
        elif len(homes) > 1:
            twice.append(module)
    # The fitting package's own __init__ holds no code: it is the folder of two layers' modules.
    assert unchecked == ["btfbench.fitting"], unchecked
    assert not {d for d in graph.find_modules_directly_imported_by("btfbench.fitting") if d.startswith("btfbench")}
    assert twice == []


@pytest.mark.parametrize("importer, line", [
    ("data/colour.py", "from btfbench.experiments import runner  # deliberate violation\n"),
    ("fitting/transfer.py", "from btfbench.fitting import memo  # deliberate violation\n"),
    ("fitting/memo.py", "def _late():\n    from btfbench.models import base  # deliberate violation\n"),
    ("models/ptm.py", "def _late():\n    from btfbench.fitting.driver import fit_btf  # deliberate violation\n"),
    ("data/directions.py", "import moderngl  # deliberate violation\n"),
])
def test_deliberate_violation_fails(tmp_path, importer, line):
    root = _scratch_copy(tmp_path)
    target = root / "src" / "btfbench" / importer
    target.write_text(target.read_text() + "\n\n" + line)
    result = _lint(root, _isolated_path(tmp_path), isolated=True)
    assert result.returncode != 0, result.stdout
    assert "BROKEN" in result.stdout
    module = "btfbench." + importer[:-3].replace("/", ".")
    assert module in result.stdout


def test_no_import_cycles_between_modules():
    graph = grimp.build_graph(*ROOTS)
    deps = {m: {d for d in graph.find_modules_directly_imported_by(m) if d.startswith("btfbench.")}
            for m in graph.modules if m.startswith("btfbench.")}
    # A package's __init__ importing its own submodules is not a circle through files; drop parent edges.
    for m, ds in deps.items():
        ds.discard(m)
    try:
        list(graphlib.TopologicalSorter(deps).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import circle: {' -> '.join(exc.args[1])}")


@pytest.mark.parametrize("name", ["btf", "models", "fitting", "gpu", "experiments", "cli", "data"])
def test_generic_top_level_names_are_not_importable(name, tmp_path):
    """From any folder, the repository root included, only ``btfbench.*`` imports."""
    for cwd in (tmp_path, REPO):
        result = subprocess.run([sys.executable, "-c", f"import {name}"], cwd=cwd, capture_output=True, text=True,
                                timeout=60)
        assert result.returncode != 0, f"`import {name}` worked in {cwd}"
        assert "ImportError" in result.stderr or "ModuleNotFoundError" in result.stderr
