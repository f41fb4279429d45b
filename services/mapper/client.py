"""The robot and client side of the mapper's contract over Zenoh.

- `observation_publisher`: how a robot should publish observations: reliable, with
  ``CongestionControl.BLOCK`` (a congested link slows the robot's sender thread, never drops a
  sample). What a mapper misses while it is down or cut off, the robot's outbox re-sends
  (`services.estimator.outbox`); the mapper drops what it already applied, by seq.
- `query_json`: one query to a mapper queryable, the reply's JSON body and whether it was an error.
"""

from __future__ import annotations

import json

import zenoh

from schemas import keys

def observation_publisher(session: zenoh.Session, robot_id: str) -> zenoh.Publisher:
    """The publisher a robot puts `TerrainObservation.to_json_bytes()` on."""
    return session.declare_publisher(keys.robot_key(robot_id, "observation"),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


def query_json(session: zenoh.Session, selector: str, timeout_s: float = 5.0) -> tuple[bool, dict]:
    """``(ok, body)`` of the first reply to ``selector``; raises TimeoutError when nobody answers."""
    for reply in session.get(selector, timeout=timeout_s):
        sample = reply.ok if reply.ok is not None else reply.err
        return reply.ok is not None, json.loads(sample.payload.to_bytes())
    raise TimeoutError(f"no reply to {selector!r} within {timeout_s} s")
