"""btfbench experiments package."""
