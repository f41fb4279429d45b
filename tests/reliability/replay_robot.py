"""A robot stand-in for the fault tests: publishes a seeded drive's observations through the durable
outbox (`services.estimator.outbox.OutboxPublisher`) at a fixed rate, holds the robot's liveliness
token, and after the last one waits until the mapper has acknowledged everything.

    python tests/reliability/replay_robot.py --connect tcp/127.0.0.1:7447 --robot r1 --run run-1 \
        --outbox r1.outbox --count 400 --rate 5 --seed 7

Prints ``sent N`` progress lines and, at the end, one JSON line with ``sent``, ``resent``,
``pending`` (0 when everything was acknowledged) and ``acks``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import zenoh  # noqa: E402

from schemas import keys  # noqa: E402
from services.estimator.outbox import Outbox, OutboxPublisher  # noqa: E402
from services.mapper.synthetic import seeded_drive  # noqa: E402
from services.signals import stop_on_signals  # noqa: E402
from services.zenoh_config import client_config  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--outbox", required=True)
    parser.add_argument("--count", type=int, required=True)
    parser.add_argument("--rate", type=float, default=5.0, help="observations per second")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--row-y", type=float, default=0.0)
    parser.add_argument("--drain-timeout", type=float, default=120.0)
    parser.add_argument("--stay", action="store_true", help="keep running (and the token alive) until SIGINT")
    args = parser.parse_args()
    stop = stop_on_signals()
    observations = seeded_drive(args.robot, args.run, args.count, args.seed, row_y_m=args.row_y)
    outbox = Outbox(args.outbox)
    with zenoh.open(client_config(args.connect)) as session:
        token = session.liveliness().declare_token(keys.alive_key(args.robot))
        sender = OutboxPublisher(session, args.robot, outbox)
        print("robot ready", flush=True)
        t0 = time.monotonic()
        for i, obs in enumerate(observations):
            while not stop.is_set() and time.monotonic() - t0 < i / args.rate:
                time.sleep(0.005)
            if stop.is_set():
                break
            sender.send(obs.run_id, obs.seq, obs.to_json_bytes())
            if (i + 1) % 50 == 0:
                print(f"sent {i + 1}", flush=True)
        deadline = time.monotonic() + args.drain_timeout
        while not stop.is_set() and len(outbox) and time.monotonic() < deadline:
            time.sleep(0.1)
        print(json.dumps({"sent": sender.sent, "resent": sender.resent, "pending": len(outbox),
                          "acks": sender.acks}), flush=True)
        while args.stay and not stop.is_set():
            stop.wait(0.5)
        sender.close()
        token.undeclare()
    outbox.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
