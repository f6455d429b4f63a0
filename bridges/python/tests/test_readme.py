"""The README's robot bridge is real code: run against a fake SDK, it
resolves an experiment and serves a lockstep episode."""

import json
import re
import sys
import types

import zenoh

from pilco_bridge import PlantNode, client_config, load_view, wire

from conftest import REPO, Inbox

README = REPO / "bridges" / "python" / "README.md"


class FakeArm:
    def __init__(self):
        self.angle, self.volts, self.homed = 0.0, 0.0, 0

    def move_to_home(self, wait):
        self.angle, self.homed = 10.0, self.homed + 1

    def set_voltage(self, v):
        self.volts = v
        self.angle += v

    def angle_deg(self):
        return self.angle

    def rate_deg_s(self):
        return self.volts

    def disconnect(self):
        pass


def load_example():
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    assert len(code.strip().splitlines()) < 40
    sdk = types.ModuleType("my_robot_sdk")
    sdk.connect = lambda address: FakeArm()
    sys.modules["my_robot_sdk"] = sdk
    ns = {"__name__": "readme_example"}
    exec(compile(code, str(README), "exec"), ns)
    return ns


def test_readme_bridge_serves_an_episode(router, client, run_name):
    ns = load_example()
    settings = ns["resolve"](load_view(REPO / "experiments" / "valve.toml"))
    plant, cost = ns["build"](settings)
    keys = wire.Keys(run_name)
    states, rollouts = Inbox(client, keys.state), Inbox(client, keys.rollout)
    alive = Inbox(client, keys.alive("my-robot"), liveliness=True, history=True)
    session = zenoh.open(client_config([router.endpoint]))
    node = PlantNode(plant, cost, session, run_name, "my-robot").start()
    thread = node.serve_in_thread()
    try:
        alive.get(what="the token")
        client.put(keys.episode, json.dumps({"episode": 0, "policy_version": 0, "horizon": 2,
                                             "mode": "random", "seed": 1}),
                   encoding=zenoh.Encoding(wire.encoding("EpisodeRequest")))
        for step in range(2):
            states.json(what=f"state {step}")
            client.put(keys.action, json.dumps({"episode": 0, "step": step, "policy_version": 0,
                                                "u": [30.0]}),
                       encoding=zenoh.Encoding(wire.encoding("ActionMsg")))
        _, rollout = rollouts.json(what="the rollout")
        # Clipped to the valve experiment's ±20 V.
        assert rollout["actions_applied"] == [[20.0], [20.0]]
        assert rollout["states"] == [[10.0, 0.0], [30.0, 20.0], [50.0, 20.0]]
        assert plant.arm.homed == 1
    finally:
        node.close()
        thread.join(timeout=5)
        session.close()
