"""Sender checks (docs/protocol.md, "Sender checks"): the tag a node puts on
what it publishes, and which node may write which key.

With the run secret (``PILCO_RUN_SECRET``, 64 hex digits, which ``lab run``
gives every process it starts; or the file ``<run dir>/run-secret``), every
publication carries the Zenoh attachment
``pilco-auth/1 node=<node> tag=<64 hex>`` with
``tag = HMAC-SHA256(secret, b"pilco-auth/1\\0" + key + b"\\0" + node + b"\\0" + payload)``,
and a receiver accepts a sample only if the tag verifies and the node owns
the key. The same rules as the Rust ``bus::auth``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from dataclasses import dataclass
from typing import Optional

SECRET_ENV = "PILCO_RUN_SECRET"
SCHEME = "pilco-auth/1"


class AuthError(Exception):
    """A sample failed the sender check."""


def parse_secret(text: str, source: str) -> bytes:
    text = text.strip()
    try:
        secret = bytes.fromhex(text)
    except ValueError:
        secret = b""
    if len(secret) != 32 or len(text) != 64:
        raise ValueError(f"run secret from {source} is not 64 hex digits")
    return secret


def secret_from_env() -> Optional[bytes]:
    text = os.environ.get(SECRET_ENV)
    return None if text is None else parse_secret(text, SECRET_ENV)


def tag(secret: bytes, key: str, node: str, payload: bytes) -> bytes:
    msg = b"".join([SCHEME.encode(), b"\0", key.encode(), b"\0", node.encode(), b"\0", payload])
    return hmac.new(secret, msg, hashlib.sha256).digest()


def attachment(secret: bytes, key: str, node: str, payload: bytes) -> str:
    return f"{SCHEME} node={node} tag={tag(secret, key, node, payload).hex()}"


def claimed_sender(att: Optional[bytes]) -> str:
    if att is None:
        return "unsigned"
    try:
        return _parse(att)[0]
    except AuthError:
        return "malformed"


def _parse(att: bytes) -> tuple[str, bytes]:
    try:
        words = att.decode("utf-8").split(" ")
    except UnicodeDecodeError:
        raise AuthError("malformed pilco-auth attachment: not UTF-8") from None
    if len(words) != 3 or words[0] != SCHEME or not words[1].startswith("node=") \
            or not words[2].startswith("tag="):
        raise AuthError("malformed pilco-auth attachment")
    hex_tag = words[2][4:]
    try:
        raw = bytes.fromhex(hex_tag)
    except ValueError:
        raw = b""
    if len(raw) != 32 or len(hex_tag) != 64:
        raise AuthError("malformed pilco-auth attachment: tag is not 64 hex digits")
    return words[1][5:], raw


def verify(secret: bytes, key: str, owner: str, payload: bytes, att: Optional[bytes]) -> str:
    """Checks a sample published on ``key`` that ``owner`` alone may write;
    returns the sender or raises :class:`AuthError` saying why not."""
    if att is None:
        raise AuthError("unsigned (no pilco-auth attachment)")
    node, raw = _parse(att)
    if not hmac.compare_digest(tag(secret, key, node, payload), raw):
        raise AuthError("tag does not verify (wrong run secret, or key, node or payload altered)")
    if node != owner:
        raise AuthError(f"node {node} does not own this key (its owner is {owner})")
    return node


@dataclass(frozen=True)
class Auth:
    """One node's checks: sign as ``node``; accept episode requests only from
    ``learner`` and actions only from ``runner``. ``secret`` None: off."""
    secret: Optional[bytes]
    node: str
    learner: str = "learner"
    runner: str = "policy-runner"

    def sign(self, key: str, payload: bytes) -> Optional[str]:
        if self.secret is None:
            return None
        return attachment(self.secret, key, self.node, payload)

    def check(self, key: str, owner: str, payload: bytes, att: Optional[bytes]) -> None:
        if self.secret is not None:
            verify(self.secret, key, owner, payload, att)
