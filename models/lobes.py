"""The exponent cap shared by the lobe models: ``exp(MAX_LOG)`` = exp(80) ~ 5.5e34 < float32 max (~3.4e38)."""

__all__ = ["MAX_LOG"]

#: Largest exponent ``n log(dot)`` evaluated by a lobe (``klobe``, ``lafortune``): exp(80) stays finite in float32.
MAX_LOG = 80.0
