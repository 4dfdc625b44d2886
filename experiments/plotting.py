"""Matplotlib setup (Agg) and figure saving shared by :mod:`~btfbench.experiments.figures` and
:mod:`~btfbench.experiments.rendering`: PNGs written atomically with fixed metadata."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import io  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402

from btfbench.data.files import atomic_write_bytes  # noqa: E402

#: ``plt`` is pyplot with the Agg backend already selected (import it from here to keep that order).
__all__ = ["plt", "save_figure"]

# Fixed metadata so reruns write byte-identical PNGs.
_PNG_META = {"Software": None}


def save_figure(fig, path) -> None:
    """Write ``fig`` as a PNG (100 dpi) atomically to ``path`` and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata=_PNG_META)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
