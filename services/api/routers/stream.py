"""``WS /v1/stream``: live map updates and robot poses for the web page (and any other client).

One `StreamHub` per app subscribes once to ``rollmap/map/updates`` and ``rollmap/robots/*/pose``
(bounded declarations however many viewers connect) and fans messages out to every connected
socket's bounded asyncio queue. Poses are coalesced: the hub keeps each robot's latest map-frame
pose and sends them together every `POSE_PERIOD_S`, so a fleet publishing poses at 50 Hz does not
flood a browser. A viewer too slow to keep up loses its queued messages and gets one
``{"type": "resync"}`` instead, telling it to re-read the map over HTTP.

Messages (JSON text frames):
- ``{"type": "hello", "update_seq": n|null, "pose_period_s": p}`` on connect: the mapper's latest
  ``update_seq`` (the last map update the hub saw or, before it has seen one, the mapper's
  ``MapMeta``; null only while the mapper does not answer), so a viewer can tell whether the
  snapshot it loaded over HTTP is older;
- ``{"type": "map_update", "update": <MapUpdate JSON as published by the mapper>}``;
- ``{"type": "poses", "poses": [{"robot_id", "run_id", "x_m", "y_m", "yaw_rad", "speed_mps",
  "distance_since_fix_m"}]}`` (map frame; robots whose map->odom is unknown are left out);
- ``{"type": "resync"}``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading

import anyio.to_thread
import zenoh
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from schemas import keys
from schemas.base import WireError, decode_json
from schemas.map import MapMeta, MapUpdate
from schemas.robot import Pose
from services.api.mapper_client import (MapperClient, MapperContractError, MapperFailed, MapperRejected,
                                        MapperUnavailable)
from services.api.models import map_pose

log = logging.getLogger(__name__)
router = APIRouter(tags=["stream"])

POSE_PERIOD_S = 0.2
QUEUE_MESSAGES = 256


class StreamHub:
    """Zenoh subscriptions shared by every connected socket; callbacks only decode and enqueue."""

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop):
        self._loop = loop
        self._lock = threading.Lock()
        self._queues: set[asyncio.Queue] = set()
        self._poses: dict[str, dict] = {}
        self.update_seq: int | None = None
        self.rejected = 0
        self._declared = [
            session.declare_subscriber(keys.MAP_UPDATES, self._on_update),
            session.declare_subscriber(keys.robot_wildcard("pose"), self._on_pose),
        ]
        self._ticker = loop.create_task(self._send_poses())

    def _on_update(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            update = decode_json(MapUpdate, raw)
        except WireError as exc:
            log.warning("rejected map update: %s", exc)
            self.rejected += 1
            return
        with self._lock:
            self.update_seq = update.update_seq
        text = '{"type":"map_update","update":' + raw.decode() + "}"
        self._loop.call_soon_threadsafe(self._broadcast, text)

    async def current_update_seq(self, mapper: MapperClient) -> int | None:
        """The ``update_seq`` for a hello. Until the hub has seen a map update it asks the mapper
        (after subscribing, so no later update is missed): a hello of null made the first viewer keep
        whatever older snapshot it had loaded."""
        if self.update_seq is None:
            try:
                meta, _ = await anyio.to_thread.run_sync(mapper.query, keys.Q_META, MapMeta)
            except (MapperUnavailable, MapperRejected, MapperFailed, MapperContractError) as exc:
                log.warning("stream hello without update_seq: %s", exc)
                return None
            with self._lock:
                if self.update_seq is None:  # an update that arrived meanwhile is newer
                    self.update_seq = meta.update_seq
        return self.update_seq

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            robot_id, _ = keys.parse_robot_key(str(sample.key_expr))
            pose = decode_json(Pose, sample.payload.to_bytes())
        except (keys.KeyExprError, WireError):
            self.rejected += 1
            return
        placed = map_pose(pose)
        if placed is None or pose.robot_id != robot_id:
            return
        with self._lock:
            self._poses[robot_id] = {
                "robot_id": robot_id, "run_id": pose.run_id, "x_m": placed.x_m, "y_m": placed.y_m,
                "yaw_rad": placed.yaw_rad, "speed_mps": pose.speed_mps,
                "distance_since_fix_m": pose.distance_since_fix_m,
            }

    async def _send_poses(self) -> None:
        while True:
            await asyncio.sleep(POSE_PERIOD_S)
            with self._lock:
                poses, self._poses = list(self._poses.values()), {}
            if poses:
                self._broadcast(json.dumps({"type": "poses", "poses": poses}))

    def _broadcast(self, text: str) -> None:
        for queue in list(self._queues):
            if queue.full():
                while not queue.empty():
                    queue.get_nowait()
                queue.put_nowait('{"type":"resync"}')
            queue.put_nowait(text)

    def attach(self) -> asyncio.Queue:
        queue: asyncio.Queue = asyncio.Queue(maxsize=QUEUE_MESSAGES)
        self._queues.add(queue)
        return queue

    def detach(self, queue: asyncio.Queue) -> None:
        self._queues.discard(queue)

    @property
    def viewers(self) -> int:
        return len(self._queues)

    def close(self) -> None:
        self._ticker.cancel()
        for entity in self._declared:
            entity.undeclare()
        self._declared.clear()


def stream_hub(websocket: WebSocket) -> StreamHub:
    """The app's hub, declared on the API's Zenoh session at the first connection."""
    state = websocket.app.state
    if getattr(state, "stream_hub", None) is None:
        state.stream_hub = StreamHub(state.link.session, asyncio.get_running_loop())
    return state.stream_hub


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket) -> None:
    """Server -> client only; anything the client sends is ignored until it disconnects."""
    await websocket.accept()
    hub = stream_hub(websocket)
    queue = hub.attach()
    receiver = asyncio.ensure_future(websocket.receive())
    getter: asyncio.Future | None = None
    try:
        update_seq = await hub.current_update_seq(websocket.app.state.link.mapper)
        await websocket.send_text(json.dumps({"type": "hello", "update_seq": update_seq,
                                              "pose_period_s": POSE_PERIOD_S}))
        while True:
            getter = asyncio.ensure_future(queue.get())
            done, _ = await asyncio.wait({getter, receiver}, return_when=asyncio.FIRST_COMPLETED)
            if receiver in done:
                if receiver.result()["type"] == "websocket.disconnect":
                    return
                receiver = asyncio.ensure_future(websocket.receive())
            if getter in done:
                await websocket.send_text(getter.result())
            else:
                getter.cancel()
    except WebSocketDisconnect:
        pass
    finally:
        hub.detach(queue)
        for task in (receiver, getter):
            if task is not None and not task.done():
                task.cancel()
