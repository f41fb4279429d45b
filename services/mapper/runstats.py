"""Per-run statistics, accumulated a batch of observations at a time (the paper's Fig. 12-15 per run).

Windows are grouped by run, terrain label and speed bin. Each group keeps sums (so mean and pooled
std are exact however many windows arrive) and a bounded reservoir of window mean torques per wheel
for the box figures. Reservoir replacement is decided by a hash of (robot, seq), not a random
generator, so replaying the same observations after a restart gives the same reservoir.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from schemas.map import BoxFigures, RunStatsGroup, RunSummary, WheelAggregate
from schemas.robot import TerrainObservation, WheelStats

RESERVOIR_SIZE = 256
SPEED_BIN_MPS = 0.05


def speed_bin(speed_mps: float, width_mps: float = SPEED_BIN_MPS) -> int:
    """The bin ``[k w, (k + 1) w)`` of a speed's magnitude. The quotient is nudged up by 1e-9 bins:
    0.3 / 0.05 is 5.999... in floating point, which put the paper's 0.3 and 0.6 m/s one bin low."""
    return int(math.floor(abs(speed_mps) / width_mps + 1e-9))


def box_figures(values: list[float]) -> BoxFigures:
    """Quartiles, whiskers at the furthest values within 1.5 IQR, and the outlier count."""
    if not values:
        return BoxFigures(q1_nm=0.0, median_nm=0.0, q3_nm=0.0, whisker_low_nm=0.0, whisker_high_nm=0.0,
                          outlier_count=0, sample_count=0)
    arr = np.asarray(values, dtype=np.float64)
    q1, med, q3 = np.percentile(arr, [25, 50, 75])
    iqr = q3 - q1
    inside = arr[(arr >= q1 - 1.5 * iqr) & (arr <= q3 + 1.5 * iqr)]
    return BoxFigures(q1_nm=float(q1), median_nm=float(med), q3_nm=float(q3),
                      whisker_low_nm=float(inside.min()), whisker_high_nm=float(inside.max()),
                      outlier_count=int(arr.size - inside.size), sample_count=int(arr.size))


@dataclass
class WheelAccumulator:
    n: int = 0
    sum_mean: float = 0.0
    sum_mean2: float = 0.0
    sum_var: float = 0.0
    sum_cr: float = 0.0
    sum_ecc: float = 0.0
    reservoir: list[float] = field(default_factory=list)

    def add_many(self, stats: Sequence[WheelStats], directions: Sequence[float], dice: Sequence[int]) -> None:
        """Add windows in order, as many one-window adds would (the same sums, bit for bit). Window
        mean torques are taken times their ``directions`` (+1 forward, -1 in reverse), so that they
        are the resistance opposing the motion, like C_r: a speed bin holds both directions, and a
        forward and a reverse window of one terrain gave a mean of zero and a spread of the torque
        itself. Once the reservoir is full, window ``i`` replaces slot ``dice[i] % n`` if that is
        below `RESERVOIR_SIZE` (algorithm R with a hash for the dice, so a replay draws the same slots)."""
        n, s_mean, s_mean2, s_var = self.n, self.sum_mean, self.sum_mean2, self.sum_var
        s_cr, s_ecc, reservoir = self.sum_cr, self.sum_ecc, self.reservoir
        for w, direction, die in zip(stats, directions, dice):
            n += 1
            mean = direction * w.mean_torque_nm
            s_mean += mean
            s_mean2 += mean**2
            s_var += w.std_torque_nm**2
            s_cr += w.cr
            s_ecc += w.eccentricity_nm
            if len(reservoir) < RESERVOIR_SIZE:
                reservoir.append(mean)
            else:
                slot = die % n
                if slot < RESERVOIR_SIZE:
                    reservoir[slot] = mean
        self.n, self.sum_mean, self.sum_mean2, self.sum_var = n, s_mean, s_mean2, s_var
        self.sum_cr, self.sum_ecc = s_cr, s_ecc

    def aggregate(self) -> WheelAggregate:
        mean = self.sum_mean / self.n
        pooled = self.sum_var / self.n + max(self.sum_mean2 / self.n - mean**2, 0.0)
        return WheelAggregate(mean_torque_nm=mean, std_torque_nm=math.sqrt(pooled), cr_mean=self.sum_cr / self.n,
                              eccentricity_nm_mean=self.sum_ecc / self.n, box=box_figures(self.reservoir))


