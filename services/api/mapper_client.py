"""Queries from the API to the mapper's Zenoh queryables (``rollmap/map/q/...``).

The mapper is the only owner of the map; the API holds no copy. A query's JSON reply is checked
against the reply model in ``schemas/`` (so a mapper speaking another contract is an error here,
not garbage passed to a client) and then served as the mapper's own bytes, without a second
serialisation.
"""

from __future__ import annotations

import json
from typing import TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from schemas.base import SCHEMA_VERSION

ReplyModel = TypeVar("ReplyModel", bound=BaseModel)


class MapperUnavailable(RuntimeError):
    """No reply from the mapper within the timeout (HTTP 503)."""


class MapperRejected(ValueError):
    """The mapper answered with an error reply ``{"error": ..., "field": ...}`` (HTTP 4xx)."""

    def __init__(self, error: str, field: str | None):
        super().__init__(error)
        self.error = error
        self.field = field


class MapperContractError(RuntimeError):
    """The mapper's reply does not match the reply model (HTTP 502)."""


class MapperFailed(RuntimeError):
    """The mapper answered a valid query with an internal error (``ErrorReply.internal``, HTTP 502):
    the fault is the mapper's, not the request's."""


def selector(key: str, params: dict[str, str] | None = None) -> str:
    """``key?a=1;b=2``: Zenoh selector parameters are ``;``-separated."""
    if not params:
        return key
    return key + "?" + ";".join(f"{name}={value}" for name, value in params.items())


class MapperClient:
    """Blocking request/reply to the mapper over an open Zenoh session (call from a worker thread)."""

    def __init__(self, session: zenoh.Session, timeout_s: float):
        self._session = session
        self._timeout_s = timeout_s

    def query_raw(self, key: str, params: dict[str, str] | None = None) -> bytes:
        """The first OK reply's payload; raises MapperRejected / MapperFailed / MapperUnavailable."""
        replies = self._session.get(selector(key, params), timeout=self._timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise _rejection(key, reply.err.payload.to_bytes(), self._timeout_s)
        raise MapperUnavailable(f"the mapper did not answer '{key}' within {self._timeout_s:g} s")

    def query(
        self, key: str, model: type[ReplyModel], params: dict[str, str] | None = None
    ) -> tuple[ReplyModel, bytes]:
        """The reply parsed and validated as ``model``, and the raw JSON bytes it came from."""
        raw = self.query_raw(key, params)
        try:
            return model.model_validate_json(raw), raw
        except ValidationError as exc:
            raise MapperContractError(
                f"the mapper's reply to '{key}' is not a valid {model.__name__}: {exc.errors()[:3]}"
            ) from exc

    def query_json(self, key: str, model: type[BaseModel], params: dict[str, str] | None = None) -> bytes:
        """The reply as JSON bytes to pass through, checked against ``model`` by `check_reply`."""
        raw = self.query_raw(key, params)
        check_reply(key, raw, model)
        return raw


FULL_VALIDATION_MAX_BYTES = 65_536
"""Replies up to this size are validated field by field against their model; larger ones (cells
and grids over big regions, megabytes that take pydantic ~100 ms and hold the GIL meanwhile,
stalling every other request) are checked for the contract's ``schema_version`` only: the mapper
builds them from the same models, so what could differ is the contract version."""

_ENVELOPE = b'{"schema_version":%d,' % SCHEMA_VERSION


def check_reply(key: str, raw: bytes, model: type[BaseModel]) -> None:
    """Raise MapperContractError when ``raw`` is not a ``model`` of this contract version."""
    if len(raw) > FULL_VALIDATION_MAX_BYTES:
        if not raw.startswith(_ENVELOPE):
            raise MapperContractError(
                f"the mapper's reply to '{key}' does not start with {_ENVELOPE.decode()}: "
                f"another contract version? ({raw[:60]!r})"
            )
        return
    try:
        model.model_validate_json(raw)
    except ValidationError as exc:
        raise MapperContractError(
            f"the mapper's reply to '{key}' is not a valid {model.__name__}: {exc.errors()[:3]}"
        ) from exc


def _rejection(key: str, payload: bytes, timeout_s: float) -> Exception:
    """The mapper's own error replies are ErrorReply JSON (a rejected query, or with ``internal`` a
    failure of the mapper's); anything else (Zenoh's own "Timeout" reply when the queryable is too
    slow) means the mapper did not answer."""
    try:
        body = json.loads(payload)
    except ValueError:
        body = None
    if isinstance(body, dict) and "error" in body:
        if body.get("internal") is True:
            return MapperFailed(f"the mapper failed to answer '{key}': {body['error']}")
        return MapperRejected(str(body["error"]), body.get("field") or None)
    text = payload.decode("utf-8", "replace")
    return MapperUnavailable(f"the mapper did not answer '{key}' within {timeout_s:g} s ({text})")
