"""btfbench fitting package."""
