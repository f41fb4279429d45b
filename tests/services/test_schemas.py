"""The wire contract: strict validation, the binary torque layout, key helpers, schema files in sync."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from schemas import (
    keys,
    ErrorReply,
    GridReply,
    Pose,
    TerrainObservation,
    TorqueBatch,
    WireError,
    check_key_robot,
    decode_json,
)
from schemas.generate import stale_files
from schemas.robot import TORQUE_HEADER, MapToOdom
from services.mapper.synthetic import synthetic_observation


def _obs(**kw) -> TerrainObservation:
    kw.setdefault("label", "tar_road")
    kw.setdefault("cr", 0.02)
    return synthetic_observation("r1", "run-1", 7, [(0.0, 0.0), (0.2, 0.0)], **kw)


def test_schema_files_match_models():
    assert stale_files() == []


@pytest.mark.parametrize("change", [
    {"probabilities": {"Not A Label": "x"}},  # a key no pattern matches, and a string value
    {"probabilities": {"sand": 0.5, "t" * 60: 0.5}},
    {"schema_version": True},
])
def test_the_json_schema_refuses_what_pydantic_refuses(change):
    """The checked-in JSON Schema is the contract other languages validate against: it must refuse
    what the models refuse (a dict with patterned keys is closed, the version a strict integer).
    One difference JSON Schema cannot express: its "integer" is any number without a fraction, so
    it takes ``1.0`` for an integer field, which the strict models refuse."""
    import jsonschema_rs

    from schemas.generate import JSON_DIR

    validator = jsonschema_rs.validator_for(json.loads((JSON_DIR / "TerrainObservation.schema.json").read_text()))
    doc = json.loads(_obs().to_json_bytes())
    assert validator.is_valid(doc)
    doc.update(change)
    assert not validator.is_valid(doc)
    with pytest.raises(WireError):
        decode_json(TerrainObservation, json.dumps(doc).encode())


def test_observation_round_trips_through_json():
    obs = _obs(probabilities={"tar_road": 0.8, "unknown": 0.2})
    back = decode_json(TerrainObservation, obs.to_json_bytes())
    assert back == obs
    assert back.schema_version == 1


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.update(cr=float("nan")), "cr"),
        (lambda d: d.update(robot_id="R1"), "robot_id"),
        (lambda d: d.update(robot_id="r" * 33), "robot_id"),
        (lambda d: d.update(extra=1), "extra"),
        (lambda d: d.update(seq=-1), "seq"),
        (lambda d: d.update(seq="7"), "seq"),
        (lambda d: d.update(path_odom_m=[]), "path_odom_m"),
        (lambda d: d.update(path_odom_m=[[0.0, 0.0]] * 5000), "path_odom_m"),
        (lambda d: d.update(schema_version=2), "schema_version"),
        (lambda d: d["left"].update(std_torque_nm=-0.1), "left.std_torque_nm"),
    ],
)
def test_observation_field_errors_name_the_field(mutate, field):
    data = json.loads(_obs().to_json_bytes())
    mutate(data)
    with pytest.raises(WireError) as info:
        decode_json(TerrainObservation, json.dumps(data).encode())
    assert info.value.reason == "schema"
    assert info.value.field == field


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(frame_id="r2/odom"), "frame_id must be 'r1/odom'"),
        (lambda d: d.update(label="grass"), "label must be one of"),
        (lambda d: d.update(probabilities={"tar_road": 0.5}), "sum to 1"),
        (lambda d: d.update(t_end_s=-0.0, t_start_s=1.0), "t_end_s"),
    ],
)
def test_observation_consistency_rules(mutate, message):
    data = json.loads(_obs().to_json_bytes())
    mutate(data)
    with pytest.raises(WireError, match=message):
        decode_json(TerrainObservation, json.dumps(data).encode())


@pytest.mark.parametrize(
    ("payload", "reason"),
    [(b"\xff\xfe", "bad_json"), (b"[1, 2]", "bad_json"), (b"{" * 10, "bad_json"), (b" " * 1_048_577, "too_large")],
)
def test_garbage_payloads_are_wire_errors(payload, reason):
    with pytest.raises(WireError) as info:
        decode_json(TerrainObservation, payload)
    assert info.value.reason == reason


def test_map_to_odom_rotates_then_translates():
    tf = MapToOdom(child_frame_id="r1/odom", x_m=10.0, y_m=-2.0, yaw_rad=math.pi / 2)
    out = tf.apply(np.array([[1.0, 0.0], [0.0, 2.0]]))
    np.testing.assert_allclose(out, [[10.0, -1.0], [8.0, -2.0]], atol=1e-12)


def test_pose_frames_follow_rep105_prefixes():
    good = dict(robot_id="r7", run_id="a", seq=0, time_s=0.0, frame_id="r7/odom", child_frame_id="r7/base_link",
                x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=0.1, yaw_rate_radps=0.0, distance_since_fix_m=0.0)
    assert Pose(**good).child_frame_id == "r7/base_link"
    with pytest.raises(WireError, match="child_frame_id"):
        decode_json(Pose, json.dumps({**good, "child_frame_id": "base_link"}).encode())
    with pytest.raises(WireError) as info:
        decode_json(Pose, json.dumps({**good, "covariance": [0.0] * 35}).encode())
    assert info.value.field == "covariance"


def test_torque_batch_binary_layout_is_the_documented_header():
    torque = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], dtype=np.float32)
    batch = TorqueBatch(robot_id="r1", run_id="run-1", seq=9, start_time_s=2.5, sample_period_s=0.0005,
                        signal="rtob", torque_nm=torque)
    raw = batch.to_bytes()
    assert TORQUE_HEADER.size == 40
    assert len(raw) == 40 + 2 + 5 + 3 * 2 * 4
    magic, version, dtype, n_robot, n_run, seq, t0, dt, n, signal = struct.unpack_from("<4sBBBBQddIB", raw)
    assert (magic, version, dtype, n_robot, n_run, seq, t0, dt, n, signal) == (
        b"RMTQ", 1, 1, 2, 5, 9, 2.5, 0.0005, 3, 1)
    assert raw[40:47] == b"r1run-1"
    np.testing.assert_array_equal(np.frombuffer(raw, "<f4", offset=47).reshape(3, 2), torque)
    back = TorqueBatch.from_bytes(raw)
    assert back.signal == "rtob" and back.seq == 9
    np.testing.assert_array_equal(back.torque_nm, torque)
    wide = TorqueBatch(**{**batch.model_dump(), "torque_nm": torque.astype(np.float64)})
    assert len(wide.to_bytes()) == 47 + 3 * 2 * 8


@pytest.mark.parametrize(
    ("corrupt", "field"),
    [
        (lambda b: b"XXXX" + b[4:], "magic"),
        (lambda b: b[:-1], "n_samples"),
        (lambda b: b[:5] + b"\x07" + b[6:], "dtype"),
        (lambda b: b[:40] + b"R1" + b[42:], "robot_id"),
        (lambda b: b[:12], ""),
    ],
)
def test_torque_batch_rejects_corrupt_binary(corrupt, field):
    batch = TorqueBatch(robot_id="r1", run_id="run-1", seq=1, start_time_s=0.0, sample_period_s=0.001,
                        torque_nm=np.zeros((4, 2)))
    with pytest.raises(WireError) as info:
        TorqueBatch.from_bytes(corrupt(batch.to_bytes()))
    assert info.value.field == field


def test_torque_batch_rejects_non_finite_and_bad_shape():
    with pytest.raises(ValueError, match="finite"):
        TorqueBatch(robot_id="r1", run_id="a", seq=0, start_time_s=0, sample_period_s=0.001,
                    torque_nm=np.array([[np.inf, 0.0]]))
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        TorqueBatch(robot_id="r1", run_id="a", seq=0, start_time_s=0, sample_period_s=0.001,
                    torque_nm=np.zeros((4, 3)))


def test_key_helpers_and_robot_match():
    assert keys.robot_key("r1", "observation") == "rollmap/robots/r1/observation"
    assert keys.robot_wildcard("pose") == "rollmap/robots/*/pose"
    assert keys.alive_key("r-2") == "rollmap/robots/r-2/alive"
    assert keys.parse_robot_key("rollmap/robots/r9/status") == ("r9", "status")
    assert keys.parse_run_query_key(keys.run_query_key("run.7")) == "run.7"
    for bad in ("r*", "a/b", "", "-r"):
        with pytest.raises(keys.KeyExprError):
            keys.robot_key(bad, "pose")
    with pytest.raises(keys.KeyExprError):
        keys.robot_key("r1", "telemetry")
    obs = _obs()
    check_key_robot("rollmap/robots/r1/observation", "observation", obs)
    with pytest.raises(WireError) as info:
        check_key_robot("rollmap/robots/r2/observation", "observation", obs)
    assert info.value.reason == "robot_mismatch"
    with pytest.raises(WireError) as info:
        check_key_robot("rollmap/robots/r1/pose", "observation", obs)
    assert info.value.reason == "bad_key"


@pytest.mark.parametrize("key", ["rollmap/robots/r1\n/alive", "rollmap/robots/r1/alive\n",
                                 "rollmap/map/q/run/run-a\n"])
def test_an_id_with_a_final_newline_is_refused_as_pydantic_refuses_it(key):
    """Python's ``$`` matches before a final newline; pydantic's patterns do not, so a key check that
    let ``r1\n`` through admitted a robot no reply model could then hold."""
    assert not keys.valid_robot_id("r1\n") and not keys.valid_run_id("run-a\n")
    with pytest.raises(keys.KeyExprError):
        keys.parse_run_query_key(key) if "/q/run/" in key else keys.parse_robot_key(key)


def test_grid_reply_shape_and_error_reply():
    GridReply(layer="p:sand", resolution_m=0.25, origin_x_m=0, origin_y_m=0, width=2, height=1, labels=(),
              values=(0.1, None))
    with pytest.raises(ValueError, match="width \\* height"):
        GridReply(layer="cr_mean", resolution_m=0.25, origin_x_m=0, origin_y_m=0, width=2, height=2, labels=(),
                  values=(0.1,))
    with pytest.raises(ValueError):
        GridReply(layer="elevation", resolution_m=0.25, origin_x_m=0, origin_y_m=0, width=0, height=0, labels=(),
                  values=())
    assert json.loads(ErrorReply(error="bad bbox", field="bbox").to_json_bytes())["field"] == "bbox"
