"""Sender checks: the tag, the attachment, and the node's rules (the same
as the Rust bus::auth; the worked example is docs/protocol.md's)."""

import pytest

from pilco_bridge import auth

SECRET = bytes(range(32))
KEY = "pilco/valve-1/state"


def test_round_trip():
    att = auth.attachment(SECRET, KEY, "sim-valve", b'{"x":1}')
    assert att.startswith("pilco-auth/1 node=sim-valve tag=")
    assert auth.verify(SECRET, KEY, "sim-valve", b'{"x":1}', att.encode()) == "sim-valve"
    assert auth.claimed_sender(att.encode()) == "sim-valve"
    assert auth.claimed_sender(None) == "unsigned"


@pytest.mark.parametrize("secret,key,owner,payload,why", [
    (bytes(32), KEY, "sim-valve", b'{"x":1}', "does not verify"),
    (SECRET, "pilco/valve-2/state", "sim-valve", b'{"x":1}', "does not verify"),
    (SECRET, KEY, "sim-valve", b'{"x":2}', "does not verify"),
    (SECRET, KEY, "learner", b'{"x":1}', "does not own"),
])
def test_wrong_secret_key_payload_or_owner_is_rejected(secret, key, owner, payload, why):
    att = auth.attachment(SECRET, KEY, "sim-valve", b'{"x":1}').encode()
    with pytest.raises(auth.AuthError, match=why):
        auth.verify(secret, key, owner, payload, att)


def test_unsigned_and_malformed_are_rejected():
    with pytest.raises(auth.AuthError, match="unsigned"):
        auth.verify(SECRET, KEY, "sim-valve", b"", None)
    for bad in [b"pilco-auth/2 node=a tag=00", b"pilco-auth/1 node=a", b"\xff"]:
        with pytest.raises(auth.AuthError, match="malformed"):
            auth.verify(SECRET, KEY, "sim-valve", b"", bad)
        assert auth.claimed_sender(bad) == "malformed"


def test_the_node_checks_only_with_a_secret():
    off = auth.Auth(None, "sim-valve")
    assert off.sign(KEY, b"p") is None
    off.check(KEY, "learner", b"p", None)  # off: accepted
    on = auth.Auth(SECRET, "sim-valve")
    att = on.sign(KEY, b"p")
    assert att == auth.attachment(SECRET, KEY, "sim-valve", b"p")
    with pytest.raises(auth.AuthError):
        on.check("pilco/valve-1/episode", on.learner, b"p", None)


def test_secrets_parse():
    assert auth.parse_secret(" " + SECRET.hex() + "\n", "t") == SECRET
    for bad in ["abc", "zz" * 32, "00" * 31]:
        with pytest.raises(ValueError, match="64 hex digits"):
            auth.parse_secret(bad, "t")


def test_protocol_md_example():
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[3] / "docs" / "protocol.md").read_text()
    att = auth.attachment(SECRET, "pilco/valve-1/state", "sim-valve",
                          b'{"episode":3,"step":0,"t_secs":0.0,"x":[10.0,0.0]}')
    assert f"<!-- checked:auth-example -->\n```text\n{att}\n```" in doc
