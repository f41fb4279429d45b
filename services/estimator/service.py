"""The estimator (robot) service: a robot's chunks in, its Zenoh publications out.

Two layers, so the numbers can be tested without a network:

- ``RobotRun`` (no I/O): feeds each chunk of current references and encoder counts to the
  streaming ``Estimator``, classifies every completed steady window with the fleet's terrain
  library, and returns the wire messages to send: a ``TorqueBatch`` per chunk (rolling torque),
  a ``Pose`` at ``pose_rate_hz``, a ``TerrainObservation`` per window, a ``RobotStatus`` on change
  and every ``status_period_s``. Each kind has its own sequence number, from 0 for the run.
- ``serve`` (the thin Zenoh shell): declares the robot's liveliness token, puts the messages
  on ``rollmap/robots/{id}/{kind}``, observations through the durable outbox
  (`services.estimator.outbox`: stored before publishing, re-sent until the mapper acknowledges
  them, also after a robot restart), paces a simulated or replayed robot at real time times
  ``time_scale`` (a live source paces itself, and its `Discontinuity` markers make the run
  `RobotRun.resync`), waits (bounded) for the outbox to drain at the end, and stops cleanly when
  asked.

Frames (REP-105): the estimator dead-reckons in the robot's ``{id}/odom`` frame, which starts
at the origin; the configured start pose is the ``map -> {id}/odom`` transform, sent with every
pose and observation so the mapper can place the path in the fleet map.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import zenoh

from schemas import keys
from schemas.base import MAX_SPECTRUM_BINS
from schemas.robot import (
    MAX_OUTLIERS, MapToOdom, ObserverSettings, Pose, RobotGeometry, RobotStatus, TerrainObservation,
    TorqueBatch, WheelStats,
)
from services.estimator.calibration import classifier_window_config
from services.estimator.classify import UNKNOWN, TerrainClassifier
from services.estimator.features import WheelWindowStats, WindowFeatures
from services.estimator.live import Discontinuity, reported
from services.estimator.logio import Chunk, iter_log_chunks
from services.estimator.odometry import P_DISTANCE, P_X, P_Y, P_YAW, dead_reckoning_step
from services.estimator.pipeline import Estimator, log_reader_limits
from services.estimator.profile import WHEELS, RobotProfile
from services.estimator.windows import WindowConfig
from services.estimator.outbox import Outbox, OutboxError, OutboxPublisher
from services.mapper.plausibility import check_plausible
from services.metrics import REGISTRY

log = logging.getLogger(__name__)

MAPPING_WINDOW_S = 2.5
MAPPING_WINDOWS = classifier_window_config(MAPPING_WINDOW_S)
"""The classifier's steady-window thresholds, cut to windows short enough that few straddle a
terrain boundary (each window labels every cell its path crossed)."""
SPECTRUM_MAX_HZ = 50.0
"""The observation carries the pooled PSD up to here (the texture corners are all below 10 Hz)."""


@dataclass(frozen=True)
class RobotConfig:
    """Who the robot is and how it reports; ``start_pose`` is map->odom (x_m, y_m, yaw_rad)."""

    robot_id: str
    run_id: str
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mission: str = ""
    pose_rate_hz: float = 20.0
    status_period_s: float = 2.0

    def __post_init__(self) -> None:
        keys.check_robot_id(self.robot_id)
        keys.check_run_id(self.run_id)
        if not self.pose_rate_hz > 0 or not self.status_period_s > 0:
            raise ValueError("pose_rate_hz and status_period_s must be > 0")


Outgoing = tuple[str, bytes]
"""(message kind, payload): kind is one of ``schemas.keys.ROBOT_KINDS``."""


def wheel_stats(stats: WheelWindowStats) -> WheelStats:
    return WheelStats(
        mean_torque_nm=stats.mean_torque_nm, std_torque_nm=stats.std_torque_nm, q1_nm=stats.q1_nm,
        median_nm=stats.median_nm, q3_nm=stats.q3_nm, whisker_low_nm=stats.whisker_low_nm,
        whisker_high_nm=stats.whisker_high_nm, outliers_nm=tuple(stats.outliers_nm[:MAX_OUTLIERS]),
        cr=stats.cr, cutoff_hz=_finite_or_none(stats.cutoff_hz), eccentricity_nm=stats.eccentricity_nm,
    )


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def observer_settings(profile: RobotProfile) -> ObserverSettings:
    o = profile.observer
    return ObserverSettings(
        sample_period_s=profile.timing.sample_period_s,
        velocity_bandwidth_radps=o.velocity_bandwidth_radps, dob_bandwidth_radps=o.dob_bandwidth_radps,
        rtob_bandwidth_radps=o.rtob_bandwidth_radps, acceleration_bandwidth_radps=o.acceleration_bandwidth_radps,
    )


def robot_geometry(profile: RobotProfile) -> RobotGeometry:
    b = profile.body
    return RobotGeometry(wheel_radius_m=b.wheel_radius_m, track_width_m=b.track_width_m,
                         normal_load_left_n=b.normal_load_left_n, normal_load_right_n=b.normal_load_right_n)


def spectrum_for_wire(freq_hz: np.ndarray, psd: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The pooled PSD up to SPECTRUM_MAX_HZ, at most MAX_SPECTRUM_BINS bins (every k-th if longer)."""
    keep = np.flatnonzero(np.asarray(freq_hz) <= SPECTRUM_MAX_HZ)
    step = max(1, math.ceil(len(keep) / MAX_SPECTRUM_BINS))
    keep = keep[::step]
    return tuple(float(f) for f in freq_hz[keep]), tuple(max(0.0, float(p)) for p in psd[keep])


