"""The wire contract against the Rust codec's own output (the generated
examples of docs/protocol.md) and the committed JSON Schemas."""

import json
import math
import re
import struct

import jsonschema
import pytest

from pilco_bridge import wire
from pilco_bridge.wire import EpisodeRequest, WireError

from conftest import REPO, SCHEMAS


def generated_example(name):
    """(JSON object, bincode bytes) of a worked example of docs/protocol.md."""
    text = (REPO / "docs" / "protocol.md").read_text()
    m = re.search(rf"<!-- generated:example:{re.escape(name)} -->(.*?)<!-- /generated -->", text, re.S)
    assert m, f"docs/protocol.md has no example {name}"
    body = m.group(1)
    js = re.search(r"```json\n(.*?)\n```", body, re.S).group(1)
    layout = re.search(r"```text\n(.*?)```", body, re.S).group(1)
    hexes = []
    for line in layout.splitlines()[1:]:
        m2 = re.match(r"\s*\d+  ((?:[0-9a-f]{2} ?)+)", line)
        if m2:
            hexes.append(m2.group(1).replace(" ", ""))
    data = bytes.fromhex("".join(hexes))
    n = int(re.search(r"\((\d+) bytes\)", layout).group(1))
    assert len(data) == n
    return json.loads(js), data


def schema(type_name):
    return json.loads((SCHEMAS / f"pilco.{type_name}.v1.json").read_text())


def test_episode_request_in_both_encodings_as_rust_writes_them():
    obj, data = generated_example("EpisodeRequest")
    want = EpisodeRequest(**obj)
    got_b = wire.decode_episode_request(wire.encoding("EpisodeRequest", wire.BINCODE_MIME), data)
    got_j = wire.decode_episode_request(wire.encoding("EpisodeRequest"), json.dumps(obj).encode())
    assert got_b == want == got_j


def test_action_in_both_encodings_as_rust_writes_them():
    obj, data = generated_example("ActionMsg")
    got_b = wire.decode_action(wire.encoding("ActionMsg", wire.BINCODE_MIME), data, 1)
    got_j = wire.decode_action("application/json;pilco/ActionMsg/v1", json.dumps(obj).encode(), 1)
    assert got_b == got_j == wire.ActionMsg(**obj)


def test_sent_messages_are_the_rust_json_and_fit_the_schemas():
    obj, _ = generated_example("StateMsg")
    sent = json.loads(wire.state_msg(obj["episode"], obj["step"], obj["t_secs"], obj["x"], 2))
    assert sent == obj
    jsonschema.validate(sent, schema("StateMsg"))
    obj, _ = generated_example("RolloutMsg")
    req = EpisodeRequest(obj["episode"], obj["policy_version"], len(obj["actions_applied"]),
                         "policy", 0)
    sent = json.loads(wire.rollout_msg(req, obj["states"], obj["actions_applied"],
                                       obj["late_steps"], obj["step_costs"], 2, 1))
    assert sent["states"] == obj["states"] and sent["step_costs"] == obj["step_costs"]
    assert math.isclose(sent["cost"], obj["cost"])
    jsonschema.validate(sent, schema("RolloutMsg"))
    status = json.loads(wire.status_msg("pilco-gym", "rollout", 1.5, episode=2))
    jsonschema.validate(status, schema("StatusMsg"))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_refused_naming_the_field(bad):
    with pytest.raises(WireError, match=r"field `x\[1\]` is not finite"):
        wire.state_msg(0, 0, 0.0, [1.0, bad], 2)
    with pytest.raises(WireError, match="field `t_secs` is not finite"):
        wire.state_msg(0, 0, bad, [1.0, 2.0], 2)
    req = EpisodeRequest(0, 0, 1, "random", 0)
    with pytest.raises(WireError, match=r"field `states\[1\]\[0\]` is not finite"):
        wire.rollout_msg(req, [[0.0], [bad]], [[0.0]], 0, [1.0, 1.0], 1, 1)
    with pytest.raises(WireError, match=r"field `step_costs\[0\]` is not finite"):
        wire.rollout_msg(req, [[0.0], [0.0]], [[0.0]], 0, [bad, 1.0], 1, 1)
    # Received: Python's json accepts NaN text; the decoder does not.
    text = '{"episode": 0, "step": 0, "policy_version": 0, "u": [NaN]}'.encode()
    with pytest.raises(WireError, match=r"field `u\[0\]` is not finite"):
        wire.decode_action(wire.encoding("ActionMsg"), text, 1)
    data = struct.pack("<QIQQd", 0, 0, 0, 1, bad)
    with pytest.raises(WireError, match=r"field `u\[0\]` is not finite"):
        wire.decode_action(wire.encoding("ActionMsg", wire.BINCODE_MIME), data, 1)
    # The JSON writer itself refuses, whatever the caller forgot to check.
    with pytest.raises(WireError, match="cannot encode as JSON"):
        wire.dumps({"x": [bad]})


