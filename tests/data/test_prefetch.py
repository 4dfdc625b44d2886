"""btfbench.data.chunks.prefetch: order, errors and early exit."""

from __future__ import annotations

import threading
import time

import pytest

from btfbench.data.chunks import prefetch


def test_items_arrive_in_order_and_are_read_ahead():
    produced = []

    def items():
        for i in range(6):
            produced.append(i)
            yield i

    out = []
    for item in prefetch(items(), depth=1):
        time.sleep(0.02)  # the consumer is slower: the producer is one item ahead when the next is asked for
        out.append((item, len(produced)))
    assert [i for i, _ in out] == list(range(6))
    assert all(seen >= item + 1 for item, seen in out)
    assert list(prefetch(iter(range(3)), depth=0)) == [0, 1, 2]


def test_a_producer_error_is_raised_where_it_happened():
    def items():
        yield 1
        raise OSError("disk gone")

    gen = prefetch(items())
    assert next(gen) == 1
    with pytest.raises(OSError, match="disk gone"):
        next(gen)


def test_closing_early_stops_the_producer():
    def items():
        for i in range(10_000):
            yield i

    before = threading.active_count()
    gen = prefetch(items(), depth=2)
    assert next(gen) == 0
    gen.close()
    assert threading.active_count() == before