class RobotRun:
    """One robot's run turned into wire messages, chunk by chunk (pure: no Zenoh, no clock)."""

    def __init__(
        self,
        profile: RobotProfile,
        config: RobotConfig,
        classifier: TerrainClassifier | None,
        *,
        window_config: WindowConfig = MAPPING_WINDOWS,
    ):
        self.profile = profile
        self.config = config
        self.classifier = classifier
        self.window_config = window_config
        self.estimator = Estimator(profile, window_config=window_config)
        self._samples_before = 0
        """Samples fed to the estimators that `resync` replaced."""
        x, y, yaw = config.start_pose
        self.map_to_odom = MapToOdom(child_frame_id=f"{config.robot_id}/odom", x_m=x, y_m=y, yaw_rad=yaw)
        self._observer = observer_settings(profile)
        self._geometry = robot_geometry(profile)
        self._seq = dict.fromkeys(keys.ROBOT_KINDS, 0)
        self._next_pose_s: float | None = None
        self._next_status_s: float | None = None
        self._state: str | None = None
        self.last_time_s = 0.0
        self.distance_m = 0.0
        self.observations_published = 0
        self.windows_rejected = 0
        self.discontinuities = 0

    @property
    def samples_seen(self) -> int:
        return self._samples_before + self.estimator.samples_seen

    def _next_seq(self, kind: str) -> int:
        seq = self._seq[kind]
        self._seq[kind] = seq + 1
        return seq

    def status(self, state: str, detail: str = "") -> Outgoing:
        """A RobotStatus now; also called by the shell for 'starting' and 'finished'."""
        self._state = state
        self._next_status_s = self._advance(None, self.last_time_s, self.config.status_period_s)
        msg = RobotStatus(
            robot_id=self.config.robot_id, run_id=self.config.run_id, seq=self._next_seq("status"),
            time_s=self.last_time_s, state=state, mission=self.config.mission[:200],
            profile_name=self.profile.name[:100], samples_processed=self.samples_seen,
            observations_published=self.observations_published, detail=detail[:500],
        )
        return "status", msg.to_json_bytes()

    def feed(self, time_s: np.ndarray, current_ref_a: np.ndarray, encoder_counts: np.ndarray) -> list[Outgoing]:
        chunk = self.estimator.feed(time_s, current_ref_a, encoder_counts)
        out: list[Outgoing] = []
        if len(chunk) == 0:
            return out
        t_end = float(chunk.time_s[-1])
        self.last_time_s = t_end
        self.distance_m = float(chunk.distance_m[-1])
        torque = TorqueBatch(
            robot_id=self.config.robot_id, run_id=self.config.run_id, seq=self._next_seq("torque"),
            start_time_s=float(chunk.time_s[0]), sample_period_s=self.profile.timing.sample_period_s,
            signal="rolling", torque_nm=chunk.rolling_torque_nm.astype(np.float32),
        )
        out.append(("torque", torque.to_bytes()))
        if self._due(self._next_pose_s, t_end):
            out.append(self._pose(chunk))
            self._next_pose_s = self._advance(self._next_pose_s, t_end, 1.0 / self.config.pose_rate_hz)
        out.extend(self._observations(chunk.windows))
        moving = bool(np.abs(chunk.speed_mps[-1]) > 1e-3 or np.abs(chunk.yaw_rate_radps[-1]) > 1e-3)
        state = "driving" if moving else "idle"
        if state != self._state or self._due(self._next_status_s, t_end):
            out.append(self.status(state))
        return out

    def _due(self, next_s: float | None, now_s: float) -> bool:
        """A schedule point is due within half a sample (chunk ends carry float rounding)."""
        return next_s is None or now_s >= next_s - 0.5 * self.profile.timing.sample_period_s

    @staticmethod
    def _advance(next_s: float | None, now_s: float, period_s: float) -> float:
        """The next point of a fixed-rate schedule, restarted from now if it fell behind."""
        nxt = (now_s if next_s is None else next_s) + period_s
        return nxt if nxt > now_s else now_s + period_s

    def finish(self) -> list[Outgoing]:
        """End of stream: the last open window's observation, if any."""
        return self._observations(self.estimator.finish())

    def resync(self, gap: Discontinuity) -> list[Outgoing]:
        """Carry on after a live input broke continuity (`services.estimator.live`): the open
        window closes at the last good sample, as at the end of a stream, and a new estimator
        starts at the next one. When the encoder counts tell the wheels' travel across the gap,
        its observers start in steady state at the mean speed over the gap (no start-up
        transient in the torques) and the pose and the distance driven move on by that travel
        (eq. (16)-(18) over one step, the first new sample's own increment included); else they
        start at rest and the pose stays where it was. Either way the settling is no steady window
        (the detector needs constant speed), and a warning and a status message say what happened,
        for the first breaks and then every so often (`live.reported`: a link breaking at every row
        must not flood the log or the status key). When the robot's clock went back (a restart),
        the pose and status schedules restart on the new clock: left on the old one they would stay
        silent until the new one caught up."""
        out = self.finish()
        pose = self.estimator.odometry.state.copy()
        increment = (0.0, 0.0)
        if gap.travel_counts is not None:
            # the mean speed over the gap as counts per sample period (a travel implies after > before)
            per_sample = self.profile.timing.sample_period_s / (gap.after_s - gap.before_s)
            increment = tuple(counts * per_sample for counts in gap.travel_counts)
            radius_m = self.profile.body.wheel_radius_m
            left_m, right_m = (radius_m * (counts - round(inc)) * self.profile.wheel_rad_per_count(wheel)
                               for counts, inc, wheel in zip(gap.travel_counts, increment, WHEELS))
            dead_reckoning_step(pose, left_m, right_m, self.profile.body.track_width_m)
        self._samples_before += self.estimator.samples_seen
        self.estimator = Estimator(self.profile, window_config=self.window_config,
                                   start_pose=(float(pose[P_X]), float(pose[P_Y]), float(pose[P_YAW])),
                                   start_distance_m=float(pose[P_DISTANCE]), start_increment_counts=increment)
        self.distance_m = float(pose[P_DISTANCE])
        self.discontinuities += 1
        if reported(self.discontinuities):
            log.warning("live input discontinuity (%d so far): %s; the estimator restarts at the next sample",
                        self.discontinuities, gap.describe())
            out.append(self.status(self._state or "driving",
                                   f"input discontinuity ({self.discontinuities} so far): {gap.describe()}"))
        if not gap.after_s > gap.before_s:
            self._next_pose_s = None
            self._next_status_s = gap.after_s + self.config.status_period_s
        return out

    def _pose(self, chunk) -> Outgoing:
        rid = self.config.robot_id
        msg = Pose(
            robot_id=rid, run_id=self.config.run_id, seq=self._next_seq("pose"), time_s=float(chunk.time_s[-1]),
            frame_id=f"{rid}/odom", child_frame_id=f"{rid}/base_link",
            x_m=float(chunk.x_m[-1]), y_m=float(chunk.y_m[-1]),
            yaw_rad=float(math.atan2(math.sin(chunk.yaw_rad[-1]), math.cos(chunk.yaw_rad[-1]))),
            speed_mps=float(chunk.speed_mps[-1]), yaw_rate_radps=float(chunk.yaw_rate_radps[-1]),
            distance_since_fix_m=float(chunk.distance_m[-1]), map_to_odom=self.map_to_odom,
        )
        return "pose", msg.to_json_bytes()

    def _observations(self, windows: list[WindowFeatures]) -> list[Outgoing]:
        out = []
        for window in windows:
            obs = self.observation(window)
            if obs is not None:
                out.append(("observation", obs.to_json_bytes()))
        return out

    def observation(self, window: WindowFeatures) -> TerrainObservation | None:
        """The wire observation of one window, or None (counted) if its figures are not physical: the
        schema's bounds and the mapper's own plausibility check (`check_plausible`, e.g. braking
        downhill gives a C_r below its -0.2), so no seq is spent on an observation the mapper refuses."""
        if self.classifier is None:
            label, probabilities, method = UNKNOWN, {UNKNOWN: 1.0}, "none"
        else:
            result = self.classifier.classify([window])[0]
            total = sum(result.probabilities.values())
            label, method = result.label, result.method
            probabilities = {k: v / total for k, v in result.probabilities.items()}
        freq, psd = spectrum_for_wire(window.spectrum_freq_hz, window.spectrum_psd)
        try:
            obs = TerrainObservation(
                robot_id=self.config.robot_id, run_id=self.config.run_id, seq=self._seq["observation"],
                t_start_s=window.t_start_s, t_end_s=window.t_end_s, frame_id=f"{self.config.robot_id}/odom",
                path_odom_m=((window.start_pose[0], window.start_pose[1]), (window.end_pose[0], window.end_pose[1])),
                map_to_odom=self.map_to_odom, distance_since_fix_m=self.distance_m,
                distance_m=window.distance_m, speed_mps=window.speed_mps,
                left=wheel_stats(window.left), right=wheel_stats(window.right), cr=window.cr,
                cutoff_hz=_finite_or_none(window.cutoff_hz), label=label, probabilities=probabilities,
                classifier_method=method, observer=self._observer, geometry=self._geometry,
                spectrum_freq_hz=freq, spectrum_psd=psd,
            )
            check_plausible(obs)
        except ValueError as exc:  # a WireError of check_plausible is one too
            self.windows_rejected += 1
            log.warning("window %.2f-%.2f s not published: %s", window.t_start_s, window.t_end_s, exc)
            return None
        self._next_seq("observation")
        self.observations_published += 1
        return obs


