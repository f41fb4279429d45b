"""The whole fused map in memory: grid, per-robot progress, run statistics; and the query answers.

`MapState.apply_batch` is the one place observations enter the map. It is idempotent by
``(robot_id, run_id, seq)``: each run keeps the exact set of seqs it applied (`Progress`: every seq
up to ``last_seq`` plus a few intervals above it), so a seq applied before is a duplicate and changes
nothing, while one that arrives late (recovered from a robot's cache or re-sent from its outbox after
a later one got through) is still applied. The mapper acknowledges ``last_seq`` (every seq up to it
is in the map) and the intervals above it, so a robot can forget whatever is stored whatever gaps
remain. A seq the mapper refused for good (implausible, too many labels) is marked consumed like an
applied one, so it never blocks the acknowledgements after it. It returns exactly what changed,
which `services.mapper.store` writes in one transaction. No disk or network here.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import msgspec
import numpy as np

from schemas.base import MAX_LABELS, SCHEMA_VERSION, SEQ_MAX
from schemas.map import (
    MAX_GRID_CELLS,
    MAX_REPLY_CELLS,
    MAX_ROBOTS_PER_CELL,
    MAX_UPDATE_CELLS,
    Bbox,
    Cell,
    CellsReply,
    DriftSettings,
    GridReply,
    MapMeta,
    RunsReply,
    RunStats,
)
from schemas.robot import TerrainObservation, odom_to_map
from services.mapper.grid import UNKNOWN, CellIndex, CellState, TerrainGrid, drift_weights, rasterise_paths
from services.mapper.runstats import SPEED_BIN_MPS, GroupAccumulator, RunAccumulator, speed_bin

_SEQ_END = SEQ_MAX + 1
"""Above every valid seq: the upper end for interval searches."""

GroupKey = tuple[str, str, int]
"""(run_id, label, speed bin)."""


@dataclass
class Progress:
    """What has been applied of one robot's run.

    ``last_seq``: every seq from 0 to it is applied (-1: not seq 0 yet). ``above``: sorted, disjoint,
    non-adjacent closed intervals ``[lo, hi]`` of seqs applied beyond ``last_seq + 1`` (a gap
    waits for its re-send); they fold into ``last_seq`` when the gap fills.
    """

    last_seq: int = -1
    observations: int = 0
    last_applied_unix_s: float | None = None
    above: list[list[int]] = field(default_factory=list)

    def contains(self, seq: int) -> bool:
        if seq <= self.last_seq:
            return True
        i = bisect.bisect_right(self.above, [seq, _SEQ_END]) - 1
        return i >= 0 and self.above[i][0] <= seq <= self.above[i][1]

    def add(self, seq: int) -> None:
        """Mark ``seq`` applied (it must not be yet)."""
        if seq == self.last_seq + 1:
            self.last_seq = seq
            if self.above and self.above[0][0] == seq + 1:
                self.last_seq = self.above.pop(0)[1]
            return
        i = bisect.bisect_left(self.above, [seq, seq])
        joins_left = i > 0 and self.above[i - 1][1] == seq - 1
        joins_right = i < len(self.above) and self.above[i][0] == seq + 1
        if joins_left and joins_right:
            self.above[i - 1][1] = self.above.pop(i)[1]
        elif joins_left:
            self.above[i - 1][1] = seq
        elif joins_right:
            self.above[i][0] = seq
        else:
            self.above.insert(i, [seq, seq])

    @property
    def missing(self) -> int:
        """Seqs below the highest applied one that are not applied (waiting for a re-send)."""
        if not self.above:
            return 0
        covered = sum(hi - lo + 1 for lo, hi in self.above)
        return self.above[-1][1] - self.last_seq - covered


ObservationKey = tuple[str, str, int]
"""(robot_id, run_id, seq)."""


@dataclass
class BatchResult:
    """What one batch changed. ``applied``: the observations that entered the map's run statistics
    (and, all but the ``discarded`` ones, its cells). ``discarded``: applied ones dead-reckoned beyond
    the drift limit, so placed in no cell. ``label_overflow``: observations refused because their
    labels would take the map past `MAX_LABELS` terrains; like the applied ones they are marked in
    ``progress`` and acknowledged, because re-sending cannot make them fit (so are the ``refused``
    keys `MapState.apply_batch` is given). ``labels_grew``: the map's label list has new entries, to
    be stored. ``progress``: runs whose progress changed (stored, then acknowledged);
    ``acknowledge``: runs a duplicate came for, acknowledged though nothing changed: a duplicate is a
    robot still holding what is stored, whose acknowledgement was lost (perhaps long ago)."""

    applied: list[ObservationKey] = field(default_factory=list)
    duplicates: int = 0
    discarded: int = 0
    label_overflow: int = 0
    labels_grew: bool = False
    cells: set[CellIndex] = field(default_factory=set)
    groups: set[GroupKey] = field(default_factory=set)
    runs: set[str] = field(default_factory=set)
    progress: set[tuple[str, str]] = field(default_factory=set)
    acknowledge: set[tuple[str, str]] = field(default_factory=set)

    def merge(self, other: "BatchResult") -> None:
        """Fold a later batch into this one (the mapper publishes several batches as one update)."""
        self.applied += other.applied
        self.duplicates += other.duplicates
        self.discarded += other.discarded
        self.label_overflow += other.label_overflow
        self.labels_grew |= other.labels_grew
        self.cells |= other.cells
        self.groups |= other.groups
        self.runs |= other.runs
        self.progress |= other.progress
        self.acknowledge |= other.acknowledge


class QueryError(ValueError):
    """A query the map cannot answer as asked; ``field`` names the parameter."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


