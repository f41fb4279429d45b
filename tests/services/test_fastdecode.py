"""The fast observation decoder accepts exactly what the pydantic model accepts, with equal values.

Valid observations and every single-field mutation of them that a broken or hostile robot could
send (wrong types, out-of-range and non-finite numbers, bad patterns, a trailing newline, missing
and unknown fields, oversized arrays, inconsistent labels) go through both decoders.
"""

from __future__ import annotations

import copy
import json

import msgspec
import pytest

from schemas.base import WireError, decode_json
from schemas.fastdecode import FastDecoder, UnsupportedModel
from schemas.robot import TerrainObservation, TorqueBatch
from services.mapper.synthetic import synthetic_observation

DECODER = FastDecoder(TerrainObservation)

REPLACEMENTS = (None, True, False, 0, -1, 1, 1.5, -0.5, 2.5, 1e308, -1e308, 2**63, "", "x", "B1", "r1\n",
                "a" * 70, [], [1.0, 2.0], {}, {"x": 1})


def _valid() -> list[dict]:
    plain = synthetic_observation("r1", "run-a", 3, [(0.0, 0.1), (1.0, 0.1)], label="tar_road", cr=0.02)
    rich = json.loads(synthetic_observation("r7", "day.2", 12, [(0.0, 0.0), (0.5, 0.1), (1.0, 0.3)], label="grass",
                                            cr=0.07, probabilities={"grass": 0.7, "sand": 0.2, "unknown": 0.1},
                                            map_to_odom=(3.0, -2.0, 1.0), distance_since_fix_m=40.0)
                      .to_json_bytes())
    rich["spectrum_freq_hz"], rich["spectrum_psd"] = [0.125, 0.25, 0.5], [1e-4, 5e-5, 1e-6]
    rich["left"]["outliers_nm"] = [0.5, -0.2]
    rich["cutoff_hz"] = None
    return [json.loads(plain.to_json_bytes()), rich]


def _leaf_paths(value, path=()):
    if isinstance(value, dict):
        for key, inner in value.items():
            yield from _leaf_paths(inner, path + (key,))
    elif isinstance(value, list) and value:
        for i, inner in enumerate(value):
            yield from _leaf_paths(inner, path + (i,))
    yield path


def _set(doc, path, value):
    out = copy.deepcopy(doc)
    target = out
    for part in path[:-1]:
        target = target[part]
    target[path[-1]] = value
    return out


def _delete(doc, path):
    out = copy.deepcopy(doc)
    target = out
    for part in path[:-1]:
        target = target[part]
    del target[path[-1]]
    return out


def _mutations(doc):
    for path in _leaf_paths(doc):
        if not path:
            continue
        for value in REPLACEMENTS:
            yield _set(doc, path, value)
        if isinstance(path[-1], str):
            yield _delete(doc, path)
            parent = _delete(doc, path)
            yield _set(parent, path[:-1] + ("extra_field",), 1.0) if len(path) > 1 else {**doc, "extra_field": 1.0}


def _raw_payloads(doc):
    text = json.dumps(doc)
    yield text.replace('"cr": 0.02', '"cr": NaN', 1).encode()
    yield text.replace('"speed_mps": 0.2', '"speed_mps": 1e999', 1).encode()
    yield text.replace('"speed_mps": 0.2', '"speed_mps": Infinity', 1).encode()
    yield text.replace('"seq": 3', '"seq": 3.0', 1).encode()
    yield text.replace('"seq": 3', '"seq": 3, "seq": 4', 1).encode()  # duplicate key
    yield text[:-5].encode()
    yield (text + " []").encode()
    yield b"[" + text.encode() + b"]"
    yield text.encode("utf-16")
    for key in ("Sand", "sand!", "sand\n", "_sand", "s" * 49):  # a class name breaking the label pattern
        yield text.replace('"probabilities": {"tar_road": 1.0}',
                           f'"probabilities": {{"tar_road": 0.9, {json.dumps(key)}: 0.1}}', 1).encode()


def _outcome(decode, payload):
    try:
        return decode(payload)
    except (msgspec.DecodeError, ValueError, WireError):
        return None


def _cases():
    for doc in _valid():
        yield json.dumps(doc).encode()
        for mutated in _mutations(doc):
            yield json.dumps(mutated).encode()
        yield from _raw_payloads(doc)


def test_same_acceptance_and_values_as_pydantic():
    """The fast path accepts exactly what pydantic accepts, with the same values (``schema_version``
    is a strict integer: as ``Literal[1]`` pydantic also took ``true``, since True == 1 in Python)."""
    accepted = refused = 0
    for payload in _cases():
        slow = _outcome(lambda p: TerrainObservation.model_validate_json(p), payload)
        fast = _outcome(DECODER.decode_struct, payload)
        assert (fast is None) == (slow is None), payload[:400]
        if fast is not None:
            assert json.loads(msgspec.json.encode(fast)) == json.loads(slow.model_dump_json()), payload[:400]
            accepted += 1
        else:
            refused += 1
    assert accepted >= 550 and refused >= 2500  # the corpus exercises both sides


@pytest.mark.parametrize("payload", [b"\x00garbage", b'{"schema_version": 1}', json.dumps(
    {**_valid()[0], "probabilities": {"sand": 1.0}}).encode()])
def test_refusals_are_pydantics_wire_errors(payload):
    with pytest.raises(WireError) as fast:
        DECODER(payload)
    with pytest.raises(WireError) as slow:
        decode_json(TerrainObservation, payload)
    assert (fast.value.reason, fast.value.field, str(fast.value)) == (slow.value.reason, slow.value.field,
                                                                       str(slow.value))


def test_models_it_cannot_mirror_are_refused_when_built():
    with pytest.raises(UnsupportedModel, match="constraint"):  # its torque array has a custom validator
        FastDecoder(TorqueBatch)
