"""btfbench gpu package."""
