"""Meseth et al. 2003 Fig. 6: views of the sample (small) and the same views through the index (large).

A figure, so it sits with the experiments; the synthesis itself is :mod:`btfbench.data.texsynth`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from btfbench.data.colour import luminance, srgb_encode
from btfbench.data.files import atomic_file
from btfbench.data.texsynth.indexfile import _as_index, lookup

__all__ = ["figure6"]


def figure6(btf, index, views, path, sample_origin=(0, 0), title: str | None = None) -> Path:
    """Save a PNG: one column per measured ``(view, light)`` pair of ``views``; top the sample crop, bottom the
    synthesis looked up through ``index`` (a :class:`~btfbench.data.texsynth.indexfile.TextureIndex` or a raw
    ``[H', W', 2]`` array with ``sample_origin``), drawn at their relative sizes.

    Both images of a column share one exposure (99th luminance percentile of the sample -> 0.9), then the exact
    sRGB transfer.
    """
    t = _as_index(index, sample_origin)
    y0, x0 = t.sample_origin
    s = t.sample_size
    ratio = s / max(t.height, t.width)
    fig = Figure(figsize=(3.2 * len(views), 3.2 * (1 + ratio) + 0.4), dpi=100)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, len(views), height_ratios=[ratio, 1.0])
    for col, (v, l) in enumerate(views):
        crop = np.asarray(btf.data[v, l, y0:y0 + s, x0:x0 + s], dtype=np.float32)
        synth = lookup(btf, t, v, l)
        p99 = float(np.percentile(luminance(crop), 99))
        scale = 0.9 / p99 if p99 > 0 else 1.0
        for row, img in ((0, crop), (1, synth)):
            ax = fig.add_subplot(grid[row, col])
            ax.imshow(srgb_encode(img * scale), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"view {v}, light {l}", fontsize=9)
    if title:
        fig.suptitle(title)
    path = Path(path)
    with atomic_file(path) as tmp:  # a figure is complete or absent, never half-written
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png")
    return path