@dataclass
class GroupAccumulator:
    """Windows of one run with one label in one speed bin."""

    label: str
    bin: int
    count: int = 0
    distance_m: float = 0.0
    duration_s: float = 0.0
    sum_cr: float = 0.0
    sum_cr2: float = 0.0
    sum_cutoff_hz: float = 0.0
    n_cutoff: int = 0
    left: WheelAccumulator = field(default_factory=WheelAccumulator)
    right: WheelAccumulator = field(default_factory=WheelAccumulator)

    def add_many(self, observations: Sequence[TerrainObservation]) -> None:
        """Add the group's windows of a batch, in order (the same sums as adding them one by one)."""
        count, distance, duration = self.count, self.distance_m, self.duration_s
        s_cr, s_cr2, s_cutoff, n_cutoff = self.sum_cr, self.sum_cr2, self.sum_cutoff_hz, self.n_cutoff
        for obs in observations:
            count += 1
            distance += obs.distance_m
            duration += obs.t_end_s - obs.t_start_s
            s_cr += obs.cr
            s_cr2 += obs.cr**2
            if obs.cutoff_hz is not None:
                s_cutoff += obs.cutoff_hz
                n_cutoff += 1
        self.count, self.distance_m, self.duration_s = count, distance, duration
        self.sum_cr, self.sum_cr2, self.sum_cutoff_hz, self.n_cutoff = s_cr, s_cr2, s_cutoff, n_cutoff
        dice = [zlib.crc32(f"{obs.robot_id}/{obs.seq}".encode()) for obs in observations]
        directions = [1.0 if obs.speed_mps >= 0 else -1.0 for obs in observations]
        self.left.add_many([obs.left for obs in observations], directions, dice)
        self.right.add_many([obs.right for obs in observations], directions, dice)

    def to_model(self, width_mps: float = SPEED_BIN_MPS) -> RunStatsGroup:
        mean = self.sum_cr / self.count
        return RunStatsGroup(
            label=self.label, speed_low_mps=self.bin * width_mps, speed_high_mps=(self.bin + 1) * width_mps,
            count=self.count, distance_m=self.distance_m, duration_s=self.duration_s, cr_mean=mean,
            cr_std=math.sqrt(max(self.sum_cr2 / self.count - mean**2, 0.0)),
            cutoff_hz_mean=self.sum_cutoff_hz / self.n_cutoff if self.n_cutoff else None,
            left=self.left.aggregate(), right=self.right.aggregate(),
        )

    def to_dict(self) -> dict:
        return {k: (vars(v) if isinstance(v, WheelAccumulator) else v) for k, v in vars(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> "GroupAccumulator":
        data = dict(data)
        data["left"] = WheelAccumulator(**data["left"])
        data["right"] = WheelAccumulator(**data["right"])
        return cls(**data)


@dataclass
class RunAccumulator:
    run_id: str
    robots: list[str] = field(default_factory=list)
    observations: int = 0
    distance_m: float = 0.0
    duration_s: float = 0.0
    first_t_s: float = math.inf
    last_t_s: float = -math.inf
    labels: list[str] = field(default_factory=list)

    def add_many(self, observations: Sequence[TerrainObservation]) -> None:
        """Add the run's windows of a batch (robots and labels in order of first appearance)."""
        known = set(self.robots)
        self.robots += [r for r in dict.fromkeys(obs.robot_id for obs in observations) if r not in known]
        known = set(self.labels)
        self.labels += [lb for lb in dict.fromkeys(obs.label for obs in observations) if lb not in known]
        distance, duration = self.distance_m, self.duration_s
        first, last = self.first_t_s, self.last_t_s
        for obs in observations:
            distance += obs.distance_m
            duration += obs.t_end_s - obs.t_start_s
            first = min(first, obs.t_start_s)
            last = max(last, obs.t_end_s)
        self.observations += len(observations)
        self.distance_m, self.duration_s, self.first_t_s, self.last_t_s = distance, duration, first, last

    def to_model(self) -> RunSummary:
        return RunSummary(run_id=self.run_id, robots=tuple(sorted(self.robots)), observations=self.observations,
                          distance_m=self.distance_m, duration_s=self.duration_s, first_t_s=self.first_t_s,
                          last_t_s=self.last_t_s, labels=tuple(sorted(self.labels)))

    def to_dict(self) -> dict:
        return dict(vars(self))
