"""The mapper's batch path: fusing a whole batch at once equals fusing its observations one by one,
batch rasterisation equals the per-path one, and the fast map-update JSON is a valid `MapUpdate`."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.map import DriftSettings, MapUpdate
from services.mapper.grid import TerrainGrid, rasterise_paths, rasterise_polyline
from services.mapper.mapstate import MapState, map_frame_paths
from services.mapper.synthetic import synthetic_observation

LABELS = ("tar_road", "grass", "gravel", "sand")


def _observations(n: int, seed: int):
    """Robots criss-crossing a 3 m square: 2- to 5-point paths in any direction (so segments cross
    rows and columns at once), rotated odom frames, drift distances up to past the limit, repeats."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        robot = f"r{k % 5}"
        pts = rng.uniform(-1.5, 1.5, size=(int(rng.integers(1, 5)), 2))
        label, other = rng.choice(LABELS, 2, replace=False)
        p = float(rng.uniform(0.5, 1.0))
        out.append(synthetic_observation(
            robot, f"run-{robot}", k // 5, [tuple(map(float, q)) for q in pts], label=str(label),
            cr=float(rng.uniform(0.01, 0.13)), probabilities={str(label): p, str(other): 1.0 - p} if p < 1 else None,
            map_to_odom=(float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), float(rng.uniform(-3, 3))),
            distance_since_fix_m=float(rng.choice([0.0, 50.0, 200.0, 900.0, 1500.0])),
        ))
    return out


def _state() -> MapState:
    return MapState(TerrainGrid(0.25, tile_size_cells=8), DriftSettings(reference_distance_m=200.0,
                                                                        max_distance_m=1000.0))


def _cells(state: MapState) -> dict:
    return {key: c for tile in state.grid.tiles.values() for key, c in tile.items()}


def test_one_batch_equals_one_observation_at_a_time():
    observations = _observations(400, seed=3)
    observations += observations[:30]  # replayed: duplicates within the batch change nothing
    batch, single = _state(), _state()
    result = batch.apply_batch(observations, 50.0)
    for obs in observations:
        single.apply_batch([obs], 50.0)
    assert result.duplicates == 30 and len(result.applied) == 400
    assert result.discarded == sum(o.distance_since_fix_m > 1000.0 for o in observations[:400]) > 0
    assert list(batch.grid.labels) == list(single.grid.labels)
    got, want = _cells(batch), _cells(single)
    assert got.keys() == want.keys() == result.cells
    for key, ref in want.items():
        cell = got[key]
        assert cell.count == ref.count and cell.robots == ref.robots, key
        assert cell.weight == pytest.approx(ref.weight, rel=1e-12)
        assert cell.cr_mean == pytest.approx(ref.cr_mean, rel=1e-12)
        assert cell.cr_var == pytest.approx(ref.cr_var, rel=1e-9, abs=1e-15)
        assert cell.evidence == pytest.approx(ref.evidence, rel=1e-12)
    assert batch.progress == single.progress
    assert {k: g.to_dict() for k, g in batch.groups.items()} == {k: g.to_dict() for k, g in single.groups.items()}


def test_batch_rasterisation_equals_each_path_alone():
    observations = _observations(300, seed=5)
    points, owner = map_frame_paths(observations)
    path, ix, iy = rasterise_paths(points, owner, 0.25)
    for k, obs in enumerate(observations):
        alone = rasterise_polyline(obs.map_to_odom.apply(np.array(obs.path_odom_m)), 0.25)
        assert list(zip(ix[path == k].tolist(), iy[path == k].tolist())) == alone, k


def test_update_payload_is_a_valid_map_update_with_the_cells_models():
    state = _state()
    result = state.apply_batch(_observations(200, seed=8), 75.0)
    (payload,) = state.update_payloads(result, 75.0)
    update = MapUpdate.model_validate_json(payload)
    assert [(a.robot_id, a.run_id, a.seq) for a in update.applied] == result.applied
    assert update.update_seq == state.update_seq == 1
    assert [(c.ix, c.iy) for c in update.cells] == sorted(result.cells)
    for cell in update.cells:
        expected = state.cell_model(cell.ix, cell.iy, state.grid.get(cell.ix, cell.iy))
        assert cell == expected  # the same values, exactly: JSON floats round-trip


def test_run_statistics_pool_forward_and_reverse_windows_as_resistance():
    """Rolling resistance opposes the motion (eq. (6)): a window at +0.3 m/s and one at -0.3 m/s on the
    same terrain, each with a wheel torque of R C_r N opposing its motion, are one group (the bin of
    the speed's magnitude, 0.30-0.35 m/s, not the 0.25-0.30 one that 0.3 / 0.05 = 5.999... gave) with
    that torque as its mean and no spread between them."""
    state = _state()
    forward = synthetic_observation("r1", "run-a", 0, [(0.0, 0.1), (0.3, 0.1)], label="grass", cr=0.07,
                                    speed_mps=0.3, spread_frac=0.0)
    reverse = forward.model_copy(update={"seq": 1, "speed_mps": -0.3, "left": forward.left.model_copy(update={
        "mean_torque_nm": -forward.left.mean_torque_nm, "median_nm": -forward.left.median_nm,
        "q1_nm": -forward.left.q3_nm, "q3_nm": -forward.left.q1_nm,
        "whisker_low_nm": -forward.left.whisker_high_nm, "whisker_high_nm": -forward.left.whisker_low_nm})})
    state.apply_batch([forward, reverse], 1.0)
    (group,) = state.run_stats("run-a").groups
    assert (group.speed_low_mps, group.count) == (pytest.approx(0.30), 2)
    assert group.left.mean_torque_nm == pytest.approx(0.07 * 0.075 * 52.97)  # R C_r N, N m
    assert group.left.std_torque_nm == pytest.approx(0.0, abs=1e-12)