def sim_chunks(twin, chunk_samples: int) -> Iterator[Chunk]:
    """A digital twin stepped ``chunk_samples`` at a time until its mission ends."""
    while not twin.done:
        robot_log, _ = twin.step(chunk_samples)
        yield robot_log.time_s, robot_log.current_ref_a, robot_log.encoder_counts


def replay_chunks(path, chunk_samples: int, profile: RobotProfile) -> Iterator[Chunk]:
    """A recorded robot log (CSV or .rmlog) read chunk by chunk, checked against the estimator's
    input limits, so that a bad row is an error naming its file and line."""
    for part in iter_log_chunks(path, chunk_samples, **log_reader_limits(profile)):
        yield part.time_s, part.current_ref_a, part.encoder_counts


class Pacer:
    """Sleeps so robot time advances at ``time_scale`` times wall time (<= 0: no pacing)."""

    def __init__(self, time_scale: float, stop: threading.Event):
        self.time_scale = time_scale
        self._stop = stop
        self._origin: tuple[float, float] | None = None

    def wait_until(self, robot_time_s: float) -> None:
        if self.time_scale <= 0:
            return
        now = time.monotonic()
        if self._origin is None:
            self._origin = (now, robot_time_s)
            return
        due = self._origin[0] + (robot_time_s - self._origin[1]) / self.time_scale
        if due > now:
            self._stop.wait(due - now)


