"""Shared helpers: a Zenoh router on a free loopback port (multicast
scouting off), sessions connected to it, and waiting on events with a
timeout (never sleep-and-hope)."""

import json
import queue
import socket
import uuid
from pathlib import Path

import pytest
import zenoh

from pilco_bridge import client_config

REPO = Path(__file__).resolve().parents[3]
SCHEMAS = REPO / "docs" / "schemas"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def router_config(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class Router:
    """A Zenoh router inside the test process, restartable on its port."""

    def __init__(self):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.session = None

    def start(self):
        self.session = zenoh.open(router_config(self.port))
        return self

    def stop(self):
        if self.session is not None:
            self.session.close()
            self.session = None


@pytest.fixture
def router():
    r = Router().start()
    yield r
    r.stop()


@pytest.fixture
def run_name(request):
    return f"py-{request.node.name[:40]}-{uuid.uuid4().hex[:8]}".replace("[", "-").replace("]", "")


@pytest.fixture
def client(router):
    """A second client session: the test's stand-in for the learner and runner."""
    s = zenoh.open(client_config([router.endpoint]))
    yield s
    s.close()


class Inbox:
    """Samples of a subscription, received with a timeout."""

    def __init__(self, session, key, liveliness=False, history=False):
        self.q = queue.Queue()
        if liveliness:
            self.sub = session.liveliness().declare_subscriber(key, self.q.put, history=history)
        else:
            self.sub = session.declare_subscriber(key, self.q.put)

    def get(self, timeout=10.0, what="a sample"):
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no {what} within {timeout} s") from None

    def json(self, timeout=10.0, what="a message"):
        s = self.get(timeout, what)
        return str(s.encoding), json.loads(s.payload.to_bytes())

    def empty_for(self, secs):
        try:
            self.q.get(timeout=secs)
            return False
        except queue.Empty:
            return True
