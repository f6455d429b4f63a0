"""The wire contract of docs/protocol.md, in Python: keys, encodings and
the messages a plant handles.

A plant publishes JSON only (``StateMsg``, ``RolloutMsg``, ``StatusMsg``);
it receives ``EpisodeRequest`` and ``ActionMsg`` in either encoding, since
the Rust learner and runner publish bincode by default (protocol.md §3.2:
both have a fixed layout). Every number is checked: NaN and ±inf are
refused with a :class:`WireError` naming the field, before anything is
sent, and a received message that breaks a rule of protocol.md §4.7 is
refused the same way.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence

SCHEMA_VERSION = 1
JSON_MIME = "application/json"
BINCODE_MIME = "application/octet-stream"
MAX_HORIZON = 1_000_000

_NAME_FORBIDDEN = re.compile(r"[/*$?#\s\x00-\x1f\x7f]")


class WireError(ValueError):
    """A message that cannot be sent or was refused; says which field and why."""


def check_name(what: str, name: str) -> str:
    """A run or node name: one Zenoh key chunk (protocol.md §2)."""
    if not name:
        raise WireError(f"{what} name is empty")
    if len(name.encode()) > 128:
        raise WireError(f"{what} name is longer than 128 bytes")
    m = _NAME_FORBIDDEN.search(name)
    if m:
        raise WireError(f"{what} name {name!r} contains the forbidden character {m.group()!r}")
    if name.startswith("@"):
        raise WireError(f"{what} name {name!r} starts with '@', which Zenoh reserves")
    return name


class Keys:
    """The keys of run ``run``: ``pilco/<run>/...``."""

    def __init__(self, run: str):
        self.run = check_name("run", run)
        self.prefix = f"pilco/{run}"
        self.episode = f"{self.prefix}/episode"
        self.state = f"{self.prefix}/state"
        self.action = f"{self.prefix}/action"
        self.rollout = f"{self.prefix}/rollout"
        self.policy = f"{self.prefix}/policy"

    def status(self, node: str) -> str:
        return f"{self.prefix}/status/{check_name('node', node)}"

    def alive(self, node: str) -> str:
        return f"{self.prefix}/alive/{check_name('node', node)}"


def encoding(type_name: str, mime: str = JSON_MIME) -> str:
    """The encoding string of a sample, e.g. ``application/json;pilco/StateMsg/v1``."""
    return f"{mime};pilco/{type_name}/v{SCHEMA_VERSION}"


def finite_vector(field: str, values: Iterable[Any], dim: Optional[int] = None) -> list[float]:
    """``values`` as a list of finite floats, ``dim`` long if given."""
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError) as e:
        raise WireError(f"field `{field}` is not a list of numbers: {e}") from None
    if not out:
        raise WireError(f"field `{field}` is empty")
    if dim is not None and len(out) != dim:
        raise WireError(
            f"field `{field}` has the wrong dimension: expected {dim}, found {len(out)}"
        )
    for i, v in enumerate(out):
        if not math.isfinite(v):
            raise WireError(f"field `{field}[{i}]` is not finite ({v})")
    return out


def finite_scalar(field: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise WireError(f"field `{field}` is not a number: {e}") from None
    if not math.isfinite(v):
        raise WireError(f"field `{field}` is not finite ({v})")
    return v


def _uint(field: str, value: Any, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(f"field `{field}` is not an integer: {value!r}")
    if not 0 <= value < (1 << bits):
        raise WireError(f"field `{field}` is out of range for u{bits}: {value}")
    return value


def dumps(message: dict) -> bytes:
    """JSON text of ``message``; refuses NaN and ±inf (``allow_nan=False``)."""
    try:
        return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
    except ValueError as e:
        raise WireError(f"cannot encode as JSON: {e}") from None


# ---------------------------------------------------------------------------
# Messages the plant receives.


@dataclass(frozen=True)
class EpisodeRequest:
    episode: int
    policy_version: int
    horizon: int
    mode: str  # "random" | "policy"
    seed: int


@dataclass(frozen=True)
class ActionMsg:
    episode: int
    step: int
    policy_version: int
    u: list[float]


_MODES = ("random", "policy")


def _split_encoding(enc: str, want: str) -> str:
    """The format of a sample's encoding for type ``want``: 'json' or 'bincode'."""
    mime, _, schema = enc.partition(";")
    if mime in (JSON_MIME, "text/json"):
        fmt = "json"
    elif mime == BINCODE_MIME:
        fmt = "bincode"
    else:
        raise WireError(
            f"unknown encoding `{enc}` (expected {BINCODE_MIME} or {JSON_MIME} with a schema tag)"
        )
    if not schema:
        raise WireError(f"encoding `{enc}` has no schema tag (expected `pilco/{want}/v1`)")
    m = re.fullmatch(r"pilco/([A-Za-z]+)/v(\d+)", schema)
    if not m:
        raise WireError(f"schema tag `{schema}` is not of the form pilco/<Type>/v<N>")
    if m.group(1) != want:
        raise WireError(f"wrong message type: expected {want}, found {m.group(1)}")
    if int(m.group(2)) != SCHEMA_VERSION:
        raise WireError(f"wrong schema version: expected v{SCHEMA_VERSION}, found v{m.group(2)}")
    return fmt


