"""The data core of btfbench: directions, containers, colour, file formats, synthetic materials."""

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")
