"""The per-cloud caches (cloudmatrix._value_cache.ValueCache and the own layer's pairs) keep one
entry per cloud and keep the clouds in use: a scene's clouds relit in turn, and a cold frame's
two threads asking for the same cloud's pairs at once."""

import threading
import time

import numpy as np

from cloudmatrix import own_layer, shapes
from cloudmatrix._value_cache import ValueCache


def _key(k):
    return (np.full(3, float(k)),)


def test_a_hit_keeps_the_entry_in_use():
    """Bug caught: first in, first out dropped the cloud being relit when other clouds came
    after it (three clouds relit in turn missed every time)."""
    cache = ValueCache(kept=2)
    cache.put(_key(0), (), "zero")
    cache.put(_key(1), (), "one")
    assert cache.get(_key(0)) == "zero"  # in use again
    cache.put(_key(2), (), "two")  # drops the one used longest ago: 1, not 0
    assert cache.get(_key(0)) == "zero"
    assert cache.get(_key(1)) is None
    assert cache.get(_key(2)) == "two"


def test_two_threads_asking_for_the_same_pairs_search_once(monkeypatch):
    """Bug caught: the fixed sky's worker thread and the caller's both searched a cold cloud's
    pairs and both stored them: twice the work, and two entries of one cloud that evicted the
    scene's other clouds (a turned sun then searched its pairs again)."""
    mb = shapes.cumulus(600, seed=3)
    own_layer._PAIRS.clear()
    searches = []
    real = own_layer._searched_pairs

    def counted(centers, radii):
        searches.append(1)
        time.sleep(0.2)  # long enough that the other thread asks while this one searches
        return real(centers, radii)

    monkeypatch.setattr(own_layer, "_searched_pairs", counted)
    found = []
    threads = [threading.Thread(target=lambda: found.append(own_layer.pairs(mb.centers, mb.radii)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(searches) == 1
    assert len(own_layer._PAIRS) == 1
    assert found[0] is found[1]
    own_layer._PAIRS.clear()


def test_put_returns_what_it_drops():
    """The own layer reuses the memory of the pairs the cache drops: ``put`` must hand back
    exactly the values it dropped, oldest first (a lost one is memory not reused; a value
    still cached handed back would be overwritten while in use)."""
    cache = ValueCache(kept=2)
    assert cache.put(_key(0), (), "zero") == []
    assert cache.put(_key(1), (), "one") == []
    assert cache.put(_key(2), (), "two") == ["zero"]
    assert cache.get(_key(1)) == "one"
    assert cache.put(_key(3), (), "three") == ["two"]


def test_lookups_tell_arrays_apart_anywhere():
    """The lookup's look at three elements before the whole comparison: arrays differing only
    elsewhere (or only in shape) still miss, and equal ones hit (catches the first look taken
    as the answer)."""
    base = np.arange(30.0).reshape(10, 3)
    cache = ValueCache(kept=4)
    cache.put((base,), (), "base")
    for at in (0, 7, 15, 29):  # the probes (first, middle, last) and a place between them
        other = base.copy()
        other.flat[at] += 1e-9
        assert cache.get((other,)) is None, at
    assert cache.get((base.reshape(3, 10),)) is None
    assert cache.get((base[::-1][::-1].copy(),)) == "base"
    assert cache.get((np.asfortranarray(base),)) == "base"
