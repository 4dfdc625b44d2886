"""Function-level imports keep a heavy library off a path that does not need it, and each module says so once.

A function-level import of ``T`` in module ``M`` of the package is allowed when importing ``T`` at ``M``'s top
would make ``import M`` load a heavy library it does not load now: ``T`` is a heavy library (:data:`HEAVY`) or a
btfbench module that imports one at its top, directly or through other modules (computed from the sources
here, not listed by hand), or when it would close an import circle (``T`` imports ``M`` at its top).  Every
other import goes at the top of the module.

In ``btfbench.cli`` numpy and PIL count as heavy too, and so does every subcommand's module for the others:
``btfbench --help`` and ``btfbench <cmd> --help`` import no numpy and no other subcommand (tests/cli/test_main.py
runs them).

A module with function-level imports has one comment among its top-level statements, before its first ``def``
or ``class``, that says what is "imported inside" the functions and why, naming the heavy library (or the
subcommand module) each of those imports keeps off.

The checks read the sources with :mod:`ast` only; a planted violation shows that they fail.
"""

from __future__ import annotations

import ast
import functools
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("data", "fitting", "models", "gpu", "experiments", "cli")

#: Libraries kept off the paths that do not need them, by what ``python -X importtime -c "import X"`` reported
#: (cumulative, on a shared 2-core machine, so roughly): the jax family (jax 1.3 s; jaxopt, optimistix, equinox
#: and optax import it: 1.7 to 2.1 s), colour-science 1.1 s, scipy's submodules (scipy.interpolate 0.5 s,
#: scipy.ndimage 0.2 s; scipy itself 0.06 s), distributed 0.4 s, pandas 0.3 s, matplotlib 0.26 s (pyplot
#: 0.44 s), dask 0.17 s, imageio 0.1 s, tqdm 30 ms; and, whatever their import time, moderngl (an OpenGL
#: context), mitsuba and drjit (the optional ``btfbench[mitsuba]``), OpenEXR (optional), flip_evaluator and
#: scikit-image (the image metrics, needed only to score images).
HEAVY = frozenset({"jax", "jaxlib", "jaxopt", "optimistix", "equinox", "optax", "colour", "pandas", "distributed",
                   "dask", "scipy", "matplotlib", "imageio", "tqdm", "moderngl", "mitsuba", "drjit", "OpenEXR",
                   "flip_evaluator", "skimage"})
#: ... and, in btfbench.cli, numpy (0.11 s) and PIL: the subcommands' argument parsing imports neither.
CLI_HEAVY = HEAVY | {"numpy", "PIL"}
#: Libraries whose submodules load separately (``import scipy`` is 20 ms, ``scipy.ndimage`` 0.2 s more).
_BY_SUBMODULE = frozenset({"scipy", "skimage", "matplotlib"})


