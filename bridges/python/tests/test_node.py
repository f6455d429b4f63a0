"""The node loop on a real Zenoh network: a router in the test process,
the plant as a client of it, and the test playing learner and runner."""

import json
import math
import threading

import jsonschema
import pytest
import zenoh

from pilco_bridge import Cost, Plant, PlantNode, Timing, client_config, wire

from conftest import SCHEMAS, Inbox


class Integrator(Plant):
    """x' = x + u·dt; the start is the seed (so the test can tell resets apart)."""

    state_dim, action_dim, action_max, dt_secs = 1, 1, [1.0], 0.05

    def __init__(self):
        self.x = 0.0
        self.resets = []

    def reset(self, seed):
        self.resets.append(seed)
        self.x = float(seed)

    def apply(self, action):
        self.x += action[0] * self.dt_secs

    def read_state(self):
        return [self.x]


COST = Cost.from_table({"target": [0.0], "weights": [1.0]}, 1)


class Rig:
    """A plant node served in a thread, and the test's side of the bus."""

    def __init__(self, router, client, run, timing=Timing(), plant=None):
        self.keys = wire.Keys(run)
        self.client = client
        self.alive = Inbox(client, self.keys.alive("py-plant"), liveliness=True, history=True)
        self.states = Inbox(client, self.keys.state)
        self.rollouts = Inbox(client, self.keys.rollout)
        self.session = zenoh.open(client_config([router.endpoint]))
        self.plant = plant or Integrator()
        self.node = PlantNode(self.plant, COST, self.session, run, "py-plant", timing)
        self.node.start()
        self.thread = self.node.serve_in_thread()
        sample = self.alive.get(what="the plant's liveliness token")
        assert sample.kind == zenoh.SampleKind.PUT

    def request(self, episode, horizon, version=0, seed=0, fmt="json"):
        msg = {"episode": episode, "policy_version": version, "horizon": horizon,
               "mode": "random" if version == 0 else "policy", "seed": seed}
        if fmt == "json":
            self.client.put(self.keys.episode, json.dumps(msg),
                            encoding=zenoh.Encoding(wire.encoding("EpisodeRequest")))
        else:
            import struct
            data = struct.pack("<QQIIQ", episode, version, horizon, 0 if version == 0 else 1, seed)
            self.client.put(self.keys.episode, data,
                            encoding=zenoh.Encoding(wire.encoding("EpisodeRequest", wire.BINCODE_MIME)))

    def act(self, episode, step, u, version=0, fmt="json"):
        if fmt == "json":
            self.client.put(self.keys.action, json.dumps(
                {"episode": episode, "step": step, "policy_version": version, "u": u}),
                encoding=zenoh.Encoding(wire.encoding("ActionMsg")))
        else:
            import struct
            data = struct.pack(f"<QIQQ{len(u)}d", episode, step, version, len(u), *u)
            self.client.put(self.keys.action, data,
                            encoding=zenoh.Encoding(wire.encoding("ActionMsg", wire.BINCODE_MIME)))

    def close(self):
        self.node.close()
        self.thread.join(timeout=5)
        assert not self.thread.is_alive()
        self.session.close()


