"""What the mapper does at its limits: torques too large for its sums, more terrains than the map
holds, a restart with labels that carry no evidence, an observation beyond the drift limit, a
batch whose fusion fails, an implausible observation (consumed and acknowledged) and a run with more
gaps than one acknowledgement lists. Pure `MapState` and a real `MapStore` on a SQLite file, plus the worker's
own batch path (`MapperService.apply_items`, which needs no Zenoh session), each with its own
metrics registry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from schemas import keys
from schemas.base import MAX_LABELS, WireError, decode_json
from schemas.map import MAX_ACK_INTERVALS, DriftSettings, MapMeta, ObservationAck
from schemas.robot import MAX_WHEEL_TORQUE_NM, TerrainObservation
from services.mapper.grid import TerrainGrid
from services.mapper.mapstate import MapState
from services.mapper.plausibility import MIN_CR
from services.mapper.service import MapperService, MapperSettings
from services.mapper.store import MapStore
from services.mapper.synthetic import synthetic_observation
from services.metrics import Registry

DRIFT = DriftSettings(reference_distance_m=200.0, max_distance_m=1000.0)


def _state() -> MapState:
    return MapState(TerrainGrid(0.25), DRIFT)


def _payload(**wheel_changes) -> bytes:
    doc = json.loads(synthetic_observation("r1", "run-a", 0, [(0.0, 0.1), (1.0, 0.1)], label="tar_road",
                                           cr=0.02).to_json_bytes())
    doc["left"].update(wheel_changes)
    return json.dumps(doc).encode()


@pytest.mark.parametrize("field", ["mean_torque_nm", "std_torque_nm", "q3_nm", "eccentricity_nm"])
def test_a_torque_beyond_the_bound_is_refused_naming_its_field(tmp_path: Path, field: str):
    """1e200 N*m squared overflowed the run statistics' sums and stopped the worker; the schema now
    refuses any wheel torque figure past MAX_WHEEL_TORQUE_NM (N*m), on both decoding paths."""
    with pytest.raises(WireError) as exc:
        decode_json(TerrainObservation, _payload(**{field: 1e200}))
    assert exc.value.reason == "schema" and f"left.{field}" in str(exc.value)
    service = MapperService(None, MapperSettings(db_path=str(tmp_path / "map.sqlite")), registry=Registry())
    try:
        assert service.decode(keys.robot_key("r1", "observation"), _payload(**{field: 1e200})) is None
        at_bound = service.decode(keys.robot_key("r1", "observation"), _payload(**{field: MAX_WHEEL_TORQUE_NM}))
        assert getattr(at_bound.left, field) == MAX_WHEEL_TORQUE_NM
        assert dict(service.rejected.values()) == {(("reason", "schema"),): 1.0}
    finally:
        service.store.close()


def _many_labels(seq: int, names: list[str]):
    return synthetic_observation("r1", "run-a", seq, [(seq * 1.0, 0.1), (seq * 1.0 + 0.2, 0.1)], label=names[0],
                                 cr=0.02, probabilities={name: 1.0 / len(names) for name in names})


def test_labels_past_the_map_limit_are_refused_acknowledged_and_the_map_stays_answerable():
    """Three observations bring 30 new terrains each: the third would take the map to 90 labels,
    past MAX_LABELS (64), which every cell's probabilities and MapMeta would then fail."""
    state = _state()
    batches = [[_many_labels(seq, [f"t{seq}_{k}" for k in range(30)])] for seq in range(3)]
    results = [state.apply_batch(batch, 10.0) for batch in batches]
    assert [r.label_overflow for r in results] == [0, 0, 1]
    assert [len(r.applied) for r in results] == [1, 1, 0]
    assert len(state.grid.labels) == 60 <= MAX_LABELS
    # the refused one is acknowledged: re-sending cannot make it fit, so the outbox may forget it
    assert state.progress[("r1", "run-a")].last_seq == 2 and results[2].progress == {("r1", "run-a")}
    assert MapMeta.model_validate_json(state.meta().to_json_bytes()).labels == tuple(state.grid.labels)
    for ix, iy in results[0].cells:
        probabilities = state.cell_model(ix, iy, state.grid.get(ix, iy)).probabilities
        assert len(probabilities) == 60 and math.isclose(sum(probabilities.values()), 1.0)
    # an observation of terrains the map knows still fits
    assert state.apply_batch([_many_labels(3, ["t0_0", "t1_5"])], 11.0).applied == [("r1", "run-a", 3)]