def _module_paths(root: Path = REPO) -> dict[str, Path]:
    out = {}
    for sub in SUBPACKAGES:
        for path in sorted((root / sub).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out["btfbench." + ".".join(parts)] = path
    return out


class Package:
    """The package's modules read from source: top-level and function-level imports, what each top level loads."""

    def __init__(self, sources: dict[str, str], packages: set[str]):
        self.sources = sources
        self.packages = packages                                  # the modules that are packages (__init__.py)
        self.trees = {m: _parse(s) for m, s in sources.items()}
        self.lazy = {m: self._lazy_names(t) for m, t in self.trees.items() if m in packages}
        self.top, self.local = {}, {}
        for m, source in sources.items():
            top, local = _imports(source)
            self.top[m] = set().union(*(self.targets(n, m) for n in top))
            self.local[m] = local
        self._loads = {}

    @staticmethod
    def _lazy_names(tree) -> dict[str, str] | None:
        """A package's PEP 562 table ``_NAMES`` (name -> submodule) when it has a module ``__getattr__``."""
        if not any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in tree.body):
            return None
        for n in tree.body:
            if isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_NAMES" for t in n.targets):
                return ast.literal_eval(n.value)
        return {}

    def targets(self, node, module: str) -> set[str]:
        """The modules an import statement in ``module`` names (a package's lazy name: the submodule it loads)."""
        if isinstance(node, ast.Import):
            return {a.name for a in node.names}
        if node.level:
            base = module.split(".") if module in self.packages else module.split(".")[:-1]
            base = base[:len(base) - node.level + 1]
            package = ".".join(base + ([node.module] if node.module else []))
        else:
            package = node.module
        out = set()
        for alias in node.names:
            sub = f"{package}.{alias.name}"
            lazy = self.lazy.get(package)
            if sub in self.sources:
                out.add(sub)
            elif lazy is not None:                                # loaded on first use: its module, or all of them
                out |= ({f"{package}.{lazy[alias.name]}"} if alias.name in lazy
                        else {m for m in self.sources if m.startswith(package + ".")})
            else:
                out.add(package)
        return out

    def loads(self, module: str) -> set[str]:
        """Every module ``import module`` loads: its parents, their top-level imports, and so on."""
        if module not in self._loads:
            seen, todo = set(), [module]
            while todo:
                m = todo.pop()
                if m in seen:
                    continue
                seen.add(m)
                parts = m.split(".")
                todo += [".".join(parts[:i]) for i in range(1, len(parts))]
                todo += self.top.get(m, ())
            self._loads[module] = seen
        return self._loads[module]

    def imports_at_top(self, start: str, module: str) -> bool:
        """``start`` reaches ``module`` through top-level imports (parent packages aside: no circle)."""
        seen, todo = set(), [start]
        while todo:
            m = todo.pop()
            if m == module:
                return True
            if m not in seen:
                seen.add(m)
                todo += self.top.get(m, ())
        return False

    def heavy(self, module: str, names) -> set[str]:
        """What of the heavy set importing ``names`` at the top of ``module`` loads (libraries, subcommands)."""
        cli = module == "btfbench.cli" or module.startswith("btfbench.cli.")
        heavy = CLI_HEAVY if cli else HEAVY
        commands = _subcommand_modules(self) - {module} if cli else set()
        out = set()
        for name in names:
            for m in self.loads(name):
                root = m.split(".")[0]
                if m in commands:
                    out.add(m)
                elif root in heavy:
                    out.add(".".join(m.split(".")[:2]) if root in _BY_SUBMODULE else root)
        return out

    def kept_off(self, module: str, node) -> set[str] | None:
        """What a function-level import keeps off ``import module`` (empty: nothing), or None if moving it up
        would close an import circle."""
        names = self.targets(node, module)
        if any(name != module and self.imports_at_top(name, module) for name in names):
            return None
        return self.heavy(module, names) - self.heavy(module, {module})

    def why_comment(self, module: str) -> list[str]:
        """The comments before the module's first ``def`` or ``class`` that say what is "imported inside"."""
        tree = self.trees[module]
        first = next((n.lineno for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                     ast.ClassDef))), None)
        lines = self.sources[module].splitlines()[:None if first is None else first - 1]
        blocks, current = [], []
        for line in lines + [""]:
            if line.startswith("#") and not line.startswith("#:"):
                current.append(line.lstrip("# "))
            elif current:
                blocks.append(" ".join(current))
                current = []
        return [b for b in blocks if "imported inside" in b]

    def problems(self, module: str) -> list[str]:
        """Each way ``module`` breaks the rule, one line each (empty: it keeps it)."""
        out, named = [], []
        path = _path_of(module, module in self.packages)
        for node in self.local[module]:
            kept = self.kept_off(module, node)
            if kept is None:
                continue
            if not kept:
                out.append(f"{path}:{node.lineno}: `{ast.unparse(node)}` keeps nothing heavy off: move it to the "
                           "top of the module")
            else:
                named.append((node, kept))
        if named:
            comments = self.why_comment(module)
            if len(comments) != 1:
                out.append(f"{path}: {len(comments)} comments say what is imported inside the functions and why "
                           f"(wanted one, before the first def or class)")
            else:
                for node, kept in named:
                    words = {k.split(".")[0] if not k.startswith("btfbench.") else k.removeprefix("btfbench.")
                             for k in kept}
                    if not any(re.search(rf"(?<!\w){re.escape(w)}(?![\w])", comments[0]) for w in words):
                        out.append(f"{path}:{node.lineno}: the comment names none of {sorted(words)}, which "
                                   f"`{ast.unparse(node)}` keeps off")
        return out


def _path_of(module: str, is_package: bool) -> str:
    path = module.removeprefix("btfbench.").replace(".", "/")
    return f"{path}/__init__.py" if is_package else f"{path}.py"


