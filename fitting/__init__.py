"""How models are fitted: options, solvers (below the models), the streaming driver and scoring."""

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")
