"""The API's view of the robots: who is online (liveliness) and what each last said.

``FleetRegistry`` is plain state fed with events and read with an explicit clock, so the
debounce rule is testable without Zenoh. ``FleetWatcher`` is the thin Zenoh shell: one wildcard
subscriber per message kind (bounded declarations, whatever the fleet size) whose callbacks only
decode and hand the message to the registry.

Debounce: a robot is reported offline only after its token has been gone for
``offline_debounce_s``; a token that comes back within that time never makes it flicker.

The API's own link: when it drops (a router restart), Zenoh delivers a DELETE for every liveliness
token and PUTs them again once the API and the robots are back on a router, which took 3 s and more
after a 1.2 s restart, past the debounce. So the watcher also follows the API's transports to
routers: while it has none, the robots keep what they were when the link went (the API cannot see
them, which ``router_connected`` says), and a token that went with the link counts as gone only from
the link's return, when the robots reconnect too (within a retry period, 0.5 s, of the router;
`services.zenoh_config.RECONNECT_RETRY`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import zenoh
from schemas import keys
from schemas.base import WireError, decode_json
from schemas.robot import Pose, RobotStatus, TerrainObservation, check_key_robot

log = logging.getLogger(__name__)


@dataclass
class RobotRecord:
    """What the API knows about one robot; times are ``time.monotonic()`` seconds."""

    robot_id: str
    token_alive: bool = False
    gone_since_s: float | None = None
    """When its token went, or the API's link came back if it went with the link."""
    first_seen_s: float | None = None
    last_seen_s: float | None = None
    pose: Pose | None = None
    status: RobotStatus | None = None
    observation: TerrainObservation | None = None
    observations: int = 0


@dataclass
class FleetRegistry:
    """Thread-safe map robot id -> RobotRecord with the offline debounce rule."""

    offline_debounce_s: float
    _robots: dict[str, RobotRecord] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    rejected: int = 0
    _link_down_since_s: float | None = None
    """Since when the API has had no router (None: it has one, as when its session opened)."""
    _routers: set[str] = field(default_factory=set)
    """The routers the API's session has a transport to (their Zenoh ids)."""

    def _record(self, robot_id: str, now_s: float) -> RobotRecord:
        rec = self._robots.get(robot_id)
        if rec is None:
            rec = self._robots[robot_id] = RobotRecord(robot_id, first_seen_s=now_s)
        rec.last_seen_s = now_s
        return rec

    def token_put(self, robot_id: str, now_s: float) -> None:
        with self._lock:
            rec = self._record(robot_id, now_s)
            rec.token_alive = True
            rec.gone_since_s = None

    def token_delete(self, robot_id: str, now_s: float) -> None:
        with self._lock:
            rec = self._robots.get(robot_id)
            if rec is not None and rec.token_alive:
                rec.token_alive = False
                rec.gone_since_s = now_s

    def pose(self, pose: Pose, now_s: float) -> None:
        with self._lock:
            self._record(pose.robot_id, now_s).pose = pose

    def status(self, status: RobotStatus, now_s: float) -> None:
        with self._lock:
            self._record(status.robot_id, now_s).status = status

    def observation(self, obs: TerrainObservation, now_s: float) -> None:
        with self._lock:
            rec = self._record(obs.robot_id, now_s)
            rec.observation = obs
            rec.observations += 1

    def count_reject(self) -> None:
        with self._lock:
            self.rejected += 1

    def router_transport(self, router_zid: str, opened: bool, now_s: float) -> None:
        """A transport of the API's own session to a router opened or closed: the link is down from
        the close of the last one to the opening of the next."""
        with self._lock:
            if opened:
                self._routers.add(router_zid)
                if self._link_down_since_s is not None:
                    for rec in self._robots.values():  # gone with the link: counted from its return
                        if self._went_with_link(rec):
                            rec.gone_since_s = max(rec.gone_since_s, now_s)
                    self._link_down_since_s = None
            else:
                self._routers.discard(router_zid)
                if not self._routers and self._link_down_since_s is None:
                    self._link_down_since_s = now_s

    @property
    def router_connected(self) -> bool:
        return self._link_down_since_s is None

    def _went_with_link(self, rec: RobotRecord) -> bool:
        """Its token is away, and went while the API had no router or was still within its debounce
        when the link dropped (Zenoh may report the deletion just before the transport's close)."""
        down_s = self._link_down_since_s
        return (not rec.token_alive and rec.gone_since_s is not None and down_s is not None
                and rec.gone_since_s >= down_s - self.offline_debounce_s)

    def is_online(self, rec: RobotRecord, now_s: float) -> bool:
        """Its token is there, or went less than ``offline_debounce_s`` ago, not counting the time the
        API had no router: one that went with the link holds through the outage (what it was when the
        link dropped), and its time gone starts again at the link's return (`router_transport`), when
        the robots reconnect too. A second outage before then holds it again."""
        if rec.token_alive or self._went_with_link(rec):
            return True
        return rec.gone_since_s is not None and now_s - rec.gone_since_s < self.offline_debounce_s

    def snapshot(self, now_s: float) -> list[tuple[RobotRecord, bool]]:
        """Copies of every record with its online flag, sorted by robot id."""
        with self._lock:
            return [
                (RobotRecord(**vars(rec)), self.is_online(rec, now_s))
                for _, rec in sorted(self._robots.items())
            ]

    def get(self, robot_id: str, now_s: float) -> tuple[RobotRecord, bool] | None:
        with self._lock:
            rec = self._robots.get(robot_id)
            return None if rec is None else (RobotRecord(**vars(rec)), self.is_online(rec, now_s))


class FleetWatcher:
    """Declares the fleet subscriptions on a session and feeds a FleetRegistry."""

    def __init__(self, session: zenoh.Session, registry: FleetRegistry,
                 clock: Callable[[], float] = time.monotonic):
        self.registry = registry
        self._clock = clock
        self._declared = [
            session.liveliness().declare_subscriber(
                keys.ALIVE_WILDCARD, self._on_token, history=True
            ),
            session.declare_subscriber(keys.robot_wildcard("pose"), self._on_pose),
            session.declare_subscriber(keys.robot_wildcard("status"), self._on_status),
            session.declare_subscriber(keys.robot_wildcard("observation"), self._on_observation),
        ]
        self._transports = session.info.declare_transport_events_listener(self._on_transport, history=True)

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        if event.transport.whatami == zenoh.WhatAmI.ROUTER:
            self.registry.router_transport(str(event.transport.zid), event.kind == zenoh.SampleKind.PUT,
                                           self._clock())

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            robot_id, _ = keys.parse_robot_key(str(sample.key_expr))
        except keys.KeyExprError:
            self.registry.count_reject()
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.registry.token_put(robot_id, self._clock())
        else:
            self.registry.token_delete(robot_id, self._clock())

    def _decode(self, sample: zenoh.Sample, model, kind: str):
        try:
            msg = decode_json(model, sample.payload.to_bytes())
            check_key_robot(str(sample.key_expr), kind, msg)
        except WireError as exc:
            log.warning("rejected %s on %s: %s", model.__name__, sample.key_expr, exc)
            self.registry.count_reject()
            return None
        return msg

    def _on_pose(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Pose, "pose")
        if msg is not None:
            self.registry.pose(msg, self._clock())

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, RobotStatus, "status")
        if msg is not None:
            self.registry.status(msg, self._clock())

    def _on_observation(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, TerrainObservation, "observation")
        if msg is not None:
            self.registry.observation(msg, self._clock())

    def close(self) -> None:
        self._transports.undeclare()
        for entity in self._declared:
            entity.undeclare()
        self._declared.clear()