def _json_object(payload: bytes, type_name: str) -> dict:
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as e:
        raise WireError(f"malformed JSON payload of {type_name}: {e}") from None
    if not isinstance(obj, dict):
        raise WireError(f"malformed JSON payload of {type_name}: not an object")
    return obj


def _field(obj: dict, name: str, type_name: str) -> Any:
    if name not in obj:
        raise WireError(f"malformed JSON payload of {type_name}: missing field `{name}`")
    return obj[name]


def decode_episode_request(enc: str, payload: bytes) -> EpisodeRequest:
    """An ``EpisodeRequest`` from a sample's encoding and payload (either format)."""
    fmt = _split_encoding(enc, "EpisodeRequest")
    if fmt == "bincode":
        if len(payload) != 32:
            raise WireError(f"malformed bincode payload of EpisodeRequest: {len(payload)} bytes, expected 32")
        episode, version, horizon, mode, seed = struct.unpack("<QQIIQ", payload)
        if mode >= len(_MODES):
            raise WireError(f"malformed bincode payload of EpisodeRequest: mode variant {mode}")
        mode = _MODES[mode]
    else:
        obj = _json_object(payload, "EpisodeRequest")
        episode = _uint("episode", _field(obj, "episode", "EpisodeRequest"), 64)
        version = _uint("policy_version", _field(obj, "policy_version", "EpisodeRequest"), 64)
        horizon = _uint("horizon", _field(obj, "horizon", "EpisodeRequest"), 32)
        mode = _field(obj, "mode", "EpisodeRequest")
        seed = _uint("seed", _field(obj, "seed", "EpisodeRequest"), 64)
        if mode not in _MODES:
            raise WireError(f"field `mode` is {mode!r}, not one of {_MODES}")
    if not 1 <= horizon <= MAX_HORIZON:
        raise WireError(f"field `horizon` is out of range: {horizon} is not in 1..={MAX_HORIZON}")
    return EpisodeRequest(episode, version, horizon, mode, seed)


def decode_action(enc: str, payload: bytes, action_dim: Optional[int] = None) -> ActionMsg:
    """An ``ActionMsg`` from a sample's encoding and payload (either format)."""
    fmt = _split_encoding(enc, "ActionMsg")
    if fmt == "bincode":
        if len(payload) < 28:
            raise WireError(f"malformed bincode payload of ActionMsg: {len(payload)} bytes")
        episode, step, version, n = struct.unpack_from("<QIQQ", payload)
        if len(payload) != 28 + 8 * n:
            raise WireError(
                f"malformed bincode payload of ActionMsg: {len(payload)} bytes for {n} actions"
            )
        u = list(struct.unpack_from(f"<{n}d", payload, 28))
    else:
        obj = _json_object(payload, "ActionMsg")
        episode = _uint("episode", _field(obj, "episode", "ActionMsg"), 64)
        step = _uint("step", _field(obj, "step", "ActionMsg"), 32)
        version = _uint("policy_version", _field(obj, "policy_version", "ActionMsg"), 64)
        u = _field(obj, "u", "ActionMsg")
        if not isinstance(u, list):
            raise WireError("field `u` is not a list")
    return ActionMsg(episode, step, version, finite_vector("u", u, action_dim))


# ---------------------------------------------------------------------------
# Messages the plant sends (JSON).


def state_msg(episode: int, step: int, t_secs: float, x: Sequence[float], dim: int) -> bytes:
    return dumps(
        {
            "episode": _uint("episode", episode, 64),
            "step": _uint("step", step, 32),
            "t_secs": finite_scalar("t_secs", t_secs),
            "x": finite_vector("x", x, dim),
        }
    )


def rollout_msg(
    request: EpisodeRequest,
    states: Sequence[Sequence[float]],
    actions: Sequence[Sequence[float]],
    late_steps: int,
    step_costs: Sequence[float],
    state_dim: int,
    action_dim: int,
) -> bytes:
    if len(states) != request.horizon + 1 or len(actions) != request.horizon:
        raise WireError(
            f"a rollout of {request.horizon} steps has {request.horizon + 1} states and "
            f"{request.horizon} actions, not {len(states)} and {len(actions)}"
        )
    if len(step_costs) != len(states):
        raise WireError("field `step_costs`: one cost per state")
    costs = finite_vector("step_costs", step_costs)
    return dumps(
        {
            "episode": request.episode,
            "policy_version": request.policy_version,
            "states": [finite_vector(f"states[{i}]", x, state_dim) for i, x in enumerate(states)],
            "actions_applied": [
                finite_vector(f"actions_applied[{i}]", u, action_dim) for i, u in enumerate(actions)
            ],
            "late_steps": _uint("late_steps", late_steps, 32),
            "step_costs": costs,
            "cost": finite_scalar("cost", math.fsum(costs)),
        }
    )


def status_msg(node: str, phase: str, elapsed_secs: float, episode: Optional[int] = None,
               message: str = "") -> bytes:
    return dumps(
        {
            "node": check_name("node", node),
            "phase": phase,
            "episode": episode,
            "elapsed_secs": finite_scalar("elapsed_secs", elapsed_secs),
            "message": message,
        }
    )
