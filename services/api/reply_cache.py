"""Caching the mapper's replies in the API, invalidated by the mapper's own map updates.

A cells or grid reply over a large region is megabytes of JSON that takes the mapper and the API
hundreds of milliseconds to build and validate, while the map itself changes only when the mapper
applies a batch (and then publishes a ``MapUpdate`` on ``rollmap/map/updates``). So:

- ``MapGeneration`` counts the map updates the API has seen (the callback only increments a
  counter; it never parses the update).
- ``ReplyCache`` keeps validated replies (raw JSON and a gzip copy made once) per query, tagged
  with the generation seen *before* the query was sent, so a reply is never newer than its tag.
- A reply whose generation is current is served as is. Identical concurrent misses share one
  query to the mapper (single flight). A reply that is out of date but younger than
  ``max_stale_s`` is served while one background query refreshes it (stale-while-revalidate):
  readers see the map as of at most one refresh ago instead of all waiting for the mapper.
  Refreshes of one query start at most every ``min_refresh_s``, so a map that changes many times a
  second costs the mapper a bounded number of large replies. Each response says which generation
  it is (``X-Map-Generation``) and whether it was stale (``X-Map-Stale``).
- Failures are not cached: a refresh that fails leaves the stale reply, which expires after
  ``max_stale_s``, after which readers get the mapper's error (503 when it does not answer).
- The cache is bounded by size, not by count (`REPLY_CACHE_MAX_BYTES`, raw plus gzip copy): the
  read endpoints are open, and 128 entries of 36 MB cell replies would have been 4.6 GB. A reply
  above `MAX_CACHED_REPLY_FRACTION` of the cap is served but not kept (it would evict everything
  else), least recently used entries go first, and outdated entries older than ``max_stale_s``
  (which can never be served again) are dropped whenever a reply is stored.
"""

from __future__ import annotations

import asyncio
import gzip
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import anyio.to_thread
import zenoh
from fastapi import Request
from fastapi.responses import Response

from schemas import keys

log = logging.getLogger(__name__)

GZIP_MIN_BYTES = 4096
GZIP_LEVEL = 1
"""Level 1 compresses map JSON about 10x at a fraction of the CPU of the default level."""
REPLY_CACHE_MAX_BYTES = 64 * 1024 * 1024
"""Most bytes (raw JSON plus its gzip copy) the reply cache of one API process holds."""
MAX_CACHED_REPLY_FRACTION = 1 / 8
"""A reply larger than this share of the cap (8 MiB of 64) is served uncached."""
PRUNE_PERIOD_S = 1.0
"""Outdated entries past ``max_stale_s`` are looked for at most this often (a pass is O(entries))."""


class MapGeneration:
    """How many map updates this API process has received (a subscriber on rollmap/map/updates)."""

    def __init__(self, session: zenoh.Session):
        self._lock = threading.Lock()
        self.value = 0
        self._subscriber = session.declare_subscriber(keys.MAP_UPDATES, self._bump)

    def _bump(self, _sample: zenoh.Sample) -> None:
        with self._lock:
            self.value += 1

    def close(self) -> None:
        self._subscriber.undeclare()


@dataclass(frozen=True)
class CachedReply:
    generation: int
    filled_s: float
    raw: bytes
    gzipped: bytes | None

    @property
    def size_bytes(self) -> int:
        return len(self.raw) + (0 if self.gzipped is None else len(self.gzipped))

    def response(self, request: Request, current_generation: int) -> Response:
        headers = {"X-Map-Generation": str(self.generation),
                   "X-Map-Stale": "1" if self.generation != current_generation else "0",
                   "Vary": "Accept-Encoding"}
        if self.gzipped is not None and accepts_gzip(request.headers.get("accept-encoding", "")):
            headers["Content-Encoding"] = "gzip"
            return Response(content=self.gzipped, media_type="application/json", headers=headers)
        return Response(content=self.raw, media_type="application/json", headers=headers)


