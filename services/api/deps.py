"""The API's one Zenoh session and what hangs off it, as a FastAPI dependency.

``Link`` is opened in the app's lifespan and closed when it ends (``with``-style, so the
process never hangs at exit on Zenoh's callback threads); routes get it with
``Depends(get_link)`` and never open sessions of their own.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Iterator, NoReturn

import zenoh
from fastapi import Request
from fastapi.responses import Response
from pydantic import BaseModel

from services.api.fleet import FleetRegistry, FleetWatcher
from services.api.mapper_client import MapperClient, selector
from services.api.reply_cache import MapGeneration, ReplyCache
from services.api.settings import ApiSettings
from services.zenoh_config import OpenInterrupted, SessionOpenError, open_session

log = logging.getLogger(__name__)


@dataclass
class Link:
    settings: ApiSettings
    session: zenoh.Session
    mapper: MapperClient
    registry: FleetRegistry
    replies: ReplyCache

    async def mapper_reply(self, request: Request, key: str, model: type[BaseModel],
                           params: dict[str, str] | None = None) -> Response:
        """The mapper's validated reply to one query, through the reply cache."""
        reply = await self.replies.get(selector(key, params), lambda: self.mapper.query_json(key, model, params))
        return reply.response(request, self.replies.generation)


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Set ``stop`` on SIGINT/SIGTERM too, while the session opens: uvicorn's handlers (which still run,
    so uvicorn knows it should exit) only flag its server, and the lifespan that opens the session
    blocks uvicorn's loop until the open returns. Only the main thread can install handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}

    def handler(sig, frame):
        stop.set()
        if callable(previous[sig]):
            previous[sig](sig, frame)

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _open_session(config: zenoh.Config) -> zenoh.Session:
    """The session; on SIGINT/SIGTERM while no router answers, the process ends at once with exit 0,
    and with exit 2 and one line when Zenoh cannot open a session with the config.

    Nothing has started then (uvicorn binds its port only after the lifespan's startup), and any
    exception out of the lifespan would come out of uvicorn as a page of traceback and exit 3. The
    open is left waiting in its daemon thread, in native code: ``os._exit`` skips only Python's
    finalization, after the log is flushed."""
    stop = threading.Event()
    try:
        with _stop_on_signals(stop):
            return open_session(config, stop)
    except OpenInterrupted as exc:
        _exit_now(0, logging.INFO, f"api {exc}")
    except SessionOpenError as exc:  # a config Zenoh parsed but cannot open (a listen port in use, say)
        _exit_now(2, logging.ERROR, str(exc))


def _exit_now(code: int, level: int, message: str) -> NoReturn:
    """Log ``message``, flush, and end the process with ``code`` before uvicorn starts anything."""
    log.log(level, "%s", message)
    logging.shutdown()
    sys.stdout.flush()
    os._exit(code)


@contextlib.contextmanager
def open_link(settings: ApiSettings, config: zenoh.Config) -> Iterator[Link]:
    """Open the session, start watching the fleet; undeclare and close on exit."""
    session = _open_session(config)
    watcher: FleetWatcher | None = None
    generation: MapGeneration | None = None
    try:
        registry = FleetRegistry(offline_debounce_s=settings.offline_debounce_s)
        watcher = FleetWatcher(session, registry)
        generation = MapGeneration(session)
        replies = ReplyCache(generation, max_stale_s=settings.max_stale_s, min_refresh_s=settings.min_refresh_s)
        yield Link(settings, session, MapperClient(session, settings.query_timeout_s), registry, replies)
    finally:
        try:
            if generation is not None:
                generation.close()
            if watcher is not None:
                watcher.close()
            session.close()
        except zenoh.ZError as exc:
            log.warning("closing the Zenoh session failed: %s", exc)


def link_of(request: Request) -> Link:
    """The app's Link, for hot routes that skip dependency injection (it costs ~0.3 ms a request)."""
    return request.app.state.link


async def get_link(request: Request) -> Link:
    """The dependency: ``link: Link = Depends(get_link)`` (async, so no worker-thread hop)."""
    return request.app.state.link