@pytest.fixture
def rig_factory(router, client, run_name):
    rigs = []

    def make(**kw):
        r = Rig(router, client, run_name, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def schema(t):
    return json.loads((SCHEMAS / f"pilco.{t}.v1.json").read_text())


@pytest.mark.parametrize("fmt", ["json", "bincode"])
def test_lockstep_episode(rig_factory, fmt):
    rig = rig_factory()
    rig.request(episode=0, horizon=3, seed=2, fmt=fmt)
    for step in range(3):
        enc, state = rig.states.json(what=f"state {step}")
        assert enc == "application/json;pilco/StateMsg/v1"
        jsonschema.validate(state, schema("StateMsg"))
        assert (state["episode"], state["step"]) == (0, step)
        assert state["t_secs"] == pytest.approx(step * 0.05, abs=1e-12)
        # A stale action first (wrong step), then one beyond the bound (clipped).
        rig.act(0, step + 7, [0.5], fmt=fmt)
        rig.act(0, step, [5.0], fmt=fmt)
    enc, rollout = rig.rollouts.json(what="the rollout")
    assert enc == "application/json;pilco/RolloutMsg/v1"
    jsonschema.validate(rollout, schema("RolloutMsg"))
    assert rollout["actions_applied"] == [[1.0]] * 3
    assert [x[0] for x in rollout["states"]] == pytest.approx([2.0, 2.05, 2.1, 2.15])
    assert rollout["late_steps"] == 0
    want = [1 - math.exp(-0.5 * x[0] ** 2) for x in rollout["states"]]
    assert rollout["step_costs"] == pytest.approx(want, rel=1e-14)
    assert rollout["cost"] == pytest.approx(sum(want), rel=1e-14)
    assert rig.node.stats.stale_actions == 3
    assert rig.node.stats.episodes_completed == 1


def test_wrong_policy_version_and_bad_samples_are_ignored(rig_factory):
    rig = rig_factory()
    rig.request(episode=4, horizon=1, version=2, seed=0)
    rig.states.json(what="state 0")
    rig.act(4, 0, [0.1], version=1)
    rig.client.put(rig.keys.action, b'{"episode": 4}', encoding=zenoh.Encoding(wire.encoding("ActionMsg")))
    rig.client.put(rig.keys.action, b"[]", encoding=zenoh.Encoding("text/plain"))
    rig.act(4, 0, [0.2], version=2)
    _, rollout = rig.rollouts.json(what="the rollout")
    assert rollout["actions_applied"] == [[0.2]]
    assert rollout["policy_version"] == 2
    assert rig.node.stats.stale_actions == 1
    assert rig.node.stats.rejected_messages == 2


def test_a_new_request_preempts_and_a_repeat_is_ignored(rig_factory):
    rig = rig_factory()
    rig.request(episode=0, horizon=5, seed=1)
    assert rig.states.json(what="state 0")[1]["episode"] == 0
    rig.request(episode=0, horizon=5, seed=1)   # repeat: ignored
    rig.request(episode=1, horizon=1, seed=3)   # preempts episode 0
    _, state = rig.states.json(what="the new episode's state")
    assert (state["episode"], state["step"], state["x"]) == (1, 0, [3.0])
    rig.act(1, 0, [0.0])
    _, rollout = rig.rollouts.json(what="the rollout")
    assert rollout["episode"] == 1
    assert rig.plant.resets == [1, 3]
    assert rig.node.stats.episodes_aborted == 1


def test_realtime_late_actions_get_the_fallback(rig_factory):
    rig = rig_factory(timing=Timing(realtime=True, fallback="hold-last",
                                    action_deadline_secs=0.03))
    rig.request(episode=0, horizon=4, seed=0)
    # Step 0 answered at once, the others never: held at 0.5, counted late.
    _, state = rig.states.json(what="state 0")
    rig.act(0, 0, [0.5])
    ticks = [state["t_secs"]]
    for step in range(1, 4):
        _, state = rig.states.json(what=f"state {step}")
        assert state["step"] == step
        ticks.append(state["t_secs"])
    _, rollout = rig.rollouts.json(what="the rollout")
    assert rollout["late_steps"] == 3
    assert rollout["actions_applied"] == [[0.5]] * 4
    # Real time: state k is published at its tick k·dt on the wall clock,
    # never before (after it only by scheduling delays).
    for k, t in enumerate(ticks):
        assert k * 0.05 - 1e-3 <= t < k * 0.05 + 0.5, ticks


def test_realtime_zero_fallback(rig_factory):
    rig = rig_factory(timing=Timing(realtime=True, fallback="zero"))
    rig.request(episode=0, horizon=2, seed=1)
    _, rollout = rig.rollouts.json(timeout=10, what="the rollout")
    assert rollout["late_steps"] == 2
    assert rollout["actions_applied"] == [[0.0], [0.0]]


def test_a_failing_plant_abandons_the_episode_and_carries_on(rig_factory):
    class Flaky(Integrator):
        def apply(self, action):
            if action[0] < 0:
                raise RuntimeError("robot unplugged")
            super().apply(action)

        def read_state(self):
            return [math.nan] if self.x > 100 else [self.x]

    rig = rig_factory(plant=Flaky())
    rig.request(episode=0, horizon=2, seed=0)
    rig.states.json(what="state 0")
    rig.act(0, 0, [-0.5])                       # apply raises: abandoned
    rig.request(episode=1, horizon=1, seed=200)  # reset to NaN: abandoned
    rig.request(episode=2, horizon=1, seed=1)    # fine
    _, state = rig.states.json(what="episode 2's state")
    assert state["episode"] == 2
    rig.act(2, 0, [0.0])
    _, rollout = rig.rollouts.json(what="the rollout")
    assert rollout["episode"] == 2
    assert rig.node.stats.episodes_aborted == 2


def test_reconnects_when_the_router_restarts(router, run_name):
    """The plant is a client: when the router goes and comes back on the
    same port, its liveliness token reappears and it serves episodes."""
    keys = wire.Keys(run_name)
    session = zenoh.open(client_config([router.endpoint]))
    node = PlantNode(Integrator(), COST, session, run_name, "py-plant").start()
    thread = node.serve_in_thread()
    try:
        for attempt in range(2):
            if attempt == 1:
                router.stop()
                router.start()
            watcher = zenoh.open(client_config([router.endpoint]))
            try:
                alive = Inbox(watcher, keys.alive("py-plant"), liveliness=True, history=True)
                assert alive.get(timeout=20, what="the token after a router restart").kind \
                    == zenoh.SampleKind.PUT
                states = Inbox(watcher, keys.state)
                rollouts = Inbox(watcher, keys.rollout)
                watcher.put(keys.episode, json.dumps({"episode": attempt, "policy_version": 0,
                                                      "horizon": 1, "mode": "random", "seed": 1}),
                            encoding=zenoh.Encoding(wire.encoding("EpisodeRequest")))
                states.json(what="a state")
                watcher.put(keys.action, json.dumps({"episode": attempt, "step": 0,
                                                     "policy_version": 0, "u": [0.0]}),
                            encoding=zenoh.Encoding(wire.encoding("ActionMsg")))
                assert rollouts.json(what="a rollout")[1]["episode"] == attempt
            finally:
                watcher.close()
    finally:
        node.close()
        thread.join(timeout=5)
        session.close()