DRAIN_TIMEOUT_S = 30.0
"""How long a robot waits at the end of its run for the mapper to acknowledge its outbox."""

SAMPLES = REGISTRY.counter("rollmap_robot_samples_processed_total", "Samples fed to the estimator")
WINDOWS_REJECTED = REGISTRY.counter("rollmap_robot_windows_rejected_total",
                                    "Steady windows not published because their figures were not physical")
DISCONTINUITIES = REGISTRY.counter("rollmap_robot_input_discontinuities_total",
                                   "Breaks in a live input's continuity the estimator restarted after, by reason")
MESSAGES = REGISTRY.counter("rollmap_robot_messages_published_total", "Messages handed to Zenoh, by kind")
ROBOT_TIME = REGISTRY.gauge("rollmap_robot_time_seconds", "Robot clock at the end of the last chunk, seconds")
REALTIME_FACTOR = REGISTRY.gauge("rollmap_robot_realtime_factor",
                                 "Robot seconds processed per wall second since the first chunk")


class RunMetrics:
    """Moves a `RobotRun`'s figures into `services.metrics.REGISTRY` after each chunk."""

    def __init__(self, run: RobotRun) -> None:
        self.run = run
        self.robot_id = run.config.robot_id
        self._origin: tuple[float, float] | None = None  # (wall monotonic s, robot s) at the first chunk
        self._rejected = 0

    def chunk(self, time_s: np.ndarray) -> None:
        if not len(time_s):
            return
        SAMPLES.inc(len(time_s), robot_id=self.robot_id)
        ROBOT_TIME.set(float(time_s[-1]), robot_id=self.robot_id)
        now = time.monotonic()
        if self._origin is None:
            self._origin = (now, float(time_s[0]))
        elif now > self._origin[0]:
            REALTIME_FACTOR.set((float(time_s[-1]) - self._origin[1]) / (now - self._origin[0]),
                                robot_id=self.robot_id)
        if self.run.windows_rejected > self._rejected:
            WINDOWS_REJECTED.inc(self.run.windows_rejected - self._rejected, robot_id=self.robot_id)
            self._rejected = self.run.windows_rejected


