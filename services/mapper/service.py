"""The mapper's Zenoh shell: subscriber FIFO -> one worker applying batches; queryables; updates.

- One plain subscriber on ``rollmap/robots/*/observation``. What it misses (a mapper that was
  down, a link that was cut) the robots' durable outboxes re-send until it is acknowledged, and
  duplicates fall out by seq, so the subscriber needs no history or recovery of its own (see below
  why it is not Zenoh's advanced subscriber). Its samples wait in a Rust-side FIFO
  (`INBOX_SAMPLES`); when that is full Zenoh waits, which pushes back on the robots' BLOCK
  publishers, so nothing is dropped. The worker drains it itself:
  no Python callback runs per sample (a callback thread took the GIL from the worker once per
  sample).
- The worker drains up to ``max_batch`` samples, validates each (every reject is counted by reason
  and never applied), fuses the batch into `MapState` at once (numpy), commits it to SQLite in one
  transaction, and only then makes it visible to queries. What committed batches changed goes out
  at most every `PUBLISH_INTERVAL_S` as one `MapUpdate` (split only past ``MAX_UPDATE_CELLS``) and
  one acknowledgement per robot and run.
- The worker answers the queryables itself, from memory, between batches: queries wait in Zenoh
  FIFOs (`QUERY_INBOX`) until the batch in hand is committed, so a query sees committed batches
  only, and no lock or GIL is fought over per query. With a Python callback per query instead,
  each query's thread had to win the GIL from the busy worker (up to the 5 ms switch interval, more
  than once per query) and then wait on the lock for the rest of the batch: at 10k observations/s
  on a slow 2-core machine one query took 20-40 ms, and the ingest benchmark's publish-to-visible
  latency was 33-60 ms median, 134-284 ms p99; answered by the worker, 17-35 ms and 72-136 ms.
- With each map update the mapper acknowledges, per robot and run, the seq up to which everything
  is stored and the stored intervals above it (`ObservationAck` on ``rollmap/map/ack/{robot_id}``),
  so a gap that never fills blocks nothing; it acknowledges a run again whenever a duplicate of it
  comes (that robot lost the acknowledgement), and repeats the acknowledgements of live robots every
  `ACK_REPEAT_S`, so an outbox that was cut off learns where to resume. An observation refused for
  good whose identity is trustworthy (implausible, yet well formed on its own robot's key) is
  acknowledged like a stored one: a re-send would be refused again, and left unacknowledged it was
  re-sent forever.
- A commit that fails (disk full, file unwritable) is logged as an error, counted, and not
  acknowledged; the in-memory map is reloaded from the database, so it holds only what is stored
  and the robots' outboxes re-send the rest. The next batch tries again. A batch whose fusion
  raises (a fault of the mapper's own: every observation in it passed validation) is handled the
  same way, counted as ``internal_error``: the worker is never stopped by one batch.

Why not Zenoh's advanced subscriber (history from the robots' publication caches, gap detection
and recovery): the outboxes already give all of that, for longer outages than an in-memory cache
holds, and the advanced subscriber cost the mapper's process ~11 us more per sample in Zenoh's own
threads (~31 against ~20 us at a paced 10k/s), CPU that the worker lacks on two shared cores. With
it, the ingest benchmark's publish-to-visible latency at 10k observations/s was 19-22 ms median and
110-134 ms p99 in 5 runs; with the plain subscriber, in the same session and alternating, 11-14 ms
and 60-107 ms in 6. It also needs advanced publishers: it orders samples without a publisher
sequence number by their router timestamp and drops any that is not newer than the last one
delivered (46 of 100 plain robot publishers lost 1-3 of 200 in the ingest benchmark).
"""

from __future__ import annotations

import gc
import logging
import math
import re
import sqlite3
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import zenoh
import zenoh.handlers

from schemas import keys
from schemas.base import WireError
from schemas.fastdecode import FastDecoder
from schemas.map import (
    GRID_LAYER_PATTERN,
    Bbox,
    DriftSettings,
    MAX_ACK_INTERVALS,
    ErrorReply,
    FleetStats,
    ObservationAck,
    RobotIngest,
)
from schemas.robot import TerrainObservation, check_key_robot
from services.mapper.mapstate import BatchResult, MapState, ObservationKey, QueryError
from services.mapper.plausibility import check_plausible
from services.mapper.store import MapStore, StoreError
from services.metrics import REGISTRY, Registry