def test_an_observation_beyond_the_drift_limit_takes_no_label_slot():
    """It is placed in no cell, so its new label never reaches the map: in one batch with a valid
    observation that brings the 64th label, the valid one is fused, as it is when applied alone."""
    state = _state()
    state.apply_batch([_many_labels(0, [f"t{k}" for k in range(MAX_LABELS - 1)])], 10.0)
    drifted = synthetic_observation("r2", "run-b", 0, [(5.0, 0.1)], label="lava", cr=0.3, distance_since_fix_m=2000.0)
    valid = synthetic_observation("r2", "run-b", 1, [(6.0, 0.1)], label="gravel", cr=0.045)
    result = state.apply_batch([drifted, valid], 11.0)
    assert (result.label_overflow, result.discarded, len(result.applied)) == (0, 1, 2)
    assert len(state.grid.labels) == MAX_LABELS and "lava" not in state.grid.labels
    assert state.grid.get(24, 0).evidence == {"gravel": 1.0}


def test_windows_labelled_unknown_add_c_r_and_count_but_no_class_evidence():
    """A robot without a classifier sends {unknown: 1}, and a surface outside the library comes as
    label unknown with some mass on known terrains: neither turns a grass cell into unknown or sand,
    and no cell ever holds evidence for unknown."""
    state = _state()
    path = [(0.1, 0.1)]
    state.apply_batch([synthetic_observation("r1", "a", 0, path, label="grass", cr=0.07)], 1.0)
    state.apply_batch([synthetic_observation("r2", "b", 0, path, label="unknown", cr=0.01),
                       synthetic_observation("r2", "b", 1, path, label="unknown", cr=0.01,
                                             probabilities={"unknown": 0.55, "sand": 0.45}),
                       synthetic_observation("r2", "b", 2, path, label="grass", cr=0.07,
                                             probabilities={"grass": 0.8, "unknown": 0.2})], 2.0)
    cell = state.grid.get(0, 0)
    assert cell.evidence == pytest.approx({"grass": 1.8}) and cell.label() == "grass"
    assert cell.count == 4 and cell.cr_mean == pytest.approx((0.07 + 0.01 + 0.01 + 0.07) / 4)
    assert "unknown" not in state.grid.labels and "sand" not in state.grid.labels


def test_a_restart_keeps_the_label_list_and_so_every_cell(tmp_path: Path):
    """A label with p = 0 carries no evidence, so a label list rebuilt from evidence lost it and
    re-ordered the rest, changing probabilities and the label layer's indices after a restart."""
    path = tmp_path / "map.sqlite"
    store = MapStore(path)
    state = store.load(0.25, DRIFT)
    for seq, probabilities in enumerate(({"tar_road": 1.0, "grass": 0.0}, {"sand": 1.0}, {"gravel": 1.0})):
        label = max(probabilities, key=probabilities.get)
        obs = synthetic_observation("r1", "run-a", seq, [(0.1 + 0.25 * seq, 0.1)], label=label, cr=0.02,
                                    probabilities=probabilities)
        store.commit(state, state.apply_batch([obs], 10.0 + seq))
    before_labels = list(state.grid.labels)
    before_grid = state.dense(None, "label").values
    before_cells = [state.cell_model(ix, iy, s) for (ix, iy), s in state.grid.iter_box(-10, -10, 10, 10)]
    store.close()
    store = MapStore(path)
    reloaded = store.load(0.25, DRIFT)
    store.close()
    assert before_labels == list(reloaded.grid.labels) == ["tar_road", "grass", "sand", "gravel"]
    assert reloaded.dense(None, "label").values == before_grid == (0.0, 2.0, 3.0)
    assert [reloaded.cell_model(ix, iy, s) for (ix, iy), s in reloaded.grid.iter_box(-10, -10, 10, 10)] == before_cells
    # the first cell: tar road's evidence 1 plus the prior 1 over four labels: (1 + 1) / (1 + 4)
    assert before_cells[0].probabilities == pytest.approx({"tar_road": 0.4, "grass": 0.2, "sand": 0.2, "gravel": 0.2})


def test_beyond_the_drift_limit_an_observation_is_applied_once_and_counted_as_not_mapped(tmp_path: Path):
    """It enters the run statistics but no cell: counted in observations_applied and in not_mapped,
    never among the rejects."""
    service = MapperService(None, MapperSettings(db_path=str(tmp_path / "map.sqlite")), registry=Registry())
    try:
        far = synthetic_observation("r1", "run-a", 0, [(5.0, 5.0)], label="sand", cr=0.1, distance_since_fix_m=5000.0)
        near = synthetic_observation("r1", "run-a", 1, [(0.0, 0.1)], label="sand", cr=0.1)
        result = service.apply_items([(keys.robot_key("r1", "observation"), o.to_json_bytes()) for o in (far, near)])
        stats = service.fleet_stats()
        assert (len(result.applied), result.discarded) == (2, 1)
        assert (stats.observations_applied, stats.not_mapped, stats.rejected, stats.cell_count) == (2, 1, {}, 1)
        assert service.state.runs["run-a"].observations == 2
    finally:
        service.store.close()


