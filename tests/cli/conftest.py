"""Fixtures of the CLI tests: the GL context and the fit factory of the GPU tests (``btfbench render``)."""

from tests.gpu.conftest import fit_factory, gl  # noqa: F401  (fixtures, found by name)