@pytest.mark.parametrize("enc, payload, reason", [
    ("application/json;pilco/ActionMsg/v2", b"{}", "wrong schema version: expected v1, found v2"),
    ("application/json;pilco/StateMsg/v1", b"{}", "wrong message type: expected ActionMsg"),
    ("application/json", b"{}", "has no schema tag"),
    ("text/plain;pilco/ActionMsg/v1", b"{}", "unknown encoding"),
    ("application/json;pilco/ActionMsg/v1", b"{", "malformed JSON payload of ActionMsg"),
    ("application/json;pilco/ActionMsg/v1", b'{"episode": 0, "step": 0, "u": [1.0]}',
     "missing field `policy_version`"),
    ("application/json;pilco/ActionMsg/v1", b'{"episode": -1, "step": 0, "policy_version": 0, "u": [1.0]}',
     "field `episode` is out of range"),
    ("application/json;pilco/ActionMsg/v1", b'{"episode": 0, "step": 0, "policy_version": 0, "u": [1.0, 2.0]}',
     "field `u` has the wrong dimension: expected 1, found 2"),
    ("application/json;pilco/ActionMsg/v1", b'{"episode": 0, "step": 0, "policy_version": 0, "u": []}',
     "field `u` is empty"),
    ("application/octet-stream;pilco/ActionMsg/v1", b"\x00" * 27, "malformed bincode payload"),
])
def test_malformed_actions_are_refused_with_the_reason(enc, payload, reason):
    with pytest.raises(WireError, match=re.escape(reason)):
        wire.decode_action(enc, payload, 1)


def test_malformed_requests_are_refused_with_the_reason():
    enc = wire.encoding("EpisodeRequest")
    ok = {"episode": 1, "policy_version": 0, "horizon": 5, "mode": "random", "seed": 3}
    assert wire.decode_episode_request(enc, json.dumps(ok).encode()).horizon == 5
    for change, reason in [({"horizon": 0}, "horizon` is out of range"),
                           ({"mode": "sometimes"}, "field `mode`"),
                           ({"seed": 1.5}, "field `seed` is not an integer")]:
        with pytest.raises(WireError, match=re.escape(reason)):
            wire.decode_episode_request(enc, json.dumps({**ok, **change}).encode())
    bad_variant = struct.pack("<QQIIQ", 1, 0, 5, 7, 3)
    with pytest.raises(WireError, match="mode variant 7"):
        wire.decode_episode_request(wire.encoding("EpisodeRequest", wire.BINCODE_MIME), bad_variant)


def test_names_are_key_chunks():
    assert wire.Keys("valve-1").alive("py-valve") == "pilco/valve-1/alive/py-valve"
    for bad in ["", "a/b", "a*", "a b", "@x", "x" * 129]:
        with pytest.raises(WireError):
            wire.Keys(bad)
