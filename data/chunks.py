"""Streaming a BTF in chunks of texel rows: what every fit reads, and the per-field average colour.

Memory: a chunk is ``btf.texels(y0, y1)`` -> ``[V, L, rows, W, 3]`` float32, with ``rows * W`` close to
``chunk_texels``; only the chunk is held in RAM, so a memmapped native BTF far larger than RAM is read chunk
by chunk (a 256^2 x 81 x 81 BTF is 5 GB as float32; with 4096 texels a chunk is
4096 * 81 * 81 * 3 * 4 B = 320 MB plus its luminance).

Colour (the pinned convention of :mod:`btfbench.models.base`): ``colour = mean(RGB) / mean(Y)`` over the fitted
samples of the field, so ``Y(colour) = 1``.  A texel whose mean luminance is <= :data:`DARK_LUMINANCE` gets the
neutral colour ``(1, 1, 1)`` (``Y(1, 1, 1) = 1`` for Rec.709 weights) instead of a 0/0.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass

import numpy as np

from btfbench.data.colour import luminance

# tqdm is imported inside the function that shows the progress bar: reading a BTF in chunks without one loads no tqdm.

__all__ = ["Chunk", "iter_chunks", "prefetch", "light_indices", "rows_per_chunk", "tile_bounds", "field_colour",
           "DARK_LUMINANCE"]

#: Mean luminance at or below which a texel's average colour is undefined and set to neutral (1, 1, 1).
DARK_LUMINANCE = 1e-10


@dataclass
class Chunk:
    """One chunk of texel rows ``y0:y1`` (``N = (y1 - y0) * W`` texels, row-major).

    ``rgb``: ``[V, L, N, 3]`` float32 (fitted lights only, non-finite samples set to 0);
    ``lum``: ``[V, L, N]`` float32 luminance of ``rgb`` (:func:`btfbench.data.colour.luminance`);
    ``nonfinite``: non-finite values replaced (counted per channel);
    ``finite``: ``[V, L, N]`` bool, False where any channel of the sample was non-finite, so that a model can
    leave those samples out of its loss instead of fitting the zeros; ``None`` when every sample is finite.
    """

    y0: int
    y1: int
    rgb: np.ndarray
    lum: np.ndarray
    nonfinite: int
    finite: np.ndarray | None = None


def light_indices(n_lights: int, light_mask=None) -> np.ndarray:
    """Indices ``[L']`` of the fitted lights: where ``light_mask [L]`` is True (all lights when it is None)."""
    if light_mask is None:
        return np.arange(n_lights)
    mask = np.asarray(light_mask, dtype=bool)
    if mask.shape != (n_lights,):
        raise ValueError(f"light_mask has {mask.size} entries, the BTF has {n_lights} lights")
    if not mask.any():
        raise ValueError("light_mask selects no light")
    return np.flatnonzero(mask)


def rows_per_chunk(width: int, chunk_texels: int) -> int:
    return max(1, int(chunk_texels) // max(1, int(width)))


def tile_bounds(height: int, width: int, chunk_texels: int = 4096, chunks_per_tile: int = 1) -> list[tuple[int, int]]:
    """Texel-row tiles ``[(y0, y1), ...]`` covering ``height`` rows, each ``chunks_per_tile`` whole chunks of
    :func:`iter_chunks` (the last one may be shorter).

    A tile starts on a chunk boundary, so fitting tile by tile (``iter_chunks(..., y0=y0, y1=y1)``) feeds a
    model exactly the chunks a fit over all rows does: the tiling of a distributed fit
    (:mod:`btfbench.fitting.distributed`) cannot change its result.
    """
    rows = rows_per_chunk(width, chunk_texels) * max(1, int(chunks_per_tile))
    return [(y0, min(int(height), y0 + rows)) for y0 in range(0, int(height), rows)]


def iter_chunks(btf, lights=None, chunk_texels: int = 4096, progress: bool = False, desc: str | None = None,
                y0: int = 0, y1: int | None = None):
    """Yield :class:`Chunk` objects over the texel rows ``y0:y1`` of ``btf`` (default: all), about
    ``chunk_texels`` texels each.

    ``lights``: indices ``[L']`` of the lights to keep (:func:`light_indices`; None: all); ``progress``: a
    tqdm bar over texels.  ``y0`` should lie on a chunk boundary (:func:`tile_bounds`) for the chunks to be
    those of a fit over all rows.
    """
    lights = np.arange(btf.n_lights) if lights is None else np.asarray(lights)
    all_lights = len(lights) == btf.n_lights
    rows = rows_per_chunk(btf.width, chunk_texels)
    stop = btf.height if y1 is None else min(btf.height, int(y1))
    starts = range(int(y0), stop, rows)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=(stop - int(y0)) * btf.width, unit="texel", desc=desc, leave=False, disable=None)
    try:
        for y0 in starts:
            y1 = min(stop, y0 + rows)
            block = btf.texels(y0, y1)  # [V, L, rows, W, 3] float32 copy of just these rows
            if not all_lights:
                block = block[:, lights]
            v, l_count = block.shape[:2]
            rgb = block.reshape(v, l_count, -1, 3)
            bad = ~np.isfinite(rgb)
            nonfinite = int(bad.sum())
            finite = None
            if nonfinite:
                rgb = np.where(bad, np.float32(0), rgb)
                finite = ~bad.any(axis=-1)
            yield Chunk(y0, y1, rgb, luminance(rgb), nonfinite, finite)
            if bar is not None:
                bar.update((y1 - y0) * btf.width)
    finally:
        if bar is not None:
            bar.close()


def prefetch(items, depth: int = 1):
    """Yield the items of the iterable ``items`` in order, computing up to ``depth`` of them ahead in a
    background thread (reading and converting the next chunk while the caller fits this one).

    The producer is plain numpy / file reading, which releases the GIL, so on a machine whose second core the
    fit leaves idle the read is hidden behind the fit.  An exception in the producer is raised in the caller
    at the item where it occurred; closing the generator early (``break``, an exception or Ctrl-C in the
    caller) stops the producer after the item it is reading.  Memory: the producer starts an item only once
    the caller has taken the one before it (a semaphore of ``depth`` slots), so at most ``depth + 1`` items are
    alive: the caller's and those read ahead.
    """
    if depth < 1:
        yield from items
        return
    ready: queue.Queue = queue.Queue()
    slots = threading.Semaphore(depth)
    stop = threading.Event()
    done = object()

    def produce():
        try:
            iterator = iter(items)
            while True:
                while not slots.acquire(timeout=0.1):
                    if stop.is_set():
                        return
                if stop.is_set():
                    return
                item = next(iterator, done)
                ready.put((item, None))
                if item is done:
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            ready.put((done, exc))

    worker = threading.Thread(target=produce, name="btfbench-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item, exc = ready.get()
            if item is done:
                if exc is not None:
                    raise exc
                return
            slots.release()
            yield item
            del item
    finally:
        stop.set()
        worker.join()


def field_colour(rgb: np.ndarray, lum: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """``mean(RGB) / mean(Y)`` over ``axes`` of ``rgb [..., 3]`` / ``lum [...]``; neutral for dark texels."""
    mean_rgb = rgb.mean(axis=axes, dtype=np.float64)
    mean_y = lum.mean(axis=axes, dtype=np.float64)[..., None]
    dark = mean_y <= DARK_LUMINANCE
    colour = np.where(dark, 1.0, mean_rgb / np.where(dark, 1.0, mean_y))
    return colour.astype(np.float32)