def serve(
    session: zenoh.Session,
    run: RobotRun,
    chunks: Iterable[Chunk | Discontinuity],
    *,
    outbox: Outbox,
    time_scale: float = 1.0,
    stop: threading.Event | None = None,
    abort: threading.Event | None = None,
    drain_timeout_s: float = DRAIN_TIMEOUT_S,
) -> dict[str, int]:
    """Publish a whole run (until the chunks end or ``stop`` is set); returns message counts.

    Observations go through ``outbox`` (stored before they are published, re-sent until the mapper
    acknowledges them); at the end the robot waits up to ``drain_timeout_s`` (or until ``abort``)
    for those acknowledgements, and what stays unacknowledged is kept in the outbox for the next
    start. A live source's `Discontinuity` markers among the chunks make the run `RobotRun.resync`.
    """
    stop = stop or threading.Event()
    rid = run.config.robot_id
    block = zenoh.CongestionControl.BLOCK
    earlier = outbox.pending_runs()
    if earlier:
        log.warning("outbox %s holds unacknowledged observations of earlier runs, re-sending them: %s",
                    outbox.path, _pending_text(earlier))
    acked = outbox.acked_seq(run.config.run_id)
    if acked >= 0:
        log.warning("run %s was already acknowledged up to seq %d: those seqs are not sent again",
                    run.config.run_id, acked)
    sender = OutboxPublisher(session, rid, outbox)
    publishers = {
        "torque": session.declare_publisher(keys.robot_key(rid, "torque")),
        "pose": session.declare_publisher(keys.robot_key(rid, "pose")),
        "status": session.declare_publisher(keys.robot_key(rid, "status"), congestion_control=block),
    }
    counts = dict.fromkeys(keys.ROBOT_KINDS, 0)
    metrics = RunMetrics(run)

    def send(messages: list[Outgoing]) -> None:
        for kind, payload in messages:
            if kind == "observation":  # the outbox key is read from the payload the mapper dedups on
                sender.send(run.config.run_id, json.loads(payload)["seq"], payload)
            else:
                publishers[kind].put(payload)
            counts[kind] += 1
            MESSAGES.inc(kind=kind, robot_id=rid)

    token = session.liveliness().declare_token(keys.alive_key(rid))
    pacer = Pacer(time_scale, stop)
    try:
        try:
            send([run.status("starting")])
            for chunk in chunks:
                if stop.is_set():
                    break
                if isinstance(chunk, Discontinuity):
                    DISCONTINUITIES.inc(reason=chunk.reason, robot_id=rid)
                    send(run.resync(chunk))
                    continue
                time_s, current_ref_a, encoder_counts = chunk
                send(run.feed(time_s, current_ref_a, encoder_counts))
                metrics.chunk(time_s)
                if len(time_s):
                    pacer.wait_until(float(time_s[-1]))
            send(run.finish())
        except (ValueError, OutboxError) as exc:  # a bad log or chunk, an unwritable outbox: say so on the status key
            send([run.status("error", str(exc))])
            raise
        detail = "stopped" if stop.is_set() else "mission complete"
        send([run.status("finished", detail)])
        pending = sender.drain(drain_timeout_s, abort)
        log.info("run %s finished (%s): %s, %d windows rejected; observations sent %d, re-sent %d, "
                 "%d pending, %d dropped (outbox full)", run.config.run_id, detail, counts, run.windows_rejected,
                 sender.sent, sender.resent, pending, outbox.dropped)
    finally:
        token.undeclare()
        for publisher in publishers.values():
            publisher.undeclare()
        sender.close()
    left = outbox.pending_runs()
    if left:
        log.warning("not acknowledged by the mapper, kept in %s for the next start: %s", outbox.path,
                    _pending_text(left))
    return {**counts, "resent": sender.resent, "pending": sum(n for n, _, _ in left.values())}


def _pending_text(runs: dict[str, tuple[int, int, int]]) -> str:
    return ", ".join(f"run {run}: {n} (seq {first}..{last})" for run, (n, first, last) in runs.items())