def _subcommand_modules(package: Package) -> set[str]:
    """``btfbench.cli.<module>`` of every subcommand, read from ``COMMANDS`` in cli/__init__.py."""
    for node in package.trees["btfbench.cli"].body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) == "COMMANDS":
            return {f"btfbench.cli.{module}" for module, _help in ast.literal_eval(node.value).values()}
    raise AssertionError("cli/__init__.py defines no COMMANDS")


@functools.lru_cache(maxsize=None)
def _parse(source: str) -> ast.Module:
    return ast.parse(source)


@functools.lru_cache(maxsize=None)
def _imports(source: str) -> tuple[list, list]:
    """The top-level and the function-level import statements of a module's source."""
    top, local = [], []

    def walk(node, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                (local if in_function else top).append(child)
            walk(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    walk(_parse(source), False)
    return top, local


@functools.lru_cache(maxsize=1)
def _sources() -> tuple[dict[str, str], frozenset[str]]:
    paths = _module_paths()
    return ({m: p.read_text() for m, p in paths.items()},
            frozenset(m for m, p in paths.items() if p.name == "__init__.py"))


def _package(extra: dict[str, str] | None = None) -> Package:
    sources, packages = _sources()
    return Package({**sources, **(extra or {})}, set(packages))


@pytest.fixture(scope="module")
def package() -> Package:
    return _package()


def test_function_level_imports_keep_a_heavy_library_off(package):
    problems = [line for m in sorted(package.sources) for line in package.problems(m)]
    assert problems == [], "\n".join(problems)


def test_the_heavy_set_is_computed_through_modules(package):
    # btfbench.fitting.evaluation imports jax at its top (through the models): a light-looking name is heavy
    assert "jax" in package.heavy("btfbench.experiments.fake", {"btfbench.fitting.evaluation"})
    # the models package loads a name's module on first use: the specs are jax-free, the classes are not
    assert "jax" not in package.heavy("btfbench.experiments.fake", {"btfbench.models.spec"})
    assert package.heavy("btfbench.cli.fake", {"btfbench.cli.checks"}) == set()
    assert "numpy" in package.heavy("btfbench.cli.fake", {"btfbench.data.io"})
    assert "btfbench.cli.render" in package.heavy("btfbench.cli.view", {"btfbench.cli.render"})


_COMMENT = "# jax is imported inside the functions that need it: `import btfbench.data.fake` stays light.\n\n"


@pytest.mark.parametrize("source, problem", [
    ("def f():\n    import json\n", "`import json` keeps nothing heavy off"),
    ("def f():\n    from btfbench.data.errors import BTFFormatError\n", "keeps nothing heavy off"),
    ("import jax\n\n\ndef f():\n    import jax.numpy as jnp\n", "`import jax.numpy as jnp` keeps nothing heavy"),
    ("def f():\n    import jax\n", "0 comments say what is imported inside"),
    ("# numpy is imported inside f.\n\ndef f():\n    import jax\n", "the comment names none of ['jax']"),
    (_COMMENT + "# scipy is imported inside g.\n\ndef f():\n    import jax\n", "2 comments say"),
    (_COMMENT + "def f():\n    import jax\n", None),
    (_COMMENT + "def f():\n    from btfbench.fitting.evaluation import score\n", None),
])
def test_a_planted_violation_fails(source, problem):
    found = _package({"btfbench.data.fake": source}).problems("btfbench.data.fake")
    if problem is None:
        assert found == []
    else:
        assert len(found) == 1 and problem in found[0], found


def test_an_import_that_would_close_a_circle_may_stay():
    extra = {"btfbench.data.fake_a": "import btfbench.data.fake_b\n",
             "btfbench.data.fake_b": "def f():\n    import btfbench.data.fake_a\n"}
    assert _package(extra).problems("btfbench.data.fake_b") == []


def test_the_data_core_and_the_fit_driver_import_light():
    """``import btfbench.data.io`` (every loader) and the fit driver load none of the heavy libraries: colour-science
    comes with the first colour conversion, jax with the first model."""
    code = ("import json, sys\n"
            "import btfbench.data.io, btfbench.fitting.driver\n"
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    loaded = set(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert sorted(loaded & HEAVY) == []
