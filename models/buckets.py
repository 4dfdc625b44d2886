"""Shape buckets: the padded sizes the LM solves of ``klobe`` and ``lafortune`` are compiled for.

A compile of one LM solve costs more than a small fit itself, and a jax program is compiled per shape; so the
fits pad their batches (problems), light axes (klobe) and sample rows (lafortune) to a few sizes, powers of
two with a floor, with padding whose residual and Jacobian are exactly 0 (each model's own padding says how).
"""

from __future__ import annotations

__all__ = ["pow2_bucket", "light_bucket", "problem_bucket", "row_bucket", "SMALL_LIGHT_BUCKET", "MIN_PROBLEMS",
           "MIN_ROW_CHUNKS", "RESIDUAL_CHUNK"]

#: Smallest light bucket of a small klobe fit (:func:`light_bucket`).
SMALL_LIGHT_BUCKET = 64
#: Lafortune: the problems (texel x start) of one LM call are padded to a power of two, at least this many
#: (:func:`problem_bucket`), with problems that are done after evaluating their start (``Lafortune._solve``): the
#: gathers and scatters of the batched LM are compiled per problem count, and the counts of a fit are S x N for
#: its start counts S (1, 2 and 3 for k = 2) and N texels.  So the fits of an 8^2 crop (the stability and
#: held-out-view studies) run the programs of a 16^2 fit (counts 256, 512, 1024) instead of compiling their own.
MIN_PROBLEMS = 256
#: Lafortune: samples per chunk of the normal equations (3 Bonn views x 81 lights): chunks keep the Jacobian of a
#: chunk in the caches, which makes an LM iteration faster than one pass over all 6561 samples.
RESIDUAL_CHUNK = 243
#: Lafortune: fewest residual chunks a solve is compiled for (:func:`row_bucket`): 8 x 243 = 1,944 rows, more than
#: the 1,529 merged rows of the 81 x 81 Bonn sampling (``lafortune.merge_equal_samples``), so a fit on any subset
#: of it shares the full fit's programs.  Not more: the rows are copied into the LM lanes every iteration, so a
#: larger bucket slows every fit down (``benchmarks/bench_fit.py --model lafortune`` measures the rate).
MIN_ROW_CHUNKS = 8


def pow2_bucket(count: int, least: int = 1) -> int:
    """``max(count, least)`` rounded up to a power of two (``least`` a power of two: the next power of two of
    ``count``, at least ``least``)."""
    return 1 << (max(int(count), int(least), 1) - 1).bit_length()


def light_bucket(n_lights: int, small: bool = False) -> int:
    """Light count klobe's LM solves are compiled for: for a ``small`` fit (at most
    :data:`btfbench.models.klobe_fit.SMALL_FIELDS` fields) the next power of two, at least
    :data:`SMALL_LIGHT_BUCKET`; else ``n_lights`` (a large fit amortises its compiles, and padding would cost it
    compute in every iteration)."""
    if small:
        return pow2_bucket(n_lights, SMALL_LIGHT_BUCKET)
    return int(n_lights)


def problem_bucket(count: int) -> int:
    """Problems of one Lafortune LM call after padding: the next power of two, at least :data:`MIN_PROBLEMS` (a
    count of at most ``btfbench.models.lafortune.BATCH_PROBLEMS``, a power of two, stays within it)."""
    return pow2_bucket(count, MIN_PROBLEMS)


def row_bucket(rows: int, min_chunks: int = MIN_ROW_CHUNKS, chunk: int = RESIDUAL_CHUNK) -> int:
    """Rows Lafortune's solves are compiled for, ``rows`` padded: ``chunk`` times the next power of two of the
    chunks ``ceil(rows / chunk)``, at least ``min_chunks``.  The batched LM skips the chunks of padding
    (``solve_batched``'s ``residual_rows``, a traced count), so every row count of one bucket runs one compiled
    program: the Bonn sampling's 1,529 merged rows (7 chunks) and a fit on half its views or a third of its
    lights have one shape (:data:`MIN_ROW_CHUNKS`), and so do the coarse stages of all of them."""
    return int(chunk) * pow2_bucket(-(-int(rows) // int(chunk)), min_chunks)