log = logging.getLogger("rollmap.mapper")

_LAYER_RE = re.compile(GRID_LAYER_PATTERN)
_decode_observation = FastDecoder(TerrainObservation)
"""Observations as attribute-compatible structs, validated as strictly as the pydantic model."""

ACK_REPEAT_S = 1.0
"""Acknowledgements of live robots are published again this often (a cut-off robot missed them)."""
ACK_REPEAT_WINDOW_S = 3600.0
"""Only runs acknowledged within this long (monotonic seconds of this process) are acknowledged
again every `ACK_REPEAT_S` (bounds the repeats per robot); an older one is acknowledged when a
duplicate of it comes. Monotonic, so a wall-clock step cannot stop or flood the repeats."""
INBOX_SAMPLES = 16384
"""Observation samples Zenoh holds for the worker (~20 MB at most; full: Zenoh waits, nothing is lost)."""
QUERY_INBOX = 1024
"""Queries held per queryable until the worker answers them (full: Zenoh waits)."""
IDLE_POLL_S = 0.002
"""How long the worker sleeps when the inbox is empty (bounds the latency it adds to observations
and queries when idle)."""
PUBLISH_INTERVAL_S = 0.05
"""Map updates and acknowledgements go out at most this often, for every batch committed since.
Per batch they cost ~35 us per observation at the small batches a steady load forms (one
`ObservationAck` per robot in the batch, one update message), which left a worker on a slow 2-core
machine short of 10k observations/s; queries see a batch as soon as it is committed regardless."""

BATCH_SIZE_BUCKETS = (1, 10, 30, 100, 300, 1000, 2000)
"""Buckets of ``rollmap_mapper_batch_observations``. A batch has a fixed cost besides its cost per
observation (numpy calls in the fusion, the SQLite transaction): validate, fuse, commit, update and
GC timed in one process on a 2-vCPU Intel Xeon took ~110 us per observation in batches of 10, ~45
in batches of 100 and ~26 in batches of 1000. The histogram tells which regime a mapper is in."""


@dataclass(frozen=True)
class MapperSettings:
    db_path: str
    resolution_m: float = 0.25
    drift_reference_m: float = 200.0
    drift_max_m: float = 1000.0
    max_batch: int = 2000
    tile_size_cells: int = 64

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch (--max-batch) must be at least 1, got {self.max_batch}: "
                             "a worker taking no samples per batch never applies any")


def settle_heap() -> None:
    """Collect the cyclic garbage made since the last call, then take what survived (the map) out of
    the cyclic collector's view. The worker calls this after each batch and every `ACK_REPEAT_S`,
    with automatic collection off: the map is a tree of plain containers without cycles, yet
    automatic full collections over its objects paused the worker for up to ~100 ms (the p99
    latency) and young ones rescanned a batch's observations hundreds of times; together ~15 us per
    observation. Frozen objects are still freed by reference counting when dropped."""
    gc.collect()
    gc.freeze()


MAX_BBOX_COORDINATE_M = 1e9
"""Largest |coordinate| of a query's bbox, metres: far past any map (paths lie within 1e7 m) while
cell indices and box areas stay exact in floating point."""


def parse_bbox(text: str | None) -> Bbox | None:
    """``x0,y0,x1,y1`` in metres (map frame) -> Bbox; a malformed value is a `QueryError` on ``bbox``
    that says which rule it breaks (the API passes it on as a 422)."""
    if text is None:
        return None
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError as exc:
        raise QueryError(f"bbox {text!r} is not four numbers x0,y0,x1,y1", "bbox") from exc
    if len(parts) != 4:
        raise QueryError(f"bbox {text!r} is not four numbers x0,y0,x1,y1", "bbox")
    if not all(math.isfinite(v) for v in parts):
        raise QueryError(f"bbox {text!r} is not four finite numbers x0,y0,x1,y1", "bbox")
    if not all(abs(v) <= MAX_BBOX_COORDINATE_M for v in parts):
        raise QueryError(f"bbox {text!r} has coordinates beyond {MAX_BBOX_COORDINATE_M:g} m", "bbox")
    try:
        return Bbox(x0_m=parts[0], y0_m=parts[1], x1_m=parts[2], y1_m=parts[3])
    except ValueError as exc:
        raise QueryError(f"bbox {text!r}: needs x0 <= x1 and y0 <= y1", "bbox") from exc


