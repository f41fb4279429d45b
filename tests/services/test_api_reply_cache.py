"""The API's reply cache: single flight, invalidation by map generation, stale-while-revalidate, a byte
bound, and gzip only for clients that accept it."""

from __future__ import annotations

import asyncio
import gzip
import os
import threading
import time

import pytest

from services.api import reply_cache
from services.api.reply_cache import GZIP_MIN_BYTES, ReplyCache, accepts_gzip


class Mapper:
    """A stand-in query function: counts calls, answers with the generation it saw, can be slow."""

    def __init__(self, delay_s: float = 0.0):
        self.calls = 0
        self.delay_s = delay_s
        self.generation = 0
        self._lock = threading.Lock()

    def fetch(self) -> bytes:
        with self._lock:
            self.calls += 1
        time.sleep(self.delay_s)
        return b'{"schema_version":1,"generation":%d}' % self.generation


def test_concurrent_misses_share_one_query():
    mapper = Mapper(delay_s=0.2)
    cache = ReplyCache(lambda: mapper.generation)

    async def main():
        return await asyncio.gather(*(cache.get("cells", mapper.fetch) for _ in range(20)))

    replies = asyncio.run(main())
    assert mapper.calls == 1 and len({r.raw for r in replies}) == 1


def test_a_map_update_is_served_stale_once_then_refreshed():
    mapper = Mapper()
    cache = ReplyCache(lambda: mapper.generation, max_stale_s=5.0, min_refresh_s=0.0)

    async def main():
        first = await cache.get("cells", mapper.fetch)
        mapper.generation = 1  # the mapper published an update
        stale = await cache.get("cells", mapper.fetch)  # served at once, refresh started
        deadline = time.monotonic() + 10.0  # the refresh runs in a worker thread, which a loaded machine may delay
        while cache._inflight and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        fresh = await cache.get("cells", mapper.fetch)
        return first, stale, fresh

    first, stale, fresh = asyncio.run(main())
    assert stale.raw == first.raw and stale.generation == 0
    assert fresh.generation == 1 and b'"generation":1' in fresh.raw
    assert mapper.calls == 2 and cache.stale_hits == 1


def test_an_outdated_reply_past_max_stale_waits_for_the_mapper():
    mapper = Mapper()
    cache = ReplyCache(lambda: mapper.generation, max_stale_s=0.0)

    async def main():
        await cache.get("cells", mapper.fetch)
        mapper.generation = 1
        return await cache.get("cells", mapper.fetch)

    reply = asyncio.run(main())
    assert reply.generation == 1 and mapper.calls == 2


def test_failures_are_not_cached():
    calls = []

    def failing() -> bytes:
        calls.append(1)
        raise RuntimeError("mapper gone")

    cache = ReplyCache(lambda: 0)

    async def main():
        for _ in range(2):
            try:
                await cache.get("cells", failing)
            except RuntimeError:
                pass

    asyncio.run(main())
    assert len(calls) == 2


def test_large_replies_get_a_gzip_copy_once():
    body = b'{"schema_version":1,"cells":[' + b'{"label":"tar_road"},' * 1000 + b"{}]}"
    assert len(body) > GZIP_MIN_BYTES
    reply = asyncio.run(ReplyCache(lambda: 0).get("cells", lambda: body))
    assert gzip.decompress(reply.gzipped) == body and len(reply.gzipped) < len(body) / 10


def test_the_cache_is_bounded_by_bytes_and_keeps_no_oversized_reply():
    """Distinct large replies (incompressible, so the gzip copy adds nearly as much again) never hold
    more than max_bytes; the most recently used stay; a reply above the fraction is served uncached."""
    cap = 4_000_000
    cache = ReplyCache(lambda: 0, max_bytes=cap)
    limit = int(cap * reply_cache.MAX_CACHED_REPLY_FRACTION)
    body = {k: b'{"schema_version":1,"x":"' + os.urandom(limit // 3).hex().encode()[: limit // 3] + b'"}'
            for k in range(40)}

    async def main():
        for k, raw in body.items():
            assert (await cache.get(f"cells{k}", lambda raw=raw: raw)).raw == raw
            assert cache.size_bytes <= cap
        huge = b'{"schema_version":1,"x":"' + os.urandom(limit).hex().encode() + b'"}'
        assert (await cache.get("huge", lambda: huge)).raw == huge

    asyncio.run(main())
    kept = cache._entries
    assert "huge" not in kept and "cells39" in kept and "cells0" not in kept
    assert cache.size_bytes == sum(e.size_bytes + len(k) for k, e in kept.items()) > cap / 2


def test_outdated_replies_past_max_stale_are_dropped(monkeypatch):
    monkeypatch.setattr(reply_cache, "PRUNE_PERIOD_S", 0.0)
    mapper = Mapper()
    cache = ReplyCache(lambda: mapper.generation, max_stale_s=0.05, min_refresh_s=0.0)

    async def main():
        await cache.get("a", mapper.fetch)
        mapper.generation = 1
        await asyncio.sleep(0.1)
        await cache.get("b", mapper.fetch)  # storing b drops a: outdated and too old to serve

    asyncio.run(main())
    assert list(cache._entries) == ["b"] and cache.size_bytes == cache._entries["b"].size_bytes + 1


@pytest.mark.parametrize("header, gzip_ok", [
    ("gzip", True), ("gzip, deflate, br", True), ("deflate, gzip;q=0.5", True), ("*", True),
    ("gzip;q=0, identity", False), ("GZIP; Q=0", False), ("identity", False), ("", False),
    ("*;q=0", False), ("gzip;q=0, *", False), ("br, *;q=0.1", True), ("gzip;q=oops", False),
])
def test_accept_encoding_q_values(header, gzip_ok):
    assert accepts_gzip(header) is gzip_ok