_NO_EVIDENCE: Mapping[str, float] = MappingProxyType({})


def class_evidence(obs: TerrainObservation) -> Mapping[str, float]:
    """The class probabilities an observation adds to its cells' Dirichlet evidence: none for a window
    labelled ``unknown`` (a surface the robot's library does not hold, or a robot without a
    classifier), and never any mass on ``unknown`` itself, which is no terrain. Otherwise two such
    windows turned a cell that a grass window had labelled into ``unknown``; they still add their C_r,
    count and robot."""
    probabilities = obs.probabilities
    if obs.label == UNKNOWN:
        return _NO_EVIDENCE
    if UNKNOWN in probabilities:
        return {label: p for label, p in probabilities.items() if label != UNKNOWN}
    return probabilities


def map_frame_paths(observations: Sequence[TerrainObservation]) -> tuple[np.ndarray, np.ndarray]:
    """Every observation's path moved into ``map`` by its own `map_to_odom`: the points (n, 2) one path
    after the other, and the index of the observation each point belongs to."""
    counts = np.array([len(o.path_odom_m) for o in observations], dtype=np.int64)
    owner = np.repeat(np.arange(len(observations), dtype=np.int64), counts)
    points = np.array([p for o in observations for p in o.path_odom_m], dtype=np.float64).reshape(-1, 2)
    tf = np.array([(math.cos(o.map_to_odom.yaw_rad), math.sin(o.map_to_odom.yaw_rad), o.map_to_odom.x_m,
                    o.map_to_odom.y_m) for o in observations], dtype=np.float64)[owner]
    return odom_to_map(points, tf[:, 0], tf[:, 1], tf[:, 2], tf[:, 3]), owner