class MapperService:
    """Owns the store, the in-memory map and the worker; `start` declares the Zenoh side."""

    def __init__(self, session: zenoh.Session, settings: MapperSettings, registry: Registry = REGISTRY) -> None:
        self.session = session
        self.settings = settings
        self.store = MapStore(settings.db_path)
        drift = DriftSettings(reference_distance_m=settings.drift_reference_m, max_distance_m=settings.drift_max_m)
        self.state: MapState = self.store.load(settings.resolution_m, drift, tile_size_cells=settings.tile_size_cells)
        self._alive_lock = threading.Lock()
        """Guards `alive`, which the liveliness callback thread changes. The map needs no lock: only
        the worker thread reads or changes it, queries included."""
        self.pending = 0
        """Samples taken from the inbox and not yet applied (the batch in hand)."""
        self.alive: set[str] = set()
        self.started_monotonic = time.monotonic()
        self.registry = registry
        self.rejected = registry.counter("rollmap_mapper_rejected_total", "Observations refused, by reason")
        self.applied = registry.counter("rollmap_mapper_applied_total", "Observations applied to the map")
        self.queue_depth = registry.gauge("rollmap_mapper_queue_depth", "Observations taken in, not yet applied")
        self.batch_seconds = registry.histogram("rollmap_mapper_batch_seconds", "Validate+fuse+commit time per batch")
        self.batch_observations = registry.histogram(
            "rollmap_mapper_batch_observations", "Samples per applied batch (small batches cost more per observation)",
            buckets=BATCH_SIZE_BUCKETS)
        self.store_failures = registry.counter("rollmap_mapper_store_failures_total",
                                               "Batches whose SQLite commit failed (not acknowledged)")
        self.not_mapped = registry.counter(
            "rollmap_mapper_not_mapped_total",
            "Applied observations placed in no cell: dead-reckoned beyond the drift limit (in the run statistics)")
        self.store_error: str | None = None
        self._drift = drift
        self._declared: list = []
        self._observations = None
        self._queryables: list[tuple[zenoh.Queryable, Callable[[zenoh.Query], None]]] = []
        """(queryable, answer) pairs; only the worker reads or undeclares them."""
        self._stopping = threading.Event()
        self._worker = threading.Thread(target=self._run_worker, name="mapper-worker", daemon=True)
        self._updates: zenoh.Publisher | None = None
        self._unpublished = BatchResult()
        """Committed batches not yet in a map update or an acknowledgement (worker thread only)."""
        self._next_publish = 0.0
        self._acked_at: dict[tuple[str, str], float] = {}
        """Monotonic time each (robot, run) was last acknowledged for a batch (worker thread only)."""

    # ---- lifecycle -----------------------------------------------------------------------------

    def start(self) -> "MapperService":
        s = self.session
        self._updates = s.declare_publisher(keys.MAP_UPDATES, congestion_control=zenoh.CongestionControl.BLOCK)
        self._observations = s.declare_subscriber(keys.robot_wildcard("observation"),
                                                  zenoh.handlers.FifoChannel(INBOX_SAMPLES))
        self._declared.append(s.liveliness().declare_subscriber(keys.ALIVE_WILDCARD, self._on_alive, history=True))
        handlers = {
            keys.Q_META: lambda q: self.state.meta(),
            keys.Q_CELLS: self._q_cells,
            keys.Q_GRID: self._q_grid,
            keys.Q_RUNS: lambda q: self.state.runs_reply(),
            keys.Q_RUN_WILDCARD: self._q_run,
            keys.Q_STATS: lambda q: self.fleet_stats(),
        }
        answers = {key: self._query_handler(handler) for key, handler in handlers.items()}
        answers[keys.Q_METRICS] = self._q_metrics
        for key, answer in answers.items():
            queryable = s.declare_queryable(key, zenoh.handlers.FifoChannel(QUERY_INBOX), complete=True)
            self._queryables.append((queryable, answer))
        self._worker.start()
        log.info("mapper ready: %d cells, %d observations applied, db %s",
                 self.state.grid.cell_count, self.state.observations_applied, self.settings.db_path)
        return self

    def close(self) -> None:
        """Stop receiving, apply what was received, close the database."""
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared.clear()
        self._stopping.set()
        if self._worker.is_alive():
            self._worker.join(timeout=60)
        if self._updates is not None:
            self._updates.undeclare()
            self._updates = None
        self.store.close()

    # ---- ingest --------------------------------------------------------------------------------

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot_id, _ = keys.parse_robot_key(str(sample.key_expr))
        except keys.KeyExprError:
            return
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(robot_id)
            else:
                self.alive.discard(robot_id)

    def decode(self, key: str, payload: bytes, refused: list[ObservationKey] | None = None
               ) -> TerrainObservation | None:
        """The observation, or None after counting why it was refused. One refused only as
        implausible is well formed and on its own robot's key, so its (robot, run, seq) is
        trustworthy: it goes into ``refused``, to be marked consumed and acknowledged."""
        try:
            try:
                keys.parse_robot_key(key)  # a bad key is refused before its payload is parsed
            except keys.KeyExprError as exc:
                raise WireError("bad_key", str(exc), "key") from exc
            obs = _decode_observation(payload)
            check_key_robot(key, "observation", obs)
            try:
                check_plausible(obs)
            except WireError:
                if refused is not None:
                    refused.append((obs.robot_id, obs.run_id, obs.seq))
                raise
            return obs
        except WireError as exc:
            self.rejected.inc(reason=exc.reason)
            log.warning("rejected observation on %s: %s", key, exc)
            return None

    def _run_worker(self) -> None:
        """Apply batches until `close`, then what is still queued; answer the queries waiting after
        each batch and when idle; acknowledge again every `ACK_REPEAT_S`. Only this thread touches
        the subscriber and the queryables: they cannot be undeclared while another thread reads them."""
        inbox = self._observations
        next_repeat = time.monotonic() + ACK_REPEAT_S
        gc.disable()
        try:
            while True:
                stopping = self._stopping.is_set()
                items = []
                while len(items) < self.settings.max_batch:
                    sample = inbox.try_recv()
                    if sample is None:
                        break
                    items.append((str(sample.key_expr), sample.payload.to_bytes()))
                if items:
                    self.apply_items(items)
                    settle_heap()
                self._answer_queries()
                due = self._unpublished.progress or self._unpublished.acknowledge
                if due and (stopping or time.monotonic() >= self._next_publish):
                    self._publish_committed()
                if time.monotonic() >= next_repeat:
                    self._repeat_acks()
                    settle_heap()
                    next_repeat = time.monotonic() + ACK_REPEAT_S
                if not items:
                    if stopping:
                        return
                    time.sleep(IDLE_POLL_S)
        finally:
            gc.enable()
            inbox.undeclare()
            for queryable, _ in self._queryables:
                queryable.undeclare()

    def apply_items(self, items: list[tuple[str, bytes]]) -> BatchResult:
        """Validate, fuse and commit one batch of ``(key, payload)`` samples; its update and
        acknowledgements join the next `_publish_committed`."""
        t0 = time.perf_counter()
        self.pending = len(items)
        self.queue_depth.set(self.pending)
        refused: list[ObservationKey] = []
        try:
            decoded = [obs for obs in (self.decode(k, p, refused) for k, p in items) if obs is not None]
            result = self._fuse_and_commit(decoded, refused)
        finally:
            self.pending = 0
            self.queue_depth.set(0)
        if result is None:
            return BatchResult()
        self._unpublished.merge(result)
        if result.duplicates:
            self.rejected.inc(result.duplicates, reason="duplicate")
        if result.discarded:
            self.not_mapped.inc(result.discarded)
        if result.label_overflow:
            self.rejected.inc(result.label_overflow, reason="too_many_labels")
        self.applied.inc(len(result.applied))
        self.batch_seconds.observe(time.perf_counter() - t0)
        self.batch_observations.observe(len(items))
        return result

    def _fuse_and_commit(self, observations: list[TerrainObservation], refused: list[ObservationKey]
                         ) -> BatchResult | None:
        """The batch fused into the map and stored (with the ``refused`` seqs marked consumed); None
        when either failed (logged, counted, and the map reloaded from the database, so it holds
        only what is stored)."""
        try:
            result = self.state.apply_batch(observations, time.time(), refused)
        except Exception:
            log.exception("fusing a batch of %d observations failed; not stored, not acknowledged", len(observations))
            self.rejected.inc(len(observations), reason="internal_error")
            self._reload()
            return None
        try:
            self.store.commit(self.state, result)
        except sqlite3.Error as exc:
            self._commit_failed(exc, result)
            return None
        if self.store_error is not None:
            log.error("map database %s writable again; acknowledging resumes", self.settings.db_path)
            self.store_error = None
        return result

    def _publish_committed(self) -> None:
        """One map update and one acknowledgement per robot and run for every batch committed since
        the last call."""
        committed, self._unpublished = self._unpublished, BatchResult()
        for message in self.state.update_payloads(committed, time.time()):
            self._updates.put(message)
        runs = committed.progress | committed.acknowledge
        self._publish_acks(self._ack_messages(runs))
        now = time.monotonic()
        self._acked_at.update(dict.fromkeys(runs, now))
        self._next_publish = now + PUBLISH_INTERVAL_S

    def _commit_failed(self, exc: sqlite3.Error, result: BatchResult) -> None:
        """Forget the uncommitted batch: reload the map from the database; nothing is acknowledged."""
        self.store_failures.inc()
        self.store_error = f"{type(exc).__name__}: {exc}"
        log.error("MAP NOT STORED: commit of %d observations to %s failed (%s); not acknowledged, the robots "
                  "keep them and re-send", len(result.applied), self.settings.db_path, self.store_error)
        self.store.reclaim()
        self._reload()

    def _reload(self) -> None:
        """Replace the in-memory map with the stored one (after a batch that was not stored)."""
        self.state = self.store.load(self.settings.resolution_m, self._drift,
                                     tile_size_cells=self.settings.tile_size_cells)

    def _ack_messages(self, progress_keys) -> list[tuple[str, bytes]]:
        """Per run: ``last_seq`` and the intervals above it, `MAX_ACK_INTERVALS` per message (none
        for a run of which nothing is stored). ``missing`` is counted once per run, not per message:
        it walks every interval, and a run with 20,000 gaps took 458 ms of the worker thread."""
        now = time.time()
        out = []
        for robot, run in sorted(progress_keys):
            prog = self.state.progress[(robot, run)]
            above = [tuple(interval) for interval in prog.above]
            if prog.last_seq < 0 and not above:
                continue
            missing = prog.missing
            for start in range(0, max(1, len(above)), MAX_ACK_INTERVALS):
                out.append((keys.ack_key(robot), ObservationAck(
                    robot_id=robot, run_id=run, acked_seq=prog.last_seq, missing=missing,
                    time_unix_s=now, above=tuple(above[start : start + MAX_ACK_INTERVALS])).to_json_bytes()))
        return out

    def _publish_acks(self, acks: list[tuple[str, bytes]]) -> None:
        for key, body in acks:
            self.session.put(key, body, congestion_control=zenoh.CongestionControl.BLOCK)

    def _repeat_acks(self) -> None:
        """Acknowledge again the runs of live robots acknowledged within `ACK_REPEAT_WINDOW_S` (what
        they missed while cut off); older ones are forgotten here."""
        if self.store_error is not None:
            return
        horizon = time.monotonic() - ACK_REPEAT_WINDOW_S
        self._acked_at = {k: t for k, t in self._acked_at.items() if t >= horizon}
        alive = self._alive_now()
        self._publish_acks(self._ack_messages(k for k in self._acked_at if k[0] in alive))

    def _alive_now(self) -> set[str]:
        with self._alive_lock:
            return set(self.alive)

    # ---- queries -------------------------------------------------------------------------------

    def _answer_queries(self) -> None:
        """Every query waiting; one whose reply cannot be sent is logged, never the worker's end."""
        for queryable, answer in self._queryables:
            while (query := queryable.try_recv()) is not None:
                selector = str(query.selector)
                try:
                    answer(query)
                except Exception:
                    log.exception("could not answer query %s", selector)

    def _query_handler(self, handler):
        def on_query(query: zenoh.Query) -> None:
            with query:
                try:
                    query.reply(query.key_expr, handler(query).to_json_bytes())
                except QueryError as exc:
                    query.reply_err(ErrorReply(error=str(exc), field=exc.field).to_json_bytes())
                except Exception as exc:  # a bad query must never take the mapper down
                    log.exception("query %s failed", query.selector)
                    query.reply_err(ErrorReply(error=f"internal error: {exc}", internal=True).to_json_bytes())
        return on_query

    def _q_metrics(self, query: zenoh.Query) -> None:
        """The mapper's registry as Prometheus text, for the API's ``/metrics`` to pass through."""
        with query:
            query.reply(query.key_expr, self.registry.render())

    @staticmethod
    def _params(query: zenoh.Query) -> dict[str, str]:
        return {k: v for k, v in query.parameters}

    def _q_cells(self, query: zenoh.Query):
        bbox = parse_bbox(self._params(query).get("bbox"))
        if bbox is None:
            raise QueryError("cells needs bbox=x0,y0,x1,y1", "bbox")
        return self.state.cells(bbox)

    def _q_grid(self, query: zenoh.Query):
        params = self._params(query)
        layer = params.get("layer", "cr_mean")
        if not _LAYER_RE.match(layer):
            raise QueryError(f"layer {layer!r} does not match {GRID_LAYER_PATTERN}", "layer")
        return self.state.dense(parse_bbox(params.get("bbox")), layer)

    def _q_run(self, query: zenoh.Query):
        try:
            run_id = keys.parse_run_query_key(str(query.key_expr))
        except keys.KeyExprError as exc:
            raise QueryError(str(exc), "run_id") from exc
        return self.state.run_stats(run_id)

    def fleet_stats(self) -> FleetStats:
        alive = self._alive_now()
        per_robot: defaultdict[str, dict] = defaultdict(
            lambda: {"observations": 0, "last_seq": {}, "missing": {}, "last": None})
        for (robot, run), prog in sorted(self.state.progress.items()):
            entry = per_robot[robot]
            entry["observations"] += prog.observations
            if prog.last_seq >= 0:
                entry["last_seq"][run] = prog.last_seq
            if prog.missing:
                entry["missing"][run] = prog.missing
            if prog.last_applied_unix_s is not None:
                entry["last"] = max(entry["last"] or 0.0, prog.last_applied_unix_s)
        for robot in alive:
            per_robot[robot]  # a live robot with nothing applied yet is listed too
        robots = tuple(
            RobotIngest(robot_id=r, alive=r in alive, observations=e["observations"], last_seq=e["last_seq"],
                        missing=e["missing"], last_applied_unix_s=e["last"])
            for r, e in sorted(per_robot.items())
        )
        rejected = {dict(k).get("reason", ""): int(v) for k, v in self.rejected.values().items()}
        return FleetStats(
            observations_applied=self.state.observations_applied, rejected=rejected,
            queue_depth=self.pending, update_seq=self.state.update_seq,
            cell_count=self.state.grid.cell_count, tile_count=len(self.state.grid.tiles),
            uptime_s=time.monotonic() - self.started_monotonic, robots=robots,
            store_error=self.store_error,
            store_failures=int(sum(self.store_failures.values().values())),
            not_mapped=int(sum(self.not_mapped.values().values())),
        )


