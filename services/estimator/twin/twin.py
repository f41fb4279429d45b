"""The digital twin: a simulated robot that produces the log a real one would record.

``Twin`` owns the plant, controller, terrain and noise state and advances it in
chunks (``step``), so a fleet simulator can run robots in real time and a test can
run a whole mission (``simulate``); chunked and whole runs are identical bit for bit
because the per-sample kernel keeps all its state in explicit arrays and the noise
is drawn from one seeded generator in sample order (exactly 4 normals per sample).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.estimator.logio import RobotLog
from services.estimator.profile import Friction, RobotProfile, WHEELS
from services.estimator.twin.controller import (
    C_FC_NEG, C_FC_POS, C_GEAR, C_KT, C_LIMIT, C_RAD_PER_COUNT, C_VISC, N_CTRL_PARAMS, N_CTRL_STATE,
    ControllerGains,
)
from services.estimator.twin.mission import Mission
from services.estimator.twin.plant import (
    N_PLANT_PARAMS, N_PLANT_STATE, P_COUNTS_PER_RAD, P_ECC_AMP, P_ECC_PHASE, P_FC_NEG, P_FC_POS, P_GEAR, P_KT,
    P_LAG, P_NORMAL, P_VISC, T_SPEED, T_X, T_Y, T_YAW, T_YAW_RATE, encoder_count, run_samples,
)
from services.estimator.twin.terrain import TerrainCatalogue, load_terrains
from services.estimator.twin.tomlfile import TwinFileError
from services.estimator.twin.truth import GroundTruth
from services.estimator.twin.world import World, load_world, uniform_world

DEFAULT_SUBSTEPS = 5
MAX_SUBSTEP_S = 1e-4  # plant integration step bound (the stiffest term, the smoothed rolling sign, needs < ~1 ms)
MAX_STEP_SAMPLES = 4_000_000
"""Most samples one ``step`` returns, so the most one ``simulate`` or ``rollmap sim`` run holds:
2000 s (33 min) of robot time at the 500 us tick. Why: a step keeps its log, ground truth and
noise in memory at once, about 0.3 kB a sample (1.2 GB at this bound), and writing or estimating
the log needs as much again; a longer mission would end in a MemoryError after minutes of work.
A longer run goes in chunks (``step`` repeatedly, as ``rollmap robot`` does), which has no bound."""
COUNT_LIMIT = 2.0**63
"""An encoder count must stay inside int64 (and a plant value finite), or the log is garbage."""


def body_mass_matrix(profile: RobotProfile, rotor_inertia_kgm2: tuple[float, float]) -> np.ndarray:
    """Wheel-space mass matrix [left, right]: M_theta R^2 of eq. (19)-(20) plus n^2 J_m on the diagonal."""
    b = profile.body
    r2 = b.wheel_radius_m**2
    common = b.mass_kg * r2 / 4.0
    yaw = b.yaw_inertia_kgm2 * r2 / b.track_width_m**2
    m = np.array([[common + yaw, common - yaw], [common - yaw, common + yaw]])
    for i, w in enumerate(WHEELS):
        m[i, i] += b.wheel_inertia_kgm2 + getattr(profile.motor, w).gear_ratio ** 2 * rotor_inertia_kgm2[i]
    return m


def freewheel_mass_matrix(profile: RobotProfile, rotor_inertia_kgm2: tuple[float, float]) -> np.ndarray:
    """Wheels lifted: each wheel alone, J_w + n^2 J_m."""
    gears = [getattr(profile.motor, w).gear_ratio for w in WHEELS]
    return np.diag([profile.body.wheel_inertia_kgm2 + g * g * j for g, j in zip(gears, rotor_inertia_kgm2)])


def _resolve_world(world: World | str | Path | None, catalogue: TerrainCatalogue) -> World:
    if isinstance(world, World):
        return world
    if world is None:
        return load_world()
    if isinstance(world, str) and world in catalogue.names:
        return uniform_world(world)
    if not Path(world).exists():
        raise TwinFileError(
            f"{world}: neither a world file nor a terrain name (terrains: {', '.join(catalogue.names)})"
        )
    return load_world(world)


class Twin:
    """A simulated robot running ``mission`` in ``world``.

    ``world`` is a ``World``, a world file path, a terrain name (that terrain
    everywhere) or ``None`` (the shipped default world). ``start_pose`` is the map
    pose (x_m, y_m, yaw_rad) where the robot starts. ``freewheel`` lifts the wheels.
    ``substeps`` (plant integration steps per sample) and ``gains`` default to values that
    suit the profile's sample period.
    """

    def __init__(
        self,
        profile: RobotProfile,
        mission: Mission,
        *,
        world: World | str | Path | None = None,
        terrains: TerrainCatalogue | None = None,
        seed: int = 0,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        freewheel: bool = False,
        substeps: int | None = None,
        gains: ControllerGains | None = None,
    ):
        self.profile = profile
        self.mission = mission
        self.terrains = terrains if terrains is not None else load_terrains()
        self.world = _resolve_world(world, self.terrains)
        self.seed = seed
        self.freewheel = bool(freewheel)
        ts = profile.timing.sample_period_s
        if substeps is None:
            substeps = max(DEFAULT_SUBSTEPS, math.ceil(ts / MAX_SUBSTEP_S - 1e-9))
        self.substeps = int(substeps)
        if gains is None:
            gains = ControllerGains.for_sample_period(ts)
        self.sample_period_s = ts
        self._pieces = mission.pieces()
        self.total_samples = int(math.floor(mission.duration_s / ts)) + 1
        self._next = 0

        tables = self.world.compile(self.terrains)
        self._world_args = (tables.default_terrain, tables.region_terrain, tables.region_box, tables.vertex_start,
                            tables.vertex_x_m, tables.vertex_y_m)
        self._terrain_args = (self.terrains.cr, self.terrains.texture_pole(ts), self.terrains.texture_gain(ts),
                              self.terrains.texture_rms_frac)

        truth = profile.twin
        kt_err = truth.torque_constant_error_frac if truth else 0.0
        j_err = truth.rotor_inertia_error_frac if truth else 0.0
        lag_s = truth.current_lag_time_constant_s if truth else 0.0
        self._current_noise_a = truth.current_noise_a_rms if truth else 0.0
        ecc = (truth.eccentricity_torque_left_nm, truth.eccentricity_torque_right_nm) if truth else (0.0, 0.0)

        self._rng = np.random.default_rng(seed)
        phases = self._rng.uniform(0.0, 2.0 * math.pi, size=2)
        dt = ts / self.substeps
        lag = 1.0 - math.exp(-dt / lag_s) if lag_s > 0 else 1.0
        counts_per_motor_rad = profile.encoder.pulses_per_rev * profile.encoder.quadrature_factor / (2.0 * math.pi)

        self._plant = np.zeros((2, N_PLANT_PARAMS))
        self._ctrl = np.zeros((2, N_CTRL_PARAMS))
        rotor_true, rotor_nominal = [], []
        for i, w in enumerate(WHEELS):
            motor = getattr(profile.motor, w)
            fr: Friction = profile.plant_friction(w)
            fn: Friction = getattr(profile.friction, w)
            p = self._plant[i]
            p[P_GEAR] = motor.gear_ratio
            p[P_KT] = motor.torque_constant_nm_per_a * (1.0 + kt_err)
            p[P_FC_POS], p[P_FC_NEG], p[P_VISC] = fr.coulomb_pos_nm, fr.coulomb_neg_nm, fr.viscous_nms_per_rad
            p[P_LAG] = lag
            p[P_ECC_AMP], p[P_ECC_PHASE] = ecc[i], phases[i]
            p[P_NORMAL] = profile.normal_load_n(w)
            p[P_COUNTS_PER_RAD] = counts_per_motor_rad
            c = self._ctrl[i]
            c[C_GEAR], c[C_KT], c[C_LIMIT] = motor.gear_ratio, motor.torque_constant_nm_per_a, motor.current_limit_a
            c[C_FC_POS], c[C_FC_NEG], c[C_VISC] = fn.coulomb_pos_nm, fn.coulomb_neg_nm, fn.viscous_nms_per_rad
            c[C_RAD_PER_COUNT] = profile.wheel_rad_per_count(w)
            rotor_nominal.append(motor.rotor_inertia_kgm2)
            rotor_true.append(motor.rotor_inertia_kgm2 * (1.0 + j_err))
        mass = freewheel_mass_matrix if self.freewheel else body_mass_matrix
        self._mass_inv = np.linalg.inv(mass(profile, tuple(rotor_true)))
        self._ff_mass = mass(profile, tuple(rotor_nominal))
        self._gains = gains.arrays(ts)

        self._wheel_state = np.zeros((2, N_PLANT_STATE))
        self._ctrl_state = np.zeros((2, N_CTRL_STATE))
        self._pose = np.array(start_pose, dtype=np.float64)
        self._prev_counts = np.array(
            [encoder_count(0.0, self._plant[i, P_GEAR], counts_per_motor_rad) for i in range(2)], dtype=np.int64
        )

    @property
    def done(self) -> bool:
        """True once the whole mission (and its settle time) has been simulated."""
        return self._next >= self.total_samples

    @property
    def samples_done(self) -> int:
        return self._next

    def check_step(self, n_samples: int) -> int:
        """The samples ``step(n_samples)`` would simulate; ValueError, before anything is allocated,
        if that is more than ``MAX_STEP_SAMPLES``."""
        n = max(0, min(int(n_samples), self.total_samples - self._next))
        if n > MAX_STEP_SAMPLES:
            ts = self.sample_period_s
            raise ValueError(
                f"the mission lasts {self.mission.duration_s:.6g} s ({n} samples of {ts:g} s); one run simulates "
                f"at most {MAX_STEP_SAMPLES} samples ({MAX_STEP_SAMPLES * ts:.6g} s): shorten its segments "
                "(distance_m, duration_s) or settle_s"
            )
        return n

    def _check_finite(self, out: dict, time_s: np.ndarray) -> None:
        """ValueError naming the first sample where the plant left the finite numbers (a non-finite state,
        or a wheel angle whose encoder count does not fit in int64): a profile or terrain catalogue
        that drives the plant beyond any physical value must not write a log of garbage counts."""
        counts_per_wheel_rad = self._plant[:, P_GEAR] * self._plant[:, P_COUNTS_PER_RAD]
        with np.errstate(invalid="ignore", over="ignore"):
            bad = ~(np.abs(out["wangle"]) * counts_per_wheel_rad < COUNT_LIMIT).all(axis=1)
            for k in ("iref", "pose", "roll", "wspeed", "ecc", "current"):  # each in place: no stacked copy
                bad |= ~np.isfinite(out[k]).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(
                f"the twin's plant left the finite numbers at t = {time_s[k]:.6g} s (sample {self._next + k}): "
                "the profile's [twin] section or the terrain catalogue (e.g. texture_rms_frac) drives it beyond "
                "any physical value"
            )

    def step(self, n_samples: int) -> tuple[RobotLog, GroundTruth]:
        """Simulate the next ``n_samples`` samples (fewer at the end of the mission); ValueError if
        that is more than ``MAX_STEP_SAMPLES`` or the plant goes non-finite (``_check_finite``)."""
        n = self.check_step(n_samples)
        ts = self.sample_period_s
        b = self.profile.body
        time_s = np.arange(self._next, self._next + n, dtype=np.float64) * ts
        pc = self._pieces
        noise = self._rng.standard_normal((n, 4))
        noise[:, :2] *= self._current_noise_a
        out = {
            "iref": np.empty((n, 2)), "counts": np.empty((n, 2), dtype=np.int64), "pose": np.empty((n, 5)),
            "terrain": np.empty((n, 2), dtype=np.int64), "roll": np.empty((n, 2)), "texture": np.empty((n, 2)),
            "wspeed": np.empty((n, 2)), "wangle": np.empty((n, 2)), "ecc": np.empty((n, 2)),
            "current": np.empty((n, 2)),
        }
        run_samples(
            self._next, n, self.substeps, ts, b.wheel_radius_m, b.track_width_m, self.freewheel,
            pc.t_start_s, pc.speed0_mps, pc.accel_mps2, pc.yaw_rate0_radps, pc.yaw_accel_radps2, pc.end_s, noise,
            self._mass_inv, self._plant, self._ff_mass, self._ctrl, self._gains,
            *self._terrain_args, *self._world_args,
            self._wheel_state, self._ctrl_state, self._prev_counts, self._pose,
            out["iref"], out["counts"], out["pose"], out["terrain"], out["roll"], out["texture"],
            out["wspeed"], out["wangle"], out["ecc"], out["current"],
        )
        self._check_finite(out, time_s)
        self._next += n
        log = RobotLog(time_s=time_s, current_ref_a=out["iref"], encoder_counts=out["counts"],
                       source=f"twin seed={self.seed}")
        pose = out["pose"]
        truth = GroundTruth(
            time_s=time_s, x_m=pose[:, T_X].copy(), y_m=pose[:, T_Y].copy(), yaw_rad=pose[:, T_YAW].copy(),
            speed_mps=pose[:, T_SPEED].copy(), yaw_rate_radps=pose[:, T_YAW_RATE].copy(),
            terrain_left_index=out["terrain"][:, 0].copy(), terrain_right_index=out["terrain"][:, 1].copy(),
            rolling_torque_nm=out["roll"], texture_torque_nm=out["texture"], wheel_speed_radps=out["wspeed"],
            wheel_angle_rad=out["wangle"], eccentricity_torque_nm=out["ecc"], motor_current_a=out["current"],
            terrain_names=self.terrains.names,
        )
        return log, truth


def simulate(profile: RobotProfile, mission: Mission, **twin_kwargs) -> tuple[RobotLog, GroundTruth]:
    """Run a whole mission; keyword arguments as for ``Twin``."""
    twin = Twin(profile, mission, **twin_kwargs)
    return twin.step(twin.total_samples)
