import threading

import pytest

from adaptlps.preprocess.stages.scans import read_ahead


def test_read_ahead_gives_every_item_in_order():
    assert list(read_ahead(iter(range(100)), depth=3)) == list(range(100))
    assert list(read_ahead(iter([]))) == []


def test_read_ahead_raises_at_the_item_that_failed():
    def items():
        yield from range(5)
        raise KeyError("frame 5")

    got = []
    with pytest.raises(KeyError, match="frame 5"):
        for x in read_ahead(items()):
            got.append(x)
    assert got == list(range(5))


def test_a_consumer_that_stops_early_stops_the_reader():
    produced = []

    def items():
        for i in range(10_000):
            produced.append(i)
            yield i

    before = threading.active_count()
    gen = read_ahead(items(), depth=2)
    assert [next(gen) for _ in range(3)] == [0, 1, 2]
    gen.close()
    assert threading.active_count() == before
    # It read at most the queue's depth (and the item it held) beyond what was taken.
    assert len(produced) <= 3 + 2 + 1
