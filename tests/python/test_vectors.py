"""The Rust-written wire test vectors (tests/vectors/) decode in Python to the values index.json
describes, re-encode byte for byte, and the messages among them decode through `fowm.protocol`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from fowm import errors
from fowm.protocol import array_from_wire, decode, encode, space_from_wire

VECTORS = Path(__file__).resolve().parents[1] / "vectors"
INDEX = json.loads((VECTORS / "index.json").read_text())["vectors"]


def to_json(value):
    """The index.json form of a decoded value (see clients/proto/tests/vectors.rs)."""
    if isinstance(value, dict):
        return {"$map": [[to_json(k), to_json(v)] for k, v in value.items()]}
    if isinstance(value, (bytes, bytearray)):
        return {"$bin": bytes(value).hex()}
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return {"$float": value if math.isfinite(value) else ("NaN" if math.isnan(value) else ("inf" if value > 0 else "-inf"))}
    if isinstance(value, list):
        return [to_json(v) for v in value]
    raise TypeError(type(value))


def load(name: str):
    return decode((VECTORS / f"{name}.msgpack").read_bytes())


@pytest.mark.parametrize("vector", INDEX, ids=[v["name"] for v in INDEX])
def test_decodes_to_the_described_value_and_reencodes_byte_for_byte(vector):
    raw = (VECTORS / vector["file"]).read_bytes()
    value = decode(raw)
    assert to_json(value) == vector["value"]
    assert encode(value) == raw


def test_messages_decode_through_the_protocol_module():
    spec = load("make_reply_all")["spec"]
    space = space_from_wire(spec["observation_space"])
    assert isinstance(space, gym.spaces.Dict)
    assert space["rgb"].dtype == np.uint8 and space["rgb"].shape == (3, 2, 2)
    np.testing.assert_array_equal(space["state"].high, np.array([1.0, 2.0, 1.5, 0.85], np.float32))
    state_space = space_from_wire(load("make_reply_state")["spec"]["observation_space"])
    assert np.isinf(state_space.low).all() and state_space.dtype == np.float32

    step = load("step_reply_all")
    rgb = array_from_wire(step["obs"]["rgb"])
    np.testing.assert_array_equal(rgb, np.arange(12, dtype=np.uint8).reshape(3, 2, 2))
    assert not rgb.flags.writeable, "decoded without a copy, so read-only"
    assert step["terminated"] is True and step["info"]["is_success"] is True

    batch = load("batch_reply")["results"]
    assert [sorted(r) for r in batch] == [["ok"], ["ok"], ["error"]]
    assert batch[0]["ok"]["reward"] == -0.375 and "reward" not in batch[1]["ok"]
    np.testing.assert_array_equal(array_from_wire(load("render_reply")["rgb"]).shape, (3, 2, 2))
    assert load("reset_request")["seed"] == 2**64 - 1


@pytest.mark.parametrize("vector", [v for v in INDEX if v["name"].startswith("error_")], ids=lambda v: v["name"])
def test_every_error_code_maps_to_its_exception(vector):
    body = load(vector["name"])
    error = errors.error_from_reply(body)
    assert error.code == body["code"]
    assert type(error) is not errors.ServerError, f"no exception class for {body['code']}"
    assert isinstance(error, errors.ServerError)


def test_the_caller_attachment_encodes_as_the_vector():
    from fowm.client import _Secret

    secret = _Secret("0123456789abcdef0123456789abcdef")
    assert secret.attachment(10.0) == (VECTORS / "caller_attachment.msgpack").read_bytes()
    assert secret.attachment(10.0, 42) == (VECTORS / "caller_attachment_numbered.msgpack").read_bytes()
    assert secret.attachment(10.0, 0) == secret.attachment(10.0)
    assert "0123" not in repr(secret) and "0123" not in str(secret)


def test_ids_in_messages_are_32_hex_digits():
    from fowm.protocol import Keys, check_env_id

    env_id = load("make_reply_state")["env_id"]
    assert check_env_id(env_id) == env_id and len(env_id) == 32
    assert [item["env_id"] for item in load("batch_request")["items"]] == [f"{i:032x}" for i in (1, 2, 3)]
    assert all(check_env_id(e["env_id"]) for e in load("status_reply")["envs"])
    assert "hosted" in load("status_reply")
    for bad in (7, "7", "ABCDEF00000000000000000000000000", "0000000000000000000000000000000g"):
        with pytest.raises(ValueError):
            check_env_id(bad)
    keys = Keys("ns")
    assert keys.env_op("S", env_id, "step") == f"ns/srv/S/env/{env_id}/step"
    assert keys.alive_any() == "ns/alive/*/*" and keys.alive_of("S") == "ns/alive/S/*"
    assert keys.server_of_alive_key(keys.alive("S", "ab12")) == ("S", "ab12")
    assert keys.server_of_alive_key("ns/alive/S") is None
    assert keys.server_of_key(keys.env_op("S", env_id, "step")) == "S"
    assert keys.server_of_key("ns/srv/S") is None and keys.server_of_key("other/srv/S/info") is None


@pytest.mark.parametrize("code,cls", [("timeout", errors.Timeout), ("unavailable", errors.Unavailable)])
def test_a_servers_timeout_and_unavailable_replies_are_the_client_side_classes_too(code, cls):
    error = errors.error_from_reply({"code": code, "message": "queued work dropped"})
    assert isinstance(error, cls) and isinstance(error, errors.ServerError)
    assert error.code == code and "queued work dropped" in str(error)


def test_every_wire_error_code_has_its_exception_class():
    # ERROR_CODES comes from the Rust side (fowm/_wire.py, generated by `make constants`).
    from fowm._wire import ERROR_CODES
    assert set(errors._BY_CODE) == set(ERROR_CODES)