def run_mapper(settings: MapperSettings, config: zenoh.Config) -> int:
    """Run until SIGINT/SIGTERM (also while it still waits for the router: 0 then); closes the session
    and the database cleanly. Returns 2 at once when the database cannot be the map (not SQLite,
    another program's or kind's file, a corrupt one, another resolution), the settings are impossible
    or Zenoh cannot open a session with the config."""
    from services.signals import stop_on_signals
    from services.zenoh_config import OpenInterrupted, SessionOpenError, init_zenoh_log, open_session

    stop = stop_on_signals()
    init_zenoh_log("error")
    try:
        session = open_session(config, stop)
    except OpenInterrupted as exc:  # Ctrl-C before any router answered: the map was not even opened
        log.info("mapper %s", exc)
        return 0
    except SessionOpenError as exc:  # a config Zenoh parsed but cannot open (a listen port in use, say)
        log.error("%s", exc)
        return 2
    with session:
        try:
            service = MapperService(session, settings)
        except (StoreError, sqlite3.Error, ValueError) as exc:  # the file or the settings, named: no traceback
            log.error("cannot open the map %s: %s", settings.db_path, exc)
            return 2
        service.start()
        try:
            stop.wait()
        finally:
            log.info("mapper stopping")
            service.close()
    return 0