@lru_cache(maxsize=256)
def accepts_gzip(accept_encoding: str) -> bool:
    """Whether an Accept-Encoding header (RFC 9110 12.5.3) accepts gzip: its q-value, or that of
    ``*`` when gzip is not named, is above 0. ``gzip;q=0, identity`` refuses it (a substring test
    sent it gzip all the same). Cached: clients send a handful of distinct headers."""
    named: dict[str, float] = {}
    for item in accept_encoding.lower().split(","):
        coding, *params = (part.strip() for part in item.split(";"))
        q = 1.0
        for param in params:
            name, _, value = param.partition("=")
            if name.strip() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0  # a malformed weight accepts nothing rather than guessing
        if coding:
            named[coding] = q
    return named.get("gzip", named.get("x-gzip", named.get("*", 0.0))) > 0.0


def make_reply(generation: int, raw: bytes) -> CachedReply:
    packed = gzip.compress(raw, compresslevel=GZIP_LEVEL) if len(raw) >= GZIP_MIN_BYTES else None
    return CachedReply(generation, time.monotonic(), raw, packed)


class ReplyCache:
    """Per-query cache of mapper replies; use from the event loop only (no locks needed there)."""

    def __init__(self, generation: MapGeneration | Callable[[], int], *, max_bytes: int = REPLY_CACHE_MAX_BYTES,
                 max_stale_s: float = 5.0, min_refresh_s: float = 0.5):
        self._generation = generation if callable(generation) else (lambda: generation.value)
        self.max_bytes = max_bytes
        self.max_stale_s = max_stale_s
        self.min_refresh_s = min(min_refresh_s, max_stale_s)
        self._entries: OrderedDict[str, CachedReply] = OrderedDict()
        self.size_bytes = 0
        self._pruned_s = -math.inf
        self._inflight: dict[str, asyncio.Future] = {}
        self.hits = self.stale_hits = self.misses = 0

    @property
    def generation(self) -> int:
        return self._generation()

    async def get(self, cache_key: str, fetch: Callable[[], bytes]) -> CachedReply:
        """The reply for ``cache_key``; ``fetch`` (blocking, run in a worker thread) queries the mapper."""
        current = self.generation
        entry = self._entries.get(cache_key)
        if entry is not None:
            self._entries.move_to_end(cache_key)
            if entry.generation == current:
                self.hits += 1
                return entry
            age_s = time.monotonic() - entry.filled_s
            if age_s < self.max_stale_s:
                self.stale_hits += 1
                if cache_key not in self._inflight and age_s >= self.min_refresh_s:
                    self._start_fill(cache_key, fetch).add_done_callback(_log_failure)
                return entry
            self._drop(cache_key)  # too old to serve: free it now rather than at the next prune
        self.misses += 1
        future = self._inflight.get(cache_key) or self._start_fill(cache_key, fetch)
        return await asyncio.shield(future)

    def _start_fill(self, cache_key: str, fetch: Callable[[], bytes]) -> asyncio.Future:
        future = asyncio.ensure_future(self._fill(cache_key, fetch))
        self._inflight[cache_key] = future
        return future

    async def _fill(self, cache_key: str, fetch: Callable[[], bytes]) -> CachedReply:
        generation = self.generation  # read before the query: the reply is at least this new
        try:
            reply = await anyio.to_thread.run_sync(lambda: make_reply(generation, fetch()))
        finally:
            self._inflight.pop(cache_key, None)
        self._store(cache_key, reply)
        return reply

    def _store(self, cache_key: str, reply: CachedReply) -> None:
        """Keep ``reply`` within the byte cap (see the module docstring for what goes first)."""
        self._drop(cache_key)
        now = time.monotonic()
        if now - self._pruned_s >= PRUNE_PERIOD_S:
            self._pruned_s = now
            current = self.generation
            for key in [k for k, e in self._entries.items()
                        if e.generation != current and now - e.filled_s >= self.max_stale_s]:
                self._drop(key)
        size = reply.size_bytes + len(cache_key)
        if size > self.max_bytes * MAX_CACHED_REPLY_FRACTION:
            return
        while self._entries and self.size_bytes + size > self.max_bytes:
            self._drop(next(iter(self._entries)))
        self._entries[cache_key] = reply
        self.size_bytes += size

    def _drop(self, cache_key: str) -> None:
        entry = self._entries.pop(cache_key, None)
        if entry is not None:
            self.size_bytes -= entry.size_bytes + len(cache_key)


def _log_failure(future: asyncio.Future) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.warning("background refresh of a cached map reply failed: %s", future.exception())