def test_a_batch_whose_fusion_fails_is_counted_not_stored_and_the_worker_goes_on(tmp_path: Path, monkeypatch):
    """A fault inside fusion (injected here; every known input that caused one is now refused by the
    schema) must not stop the worker: the batch is counted as internal_error, the map is reloaded
    from the database, so it holds exactly what is stored, and the next batch is applied."""
    service = MapperService(None, MapperSettings(db_path=str(tmp_path / "map.sqlite")), registry=Registry())
    key = keys.robot_key("r1", "observation")
    try:
        first = synthetic_observation("r1", "run-a", 0, [(0.0, 0.1)], label="sand", cr=0.1)
        service.apply_items([(key, first.to_json_bytes())])
        real_fuse = TerrainGrid.fuse

        def failing_fuse(*args, **kwargs):
            raise OverflowError("injected")

        monkeypatch.setattr(TerrainGrid, "fuse", failing_fuse)
        second = synthetic_observation("r1", "run-a", 1, [(1.0, 0.1)], label="sand", cr=0.1)
        assert service.apply_items([(key, second.to_json_bytes())]).applied == []
        assert dict(service.rejected.values()) == {(("reason", "internal_error"),): 1.0}
        # reloaded: seq 1 is not marked applied, so its re-send is applied once the fault is gone
        assert service.state.progress[("r1", "run-a")].last_seq == 0 and service.state.grid.cell_count == 1
        monkeypatch.setattr(TerrainGrid, "fuse", real_fuse)
        assert service.apply_items([(key, second.to_json_bytes())]).applied == [("r1", "run-a", 1)]
        assert service.fleet_stats().observations_applied == 2 and service.state.grid.cell_count == 2
    finally:
        service.store.close()


def test_an_implausible_observation_is_consumed_and_acknowledged_with_the_intervals_above(tmp_path: Path):
    """Seq 1's C_r is below MIN_CR: refused (counted implausible), yet its seq is consumed, stored,
    and acknowledged, so seqs 0-2 are acknowledged as one contiguous run while seq 4 beyond the gap
    at 3 is acknowledged as the interval [4, 4]. A re-send of seq 1 is refused again and has its run
    acknowledged again (it is a duplicate of a consumed seq)."""
    key = keys.robot_key("r1", "observation")
    db = tmp_path / "map.sqlite"
    service = MapperService(None, MapperSettings(db_path=str(db)), registry=Registry())
    try:
        payloads = {seq: synthetic_observation("r1", "run-a", seq, [(seq * 1.0, 0.1)], label="sand",
                                               cr=MIN_CR - 0.05 if seq == 1 else 0.1).to_json_bytes()
                    for seq in (0, 1, 2, 4)}
        result = service.apply_items([(key, body) for body in payloads.values()])
        assert [seq for _, _, seq in result.applied] == [0, 2, 4]
        assert dict(service.rejected.values()) == {(("reason", "implausible"),): 1.0}
        (ack,) = [decode_json(ObservationAck, body) for _, body in service._ack_messages(result.progress)]
        assert (ack.acked_seq, ack.above, ack.missing) == (2, ((4, 4),), 1)
        again = service.apply_items([(key, payloads[1])])
        assert again.applied == [] and again.acknowledge == {("r1", "run-a")}
        assert dict(service.rejected.values())[(("reason", "implausible"),)] == 2.0
    finally:
        service.store.close()
    reopened = MapStore(db)
    try:
        progress = reopened.load(0.25, DRIFT).progress[("r1", "run-a")]
        assert (progress.last_seq, progress.observations, progress.above) == (2, 3, [[4, 4]])
    finally:
        reopened.close()


def test_a_run_with_more_gaps_than_one_ack_holds_is_acknowledged_in_several(tmp_path: Path):
    """Seq 0 and every even seq up to 2 * 150 missing: 150 intervals above acked_seq -1, in
    ceil(150 / MAX_ACK_INTERVALS) messages that together cover every stored seq."""
    service = MapperService(None, MapperSettings(db_path=str(tmp_path / "map.sqlite")), registry=Registry())
    try:
        service.state.apply_batch([synthetic_observation("r1", "run-a", 2 * k + 1, [(k * 1.0, 0.1)], label="sand",
                                                         cr=0.1) for k in range(150)], 1.0)
        acks = [decode_json(ObservationAck, body) for _, body in service._ack_messages([("r1", "run-a")])]
        assert len(acks) == math.ceil(150 / MAX_ACK_INTERVALS) == 3
        assert all(a.acked_seq == -1 and a.missing == 150 for a in acks)
        assert [lo for a in acks for lo, hi in a.above if lo == hi] == [2 * k + 1 for k in range(150)]
    finally:
        service.store.close()