class MapState:
    def __init__(self, grid: TerrainGrid, drift: DriftSettings) -> None:
        self.grid = grid
        self.drift = drift
        self.progress: dict[tuple[str, str], Progress] = {}
        self.groups: dict[GroupKey, GroupAccumulator] = {}
        self.runs: dict[str, RunAccumulator] = {}
        self.observations_applied = 0
        self.update_seq = 0

    def apply_batch(self, observations: Sequence[TerrainObservation], now_unix_s: float,
                    refused: Sequence[ObservationKey] = ()) -> BatchResult:
        """Fuse each new observation; duplicates (by robot, run, seq) are skipped and counted.
        ``refused``: observations the mapper refused for good whose identity is trustworthy (well
        formed, sent on their own robot's key): their seqs are marked consumed, not applied, so they
        are acknowledged (a re-send would be refused again) and never block the seqs after them.

        Progress goes observation by observation; run statistics group by group, in batch order (the
        same sums as one by one); the map itself is updated for the whole batch at once
        (`TerrainGrid.fuse`)."""
        result = BatchResult()
        accepted: list[tuple[TerrainObservation, Progress]] = []
        for obs in observations:
            prog = self._consume(result, (obs.robot_id, obs.run_id), obs.seq)
            if prog is None:
                result.duplicates += 1
                continue
            prog.last_applied_unix_s = now_unix_s
            accepted.append((obs, prog))
        for robot_id, run_id, seq in refused:
            self._consume(result, (robot_id, run_id), seq)
        if not accepted:
            return result
        weights = drift_weights(np.array([obs.distance_since_fix_m for obs, _ in accepted]),
                                self.drift.reference_distance_m, self.drift.max_distance_m)
        known = self.grid.labels
        taken: dict[str, None] = {}  # labels new to the map that this batch's fused observations bring
        fresh: list[TerrainObservation] = []
        fused: list[tuple[TerrainObservation, float, Mapping[str, float]]] = []
        for (obs, prog), weight in zip(accepted, weights.tolist()):
            evidence = class_evidence(obs) if weight > 0 else _NO_EVIDENCE
            if not evidence.keys() <= known.keys():  # the common case, every label known, in C
                new = [label for label in evidence if label not in known and label not in taken]
                if len(known) + len(taken) + len(new) > MAX_LABELS:
                    result.label_overflow += 1
                    continue
                taken.update(dict.fromkeys(new))
            prog.observations += 1
            fresh.append(obs)
            if weight > 0:
                fused.append((obs, weight, evidence))
        result.applied = [(obs.robot_id, obs.run_id, obs.seq) for obs in fresh]
        by_group: dict[GroupKey, list[TerrainObservation]] = {}
        by_run: dict[str, list[TerrainObservation]] = {}
        for obs in fresh:
            by_group.setdefault((obs.run_id, obs.label, speed_bin(obs.speed_mps)), []).append(obs)
            by_run.setdefault(obs.run_id, []).append(obs)
        for gkey, members in by_group.items():
            group = self.groups.get(gkey)
            if group is None:
                group = self.groups[gkey] = GroupAccumulator(label=gkey[1], bin=gkey[2])
            group.add_many(members)
        for run_id, members in by_run.items():
            run = self.runs.get(run_id)
            if run is None:
                run = self.runs[run_id] = RunAccumulator(run_id=run_id)
            run.add_many(members)
        result.groups = set(by_group)
        result.runs = set(by_run)
        if not fresh:
            return result
        self.observations_applied += len(fresh)
        self.update_seq += 1
        result.discarded = len(fresh) - len(fused)
        labels_before = len(known)
        if fused:
            observations_fused = [obs for obs, _, _ in fused]
            hit_obs, ix, iy = rasterise_paths(*map_frame_paths(observations_fused), self.grid.resolution_m)
            result.cells.update(self.grid.fuse(
                hit_obs, ix, iy, np.array([w for _, w, _ in fused]), np.array([o.cr for o in observations_fused]),
                [evidence for _, _, evidence in fused], [o.robot_id for o in observations_fused], now_unix_s))
        result.labels_grew = len(known) > labels_before
        return result

    # ---- answers to the queryables -------------------------------------------------------------

    def _consume(self, result: BatchResult, key: tuple[str, str], seq: int) -> Progress | None:
        """Take ``seq`` of run ``key``: its progress, now holding ``seq`` (the run has progress to
        publish), or None when it already held it (a re-send, acknowledged again). Applied and
        refused observations are consumed alike."""
        prog = self.progress.get(key)
        if prog is None:
            prog = self.progress[key] = Progress()
        elif prog.contains(seq):
            result.acknowledge.add(key)
            return None
        prog.add(seq)
        result.progress.add(key)
        return prog

    def cell_fields(self, ix: int, iy: int, state: CellState) -> dict:
        """One cell as the JSON-ready fields of `Cell`, in its order (for `cell_model` and map updates)."""
        r = self.grid.resolution_m
        return {
            "schema_version": SCHEMA_VERSION, "ix": ix, "iy": iy, "x_m": (ix + 0.5) * r, "y_m": (iy + 0.5) * r,
            "label": state.label(), "probabilities": state.probabilities(self.grid.labels, self.grid.prior_count),
            "evidence": dict(state.evidence), "cr_mean": state.cr_mean, "cr_var": state.cr_var,
            "weight": state.weight, "count": state.count, "last_update_unix_s": state.last_update_unix_s,
            "robots": tuple(sorted(state.robots))[:MAX_ROBOTS_PER_CELL],
        }

    def cell_model(self, ix: int, iy: int, state: CellState) -> Cell:
        return Cell(**self.cell_fields(ix, iy, state))

    def update_payloads(self, result: BatchResult, now_unix_s: float) -> list[bytes]:
        """The batch as `MapUpdate` JSON: one message, split only so each lists at most `MAX_UPDATE_CELLS`
        cells and observations. Serialised straight from the map's own (already validated, finite)
        values by msgspec, without building a model per cell: that was most of a batch's cost, and
        msgspec's encoder takes half of pydantic-core's time on these plain dicts."""
        if not result.applied:
            return []
        cells = sorted(result.cells)
        chunks = max(1, -(-max(len(cells), len(result.applied)) // MAX_UPDATE_CELLS))
        out = []
        for i in range(chunks):
            part = cells[i * MAX_UPDATE_CELLS : (i + 1) * MAX_UPDATE_CELLS]
            refs = result.applied[i * MAX_UPDATE_CELLS : (i + 1) * MAX_UPDATE_CELLS]
            out.append(msgspec.json.encode({
                "schema_version": SCHEMA_VERSION, "update_seq": self.update_seq, "time_unix_s": now_unix_s,
                "resolution_m": self.grid.resolution_m,
                "applied": [{"schema_version": SCHEMA_VERSION, "robot_id": robot, "run_id": run, "seq": seq}
                            for robot, run, seq in refs],
                "cells": [self.cell_fields(ix, iy, self.grid.get(ix, iy)) for ix, iy in part],
            }))
        return out

    def bbox_model(self) -> Bbox | None:
        bounds = self.grid.bounds()
        if bounds is None:
            return None
        r = self.grid.resolution_m
        ix0, iy0, ix1, iy1 = bounds
        return Bbox(x0_m=ix0 * r, y0_m=iy0 * r, x1_m=(ix1 + 1) * r, y1_m=(iy1 + 1) * r)

    def meta(self) -> MapMeta:
        return MapMeta(
            resolution_m=self.grid.resolution_m, tile_size_cells=self.grid.tile_size_cells, bbox=self.bbox_model(),
            cell_count=self.grid.cell_count, tile_count=len(self.grid.tiles), labels=tuple(self.grid.labels),
            prior_count=self.grid.prior_count, observations_applied=self.observations_applied,
            update_seq=self.update_seq, robots=tuple(sorted({robot for robot, _ in self.progress})), drift=self.drift,
        )

    def cells(self, bbox: Bbox) -> CellsReply:
        found = list(self.grid.iter_box(*self.grid.cell_range(bbox.x0_m, bbox.y0_m, bbox.x1_m, bbox.y1_m)))
        shown = found[:MAX_REPLY_CELLS]
        return CellsReply(bbox=bbox, resolution_m=self.grid.resolution_m,
                          cells=tuple(self.cell_model(ix, iy, s) for (ix, iy), s in shown),
                          total=len(found), truncated=len(found) > len(shown))

    def dense(self, bbox: Bbox | None, layer: str) -> GridReply:
        """The layer over ``bbox`` (default: the whole map's extent)."""
        r = self.grid.resolution_m
        if bbox is None:
            bounds = self.grid.bounds()
            if bounds is None:
                return GridReply(layer=layer, resolution_m=r, origin_x_m=0.0, origin_y_m=0.0, width=0, height=0,
                                 labels=tuple(self.grid.labels), values=())
            ix0, iy0, ix1, iy1 = bounds
        else:
            ix0, iy0, ix1, iy1 = self.grid.cell_range(bbox.x0_m, bbox.y0_m, bbox.x1_m, bbox.y1_m)
        width, height = ix1 - ix0 + 1, iy1 - iy0 + 1
        if width * height > MAX_GRID_CELLS:
            raise QueryError(f"bbox covers {width}x{height} = {width * height} cells, more than the grid "
                             f"limit {MAX_GRID_CELLS}", "bbox")
        if layer.startswith("p:") and layer[2:] not in self.grid.labels:
            raise QueryError(f"layer {layer!r} names a label the map has not seen", "layer")
        return GridReply(layer=layer, resolution_m=r, origin_x_m=ix0 * r, origin_y_m=iy0 * r, width=width,
                         height=height, labels=tuple(self.grid.labels),
                         values=tuple(self.grid.dense(ix0, iy0, ix1, iy1, layer)))

    def runs_reply(self) -> RunsReply:
        return RunsReply(runs=tuple(self.runs[run].to_model() for run in sorted(self.runs)))

    def run_stats(self, run_id: str) -> RunStats:
        run = self.runs.get(run_id)
        if run is None:
            raise QueryError(f"no observations of run {run_id!r}", "run_id")
        groups = sorted((k, g) for k, g in self.groups.items() if k[0] == run_id)
        return RunStats(run=run.to_model(), speed_bin_mps=SPEED_BIN_MPS,
                        groups=tuple(g.to_model() for _, g in groups))

