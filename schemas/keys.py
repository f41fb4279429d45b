"""Zenoh key expressions of the fleet, in one place.

Every key lives under ``rollmap/``. Robots publish under ``rollmap/robots/{robot_id}/{kind}``; the
mapper subscribes with one wildcard per kind (``rollmap/robots/*/observation``), so the number of
declared keys stays bounded however many robots join. The mapper answers queries under
``rollmap/map/q/...``, publishes ``rollmap/map/updates`` and acknowledges each robot's committed
observations on ``rollmap/map/ack/{robot_id}``.

Robot ids and run ids are restricted to characters that are plain key-expression chunks (no ``/``,
``*``, ``$``, ``?``, ``#``), so an id can never widen or break a key expression.
"""

from __future__ import annotations

import functools
import re
from typing import Literal, get_args

PREFIX = "rollmap"

ROBOT_ID_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"
"""Robot ids: lower-case, digits, ``_`` and ``-``, 1-32 characters, not starting with a separator."""
RUN_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""Run ids: one key chunk, 1-64 characters."""

_ROBOT_ID_RE = re.compile(ROBOT_ID_PATTERN)
_RUN_ID_RE = re.compile(RUN_ID_PATTERN)
# Matched with ``fullmatch``: Python's ``$`` also matches before a final newline, so ``match`` let
# ``"r1\n"`` through, which pydantic (Rust regex: ``$`` is the end of the text) then refused, and a
# liveliness token under ``rollmap/robots/r1\n/alive`` broke every fleet statistics reply.

RobotKind = Literal["torque", "pose", "observation", "status"]
ROBOT_KINDS: tuple[str, ...] = get_args(RobotKind)

MAP_UPDATES = f"{PREFIX}/map/updates"
Q_META = f"{PREFIX}/map/q/meta"
Q_CELLS = f"{PREFIX}/map/q/cells"
Q_GRID = f"{PREFIX}/map/q/grid"
Q_RUNS = f"{PREFIX}/map/q/runs"
Q_RUN_WILDCARD = f"{PREFIX}/map/q/run/*"
Q_STATS = f"{PREFIX}/map/q/stats"
Q_METRICS = f"{PREFIX}/map/q/metrics"
"""The mapper's metrics registry as Prometheus text (not JSON), passed through by the API's /metrics."""

ALIVE_WILDCARD = f"{PREFIX}/robots/*/alive"
ACK_WILDCARD = f"{PREFIX}/map/ack/*"
"""The mapper's acknowledgements (`ObservationAck`), one key per robot: ``rollmap/map/ack/{robot_id}``."""

_ROBOT_KEY_RE = re.compile(rf"^{PREFIX}/robots/([^/]+)/([^/]+)$")
_RUN_QUERY_RE = re.compile(rf"^{PREFIX}/map/q/run/([^/]+)$")


class KeyExprError(ValueError):
    """A key expression or id that is not part of the contract; the message says which part."""


def valid_robot_id(robot_id: str) -> bool:
    return isinstance(robot_id, str) and _ROBOT_ID_RE.fullmatch(robot_id) is not None


def valid_run_id(run_id: str) -> bool:
    return isinstance(run_id, str) and _RUN_ID_RE.fullmatch(run_id) is not None


def check_robot_id(robot_id: str) -> str:
    if not valid_robot_id(robot_id):
        raise KeyExprError(f"robot id {robot_id!r} does not match {ROBOT_ID_PATTERN}")
    return robot_id


def check_run_id(run_id: str) -> str:
    if not valid_run_id(run_id):
        raise KeyExprError(f"run id {run_id!r} does not match {RUN_ID_PATTERN}")
    return run_id


def robot_key(robot_id: str, kind: str) -> str:
    """``rollmap/robots/{robot_id}/{kind}`` for one robot's stream of one message kind."""
    if kind not in ROBOT_KINDS:
        raise KeyExprError(f"message kind {kind!r} is not one of {ROBOT_KINDS}")
    return f"{PREFIX}/robots/{check_robot_id(robot_id)}/{kind}"


def robot_wildcard(kind: str) -> str:
    """``rollmap/robots/*/{kind}``: every robot's stream of one kind (one subscriber per kind)."""
    if kind not in ROBOT_KINDS:
        raise KeyExprError(f"message kind {kind!r} is not one of {ROBOT_KINDS}")
    return f"{PREFIX}/robots/*/{kind}"


def alive_key(robot_id: str) -> str:
    """The liveliness token a robot declares while its session is up."""
    return f"{PREFIX}/robots/{check_robot_id(robot_id)}/alive"


@functools.lru_cache(maxsize=4096)
def parse_robot_key(key: str) -> tuple[str, str]:
    """Split ``rollmap/robots/{robot_id}/{kind}`` into ``(robot_id, kind)``; ``kind`` may be ``alive``.
    Cached: the mapper parses the same few keys for every sample (a bad key raises and is not kept)."""
    match = _ROBOT_KEY_RE.fullmatch(str(key))
    if match is None:
        raise KeyExprError(f"key {key!r} is not rollmap/robots/{{robot_id}}/{{kind}}")
    robot_id, kind = match.groups()
    check_robot_id(robot_id)
    if kind not in ROBOT_KINDS and kind != "alive":
        raise KeyExprError(f"key {key!r}: kind {kind!r} is not one of {ROBOT_KINDS + ('alive',)}")
    return robot_id, kind


def ack_key(robot_id: str) -> str:
    """Where the mapper acknowledges the observations of ``robot_id`` it has committed."""
    return f"{PREFIX}/map/ack/{check_robot_id(robot_id)}"


def run_query_key(run_id: str) -> str:
    """``rollmap/map/q/run/{run_id}``: the statistics of one run."""
    return f"{PREFIX}/map/q/run/{check_run_id(run_id)}"


def parse_run_query_key(key: str) -> str:
    match = _RUN_QUERY_RE.fullmatch(str(key))
    if match is None:
        raise KeyExprError(f"key {key!r} is not {PREFIX}/map/q/run/{{run_id}}")
    return check_run_id(match.group(1))
