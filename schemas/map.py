"""What the mapper says: map-update publications and the replies to its Zenoh queryables.

The map is a sparse grid in the fleet ``map`` frame. Cell ``(ix, iy)`` covers
``[ix * resolution_m, (ix + 1) * resolution_m) x [iy * resolution_m, (iy + 1) * resolution_m)``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, StringConstraints, model_validator

from schemas.base import MAX_LABELS, SEQ_MAX, Label, NonNegative, Probability, RobotId, RunId, Seq, WireModel

MAX_UPDATE_CELLS = 4096
"""A map update lists at most this many changed cells; bigger batches are split."""
MAX_REPLY_CELLS = 100_000
"""A cells reply lists at most this many cells (``truncated`` says when more matched)."""
MAX_GRID_CELLS = 1_048_576
"""A dense grid reply has at most this many cells (width * height)."""
MAX_ROBOTS_PER_CELL = 256

GRID_LAYER_PATTERN = r"^(cr_mean|cr_std|count|weight|label|confidence|last_update|p:[a-z0-9][a-z0-9_]{0,47})$"
GridLayer = Annotated[str, StringConstraints(pattern=GRID_LAYER_PATTERN)]
"""Dense grid layers: C_r mean / std, observation count, total evidence weight, the winning label (an
index into ``labels``), its probability (``confidence``), last update (unix s), or ``p:<label>``."""


class Bbox(WireModel):
    """An axis-aligned box in the ``map`` frame, metres."""

    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float

    @model_validator(mode="after")
    def _ordered(self) -> "Bbox":
        if self.x1_m < self.x0_m or self.y1_m < self.y0_m:
            raise ValueError("bbox needs x0 <= x1 and y0 <= y1")
        return self


class ObservationRef(WireModel):
    robot_id: RobotId
    run_id: RunId
    seq: Seq


class Cell(WireModel):
    """One map cell's fused state.

    ``evidence`` are the Dirichlet class counts (sum of drift weights times class probabilities);
    ``probabilities`` the posterior mean with a uniform prior of ``prior_count`` per known label.
    ``cr_mean`` / ``cr_var`` are the drift-weighted mean and variance of C_r (eq. (6)).
    """

    ix: int
    iy: int
    x_m: float
    y_m: float
    label: Label
    probabilities: dict[Label, Probability] = Field(max_length=MAX_LABELS)
    evidence: dict[Label, NonNegative] = Field(max_length=MAX_LABELS)
    cr_mean: float
    cr_var: NonNegative
    weight: NonNegative
    count: int = Field(ge=0)
    last_update_unix_s: float
    robots: tuple[RobotId, ...] = Field(max_length=MAX_ROBOTS_PER_CELL)


class MapUpdate(WireModel):
    """Published on ``rollmap/map/updates`` after each applied batch: the cells that changed."""

    update_seq: Seq
    time_unix_s: float
    resolution_m: float = Field(gt=0)
    applied: tuple[ObservationRef, ...] = Field(max_length=MAX_UPDATE_CELLS)
    cells: tuple[Cell, ...] = Field(max_length=MAX_UPDATE_CELLS)


class DriftSettings(WireModel):
    """How an observation's weight falls with the dead-reckoned distance ``d`` since the last fix:
    ``w = 1 / (1 + (d / reference_distance_m)^2)``, and ``w = 0`` beyond ``max_distance_m``."""

    reference_distance_m: float = Field(gt=0)
    max_distance_m: float = Field(gt=0)


class MapMeta(WireModel):
    """Reply of ``rollmap/map/q/meta``."""

    frame_id: Literal["map"] = "map"
    resolution_m: float = Field(gt=0)
    tile_size_cells: int = Field(gt=0)
    bbox: Bbox | None
    cell_count: int = Field(ge=0)
    tile_count: int = Field(ge=0)
    labels: tuple[Label, ...] = Field(max_length=MAX_LABELS)
    prior_count: NonNegative
    observations_applied: int = Field(ge=0)
    update_seq: int = Field(ge=0)
    robots: tuple[RobotId, ...]
    drift: DriftSettings
    max_reply_cells: int = MAX_REPLY_CELLS
    max_grid_cells: int = MAX_GRID_CELLS


class CellsReply(WireModel):
    """Reply of ``rollmap/map/q/cells?bbox=x0,y0,x1,y1``: every stored cell overlapping the box."""

    bbox: Bbox
    resolution_m: float = Field(gt=0)
    cells: tuple[Cell, ...] = Field(max_length=MAX_REPLY_CELLS)
    total: int = Field(ge=0)
    truncated: bool


class GridReply(WireModel):
    """Reply of ``rollmap/map/q/grid?bbox=...;layer=...``: one dense layer over the cells covering the box.

    ``values`` is row-major, ``height`` rows of ``width``; row 0 is the southmost (lowest y), column 0
    the westmost; cell (0, 0) has its lower-left corner at (``origin_x_m``, ``origin_y_m``). ``None``
    means no data. For ``layer = "label"`` a value is an index into ``labels``.
    """

    layer: GridLayer
    resolution_m: float = Field(gt=0)
    origin_x_m: float
    origin_y_m: float
    width: int = Field(ge=0)
    height: int = Field(ge=0)
    labels: tuple[Label, ...] = Field(max_length=MAX_LABELS)
    values: tuple[float | None, ...] = Field(max_length=MAX_GRID_CELLS)

    @model_validator(mode="after")
    def _shape(self) -> "GridReply":
        if len(self.values) != self.width * self.height:
            raise ValueError("values must have width * height entries")
        return self


class BoxFigures(WireModel):
    """Box-and-whisker figures (Fig. 15) over a bounded reservoir of window mean torques, N*m.
    Whiskers are the furthest values within 1.5 IQR of the box."""

    q1_nm: float
    median_nm: float
    q3_nm: float
    whisker_low_nm: float
    whisker_high_nm: float
    outlier_count: int = Field(ge=0)
    sample_count: int = Field(ge=0)


class WheelAggregate(WireModel):
    """One wheel over every window of a group, torques opposing the motion (each window's mean signed
    by its direction of travel, like C_r, so a group's forward and reverse windows agree).
    ``std_torque_nm`` pools the windows: ``sqrt(mean(std_i^2) + var(mean_i))``."""

    mean_torque_nm: float
    std_torque_nm: NonNegative
    cr_mean: float
    eccentricity_nm_mean: NonNegative
    box: BoxFigures


class RunStatsGroup(WireModel):
    """Windows of one run with one label and a speed in ``[speed_low_mps, speed_high_mps)``."""

    label: Label
    speed_low_mps: float
    speed_high_mps: float
    count: int = Field(ge=1)
    distance_m: NonNegative
    duration_s: NonNegative
    cr_mean: float
    cr_std: NonNegative
    cutoff_hz_mean: NonNegative | None
    left: WheelAggregate
    right: WheelAggregate


class RunSummary(WireModel):
    run_id: RunId
    robots: tuple[RobotId, ...]
    observations: int = Field(ge=0)
    distance_m: NonNegative
    duration_s: NonNegative
    first_t_s: float
    last_t_s: float
    labels: tuple[Label, ...]


class RunsReply(WireModel):
    """Reply of ``rollmap/map/q/runs``."""

    runs: tuple[RunSummary, ...]


class RunStats(WireModel):
    """Reply of ``rollmap/map/q/run/{run_id}``: the run's statistics per terrain label and speed bin."""

    run: RunSummary
    speed_bin_mps: float = Field(gt=0)
    groups: tuple[RunStatsGroup, ...]


MAX_ACK_INTERVALS = 64
"""An acknowledgement lists at most this many ``above`` intervals; a run with more gaps gets several."""


class ObservationAck(WireModel):
    """Published on ``rollmap/map/ack/{robot_id}`` after each commit, when a duplicate comes (its
    robot lost the acknowledgement, perhaps long ago), and again every second while the robot is
    alive: every observation of ``run_id`` with ``seq <= acked_seq`` (-1: not even seq 0) or inside
    one of the ``above`` intervals ``[lo, hi]`` is stored in the map's database, or refused for good
    (implausible, too many labels: a re-send would be refused again). A robot's outbox may forget
    those and re-sends the rest. Never sent for what was not committed (e.g. while the disk is full).

    ``above`` lets the outbox forget what is stored beyond a gap: a gap may never fill (seqs a full
    outbox dropped), and everything after it would otherwise be re-sent forever. At most
    `MAX_ACK_INTERVALS` per message; a run with more gaps gets several messages with the same
    ``acked_seq``. It was added without a `SCHEMA_VERSION` bump because it changes nothing for a
    receiver that ignores it: an acknowledgement without intervals is sent without the field, byte
    for byte what a robot older than it reads, and one with intervals or ``acked_seq`` -1 (which
    such a robot could not use anyway) it refuses and counts. A message from a mapper older than the
    field reads as no intervals."""

    robot_id: RobotId
    run_id: RunId
    acked_seq: int = Field(ge=-1, le=SEQ_MAX)
    missing: int = Field(ge=0, description="seqs below the highest applied one still missing")
    time_unix_s: float
    above: tuple[tuple[Seq, Seq], ...] = Field(
        default=(), max_length=MAX_ACK_INTERVALS,
        description="intervals [lo, hi] of stored seqs beyond acked_seq + 1, sorted, disjoint")

    @model_validator(mode="after")
    def _intervals_above(self) -> "ObservationAck":
        low = self.acked_seq + 1
        for lo, hi in self.above:
            if not low < lo <= hi:
                raise ValueError(f"above: interval [{lo}, {hi}] is not sorted above acked_seq + 1 = "
                                 f"{self.acked_seq + 1} and the intervals before it")
            low = hi + 1
        return self

    def to_json_bytes(self) -> bytes:
        """Without ``above`` when it is empty: the message a robot older than the field reads."""
        return self.model_dump_json(exclude=None if self.above else {"above"}).encode()


class RobotIngest(WireModel):
    robot_id: RobotId
    alive: bool
    observations: int = Field(ge=0)
    last_seq: dict[RunId, Seq] = Field(description="per run: every seq up to this one is applied")
    missing: dict[RunId, int] = Field(default_factory=dict, description="per run: seqs below the highest applied one not applied yet")
    last_applied_unix_s: float | None


class FleetStats(WireModel):
    """Reply of ``rollmap/map/q/stats``: what the mapper has applied and refused."""

    observations_applied: int = Field(ge=0)
    rejected: dict[str, int]
    queue_depth: int = Field(ge=0)
    update_seq: int = Field(ge=0)
    cell_count: int = Field(ge=0)
    tile_count: int = Field(ge=0)
    uptime_s: NonNegative
    robots: tuple[RobotIngest, ...]
    store_error: str | None = Field(default=None, description="why the last commit failed; None once a commit succeeds again")
    store_failures: int = Field(default=0, ge=0, description="batches whose commit failed (not acknowledged, not kept)")
    not_mapped: int = Field(default=0, ge=0, description="applied observations placed in no cell: dead-reckoned "
                            "beyond the drift limit (they are in the run statistics and observations_applied)")


class ErrorReply(WireModel):
    """Body of a query error reply (``query.reply_err``): ``internal`` is false when the query itself
    is wrong (``field`` names the parameter; the API answers 4xx) and true when the mapper failed on
    a valid query (the API answers 502), so a client is never told its own request was wrong for a
    fault of the mapper's."""

    error: str
    field: str = ""
    internal: bool = False
