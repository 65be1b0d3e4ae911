"""The engine's cache: bounded by bytes, least recently used first out, one builder per key, counted."""

from __future__ import annotations

import threading
import time

import numpy as np

from lidia_service.engine import Engine, LRUCache
from lidia_service.schemas import QualityRequest
from lidia_service.settings import Settings


def test_lru_evicts_the_least_recently_used_within_the_budget():
    events = []
    cache = LRUCache(100, lambda kind, event: events.append((kind, event)))
    for key in "abc":
        cache.get_or_create(key, "map", lambda k=key: (k, 40))
    assert cache.keys() == ["b", "c"] and cache.nbytes == 80  # a (oldest) went when c came in
    cache.get_or_create("b", "map", lambda: ("never", 40))  # a hit refreshes b
    cache.get_or_create("d", "map", lambda: ("d", 40))
    assert cache.keys() == ["b", "d"]
    assert events.count(("map", "eviction")) == 2 and events.count(("map", "hit")) == 1
    assert events.count(("map", "miss")) == 4


def test_lru_keeps_an_entry_bigger_than_the_budget_alone():
    cache = LRUCache(10, None)
    cache.get_or_create("a", "map", lambda: ("a", 5))
    assert cache.get_or_create("big", "map", lambda: ("big", 50)) == "big"
    assert cache.keys() == ["big"]


def test_lru_builds_each_key_once_under_concurrency():
    cache = LRUCache(1 << 20, None)
    calls = []

    def build():
        calls.append(1)
        time.sleep(0.05)
        return object(), 10

    got = []
    threads = [threading.Thread(target=lambda: got.append(cache.get_or_create("k", "map", build))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len({id(v) for v in got}) == 1


def test_engine_under_a_small_budget_evicts_light_masks_and_counts_them(tmp_path):
    engine = Engine(Settings(store=tmp_path, demo=True, zenoh=False, cache_bytes=3000 + 2 * 3256, instance="t"))
    request = lambda d: QualityRequest.model_validate(  # noqa: E731
        {"poses": [{"q_cw": [1, 0, 0, 0], "t_cw": [0, 0, 14]}], "lights": [{"type": "sun", "direction": d}]}
    )
    answers = [engine.score("demo", request(d)).results[0] for d in ([0, 0, -1], [0, 0, 1], [1, 0, 0], [0, 0, -1])]
    assert answers[0] == answers[3]  # recomputed after eviction, identical
    value = engine.cache_events.labels("mask", "eviction")._value.get()
    assert value >= 1 and engine.cache.nbytes <= engine.settings.cache_bytes
    assert np.isfinite(answers[1].fif)
