"""Texture memory with and without synthesis (Meseth et al. 2003 section 6).

Without synthesis the model's parameter textures cover the whole ``height x width`` surface; with Tong's
indirection they cover only the ``sample x sample`` crop, plus the index texture: ``2 x int16`` = 4 bytes per
output texel (an RG16I texture; int16 holds any sample side up to 32767).
"""

from __future__ import annotations

__all__ = ["INDEX_BYTES_PER_TEXEL", "memory_report"]

#: (y, x) as two int16 per output texel.
INDEX_BYTES_PER_TEXEL = 2 * 2


def memory_report(model, height: int, width: int, n_views: int = 81, n_lights: int = 81, sample: int = 64,
                  dtype="float32") -> dict:
    """Bytes of ``model``'s textures for a ``height x width`` material, directly and via a synthesised index.

    ``model``: a :class:`btfbench.models.base.Model` (anything with ``memory_bytes`` and ``label``).  Returns
    ``full_bytes`` (= ``model.memory_bytes(height, width, n_views, n_lights, dtype)``), ``sample_bytes`` (the
    same for ``sample x sample``), ``index_bytes`` (``height * width * 4``), ``synthesis_bytes`` (sample +
    index) and ``reduction`` (full / synthesis).
    """
    full = int(model.memory_bytes(height, width, n_views, n_lights, dtype))
    sample_bytes = int(model.memory_bytes(sample, sample, n_views, n_lights, dtype))
    index_bytes = int(height) * int(width) * INDEX_BYTES_PER_TEXEL
    synth = sample_bytes + index_bytes
    return {
        "model": getattr(model, "label", type(model).__name__),
        "height": int(height), "width": int(width), "sample": int(sample),
        "n_views": int(n_views), "n_lights": int(n_lights), "dtype": str(dtype),
        "full_bytes": full,
        "sample_bytes": sample_bytes,
        "index_bytes": index_bytes,
        "synthesis_bytes": synth,
        "reduction": full / synth if synth else float("inf"),
    }
