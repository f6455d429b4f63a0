"""The ``Plant`` base class a robot engineer subclasses, and the node loop
that serves it on the bus (docs/protocol.md §5).

Subclass :class:`Plant`, set its dimensions, bounds and period, and write
three methods:

* ``reset(seed)``: bring the robot to its start state (a simulator draws it
  from the experiment's start distribution with ``seed``);
* ``apply(action)``: apply the (already clipped) action for one period. A
  simulator integrates the period here; a robot sends the command and
  returns at once: the loop reads the state at the next tick;
* ``read_state()``: the current observation, ``state_dim`` finite numbers.

:class:`PlantNode` runs the episode protocol around them, in lockstep (wait
for every action) or in real time (step every ``dt_secs`` on the wall
clock, a late action replaced by the fallback and counted in
``late_steps``), publishes JSON only, refuses NaN and ±inf, and declares the
liveliness token ``pilco/<run>/alive/<node>`` once it is ready.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import zenoh

from . import wire
from .auth import Auth, AuthError, claimed_sender, secret_from_env
from .wire import ActionMsg, EpisodeRequest, WireError

log = logging.getLogger("pilco_bridge")


class PlantError(RuntimeError):
    """The robot (or simulator) failed: the episode is abandoned, the node carries on."""


class Plant:
    """A system the loop can drive. Set these attributes (or properties):

    * ``state_dim``, ``action_dim``: the dimensions;
    * ``action_max``: actions are clipped to ``[-action_max, action_max]``
      (one positive bound per action dimension), or set ``action_min`` too;
    * ``dt_secs``: the control period in seconds.
    """

    state_dim: int
    action_dim: int
    action_max: Sequence[float]
    action_min: Optional[Sequence[float]] = None
    dt_secs: float

    def reset(self, seed: int) -> None:
        """Brings the plant to its start state (randomised by ``seed``)."""
        raise NotImplementedError

    def apply(self, action: list[float]) -> None:
        """Applies ``action`` for one period."""
        raise NotImplementedError

    def read_state(self) -> Sequence[float]:
        """The current observation."""
        raise NotImplementedError

    def applied_action(self, action: list[float]) -> Sequence[float]:
        """The action the plant really applied (after limits of its own);
        default: ``action`` as given."""
        return action

    def close(self) -> None:
        """Releases the robot; called once when the node stops."""

    # The loop's checks of the subclass.
    def bounds(self) -> tuple[list[float], list[float]]:
        hi = wire.finite_vector("action_max", self.action_max, self.action_dim)
        lo = (wire.finite_vector("action_min", self.action_min, self.action_dim)
              if self.action_min is not None else [-h for h in hi])
        for i, (a, b) in enumerate(zip(lo, hi)):
            if a > b:
                raise WireError(f"action bound {i}: lower {a} is above upper {b}")
        return lo, hi


@dataclass
class Stats:
    """Counters of a running node."""

    episodes_completed: int = 0
    episodes_aborted: int = 0
    rejected_messages: int = 0
    stale_actions: int = 0
    late_steps: int = 0


@dataclass
class Timing:
    """Lockstep (``realtime=False``) or real time with a fallback and a deadline."""

    realtime: bool = False
    fallback: str = "hold-last"  # or "zero"
    action_deadline_secs: Optional[float] = None  # default one dt

    def __post_init__(self):
        if self.fallback not in ("hold-last", "zero"):
            raise ValueError(f"fallback {self.fallback!r} is not hold-last or zero")


def client_config(connect: Sequence[str] = (), listen: Sequence[str] = (),
                  mode: str = "client") -> zenoh.Config:
    """A Zenoh configuration as lab's children use: explicit endpoints, no
    multicast scouting. A client keeps trying to reach its router, so it
    reconnects by itself when the router restarts."""
    import json

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client":
        # Wait for the router at start-up as long as it takes, and retry
        # when it is gone (defaults spelt out: they are what reconnects).
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


_LATE = object()
_STOP = object()


class PlantNode:
    """Serves ``plant`` on run ``run`` as node ``node``; see the module docs.

    ``cost`` maps a state to ``c(x)`` (the experiment's cost:
    :class:`pilco_bridge.experiment.Cost`). The node owns nothing of the
    session: open it with :func:`client_config`, close it after
    :meth:`close`.
    """

    def __init__(self, plant: Plant, cost: Callable[[Sequence[float]], float],
                 session: zenoh.Session, run: str, node: str,
                 timing: Timing = Timing(), clock: Callable[[], float] = time.monotonic,
                 auth: Optional[Auth] = None):
        self.plant = plant
        self.cost = cost
        self.session = session
        self.keys = wire.Keys(run)
        self.node = wire.check_name("node", node)
        # Sender checks: the run secret of PILCO_RUN_SECRET unless given.
        self.auth = auth if auth is not None else Auth(secret_from_env(), self.node)
        if self.auth.secret is None:
            log.warning("no run secret (PILCO_RUN_SECRET): sender checks are off, "
                        "messages from any session on the run's keys are accepted")
        self.timing = timing
        self.clock = clock
        self.stats = Stats()
        self.stop_event = threading.Event()
        self.lower, self.upper = plant.bounds()
        self.dt = wire.finite_scalar("dt_secs", plant.dt_secs)
        if self.dt <= 0:
            raise WireError(f"dt_secs {self.dt} is not positive")
        if plant.state_dim <= 0 or plant.action_dim <= 0:
            raise WireError("state_dim and action_dim must be positive")
        d = timing.action_deadline_secs
        if d is not None and not 0 < d <= self.dt:
            raise WireError(f"action deadline {d} s must be positive and at most dt ({self.dt} s)")
        self._inbox: "queue.Queue[tuple]" = queue.Queue(maxsize=4096)
        self._declared = []
        self._token = None
        self._idle = threading.Event()  # set while no serve() runs
        self._idle.set()

    # -- set-up -----------------------------------------------------------

    def start(self) -> "PlantNode":
        """Declares subscribers and publishers, then the liveliness token."""
        s = self.session
        self._state_pub = s.declare_publisher(
            self.keys.state, encoding=zenoh.Encoding(wire.encoding("StateMsg")),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        self._rollout_pub = s.declare_publisher(
            self.keys.rollout, encoding=zenoh.Encoding(wire.encoding("RolloutMsg")),
            congestion_control=zenoh.CongestionControl.BLOCK)
        self._declared += [
            self._state_pub, self._rollout_pub,
            s.declare_subscriber(self.keys.episode, self._on_episode),
            s.declare_subscriber(self.keys.action, self._on_action),
        ]
        self._token = s.liveliness().declare_token(self.keys.alive(self.node))
        log.info("plant %s ready on run %s (%s)", self.node, self.keys.run,
                 "real time" if self.timing.realtime else "lockstep")
        return self

    def close(self) -> None:
        """Stops serving (waiting for a running :meth:`serve` to return),
        then undeclares the token, the subscribers and the publishers."""
        self.stop_event.set()
        if not self._idle.wait(timeout=10):
            log.error("the serving loop did not stop within 10 s")
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for d in self._declared:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._declared = []

    # -- receiving ----------------------------------------------------------

    def _rejected(self, key: str, what: str, err: Exception) -> None:
        self.stats.rejected_messages += 1
        log.error("rejected %s on `%s`: %s", what, key, err)

    def _push(self, item: tuple) -> None:
        try:
            self._inbox.put_nowait(item)
        except queue.Full:
            log.error("inbox full; dropped a %s", item[0])

    def _sender_ok(self, sample: zenoh.Sample, owner: str) -> bool:
        """The sender check: a sample failing it is logged at warning level
        with the sender it claims and dropped."""
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        key = str(sample.key_expr)
        try:
            self.auth.check(key, owner, sample.payload.to_bytes(), att)
        except AuthError as e:
            self.stats.rejected_messages += 1
            log.warning("rejected message on `%s` from %s: sender check failed: %s",
                        key, claimed_sender(att), e)
            return False
        return True

    def _put(self, publisher, key: str, payload: bytes) -> None:
        publisher.put(payload, attachment=self.auth.sign(key, payload))

    def _on_episode(self, sample: zenoh.Sample) -> None:
        if not self._sender_ok(sample, self.auth.learner):
            return
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                raise WireError("the sample is a delete, not a put")
            req = wire.decode_episode_request(str(sample.encoding), sample.payload.to_bytes())
        except WireError as e:
            self._rejected(str(sample.key_expr), "EpisodeRequest", e)
            return
        self._push(("episode", req))

    def _on_action(self, sample: zenoh.Sample) -> None:
        if not self._sender_ok(sample, self.auth.runner):
            return
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                raise WireError("the sample is a delete, not a put")
            act = wire.decode_action(str(sample.encoding), sample.payload.to_bytes(),
                                     self.plant.action_dim)
        except WireError as e:
            self._rejected(str(sample.key_expr), "ActionMsg", e)
            return
        self._push(("action", act))

    def _next(self, deadline: Optional[float]):
        """The next received message, ``_LATE`` past ``deadline``, ``_STOP`` when stopped."""
        while True:
            if self.stop_event.is_set():
                return _STOP
            wait = 0.2
            if deadline is not None:
                left = deadline - self.clock()
                if left <= 0:
                    return _LATE
                wait = min(wait, left)
            try:
                return self._inbox.get(timeout=wait)
            except queue.Empty:
                continue

    def _stale(self, act: ActionMsg, reason: str) -> None:
        self.stats.stale_actions += 1
        log.warning("ignored action (episode %d step %d version %d): %s",
                    act.episode, act.step, act.policy_version, reason)

    # -- the loop -----------------------------------------------------------

    def serve(self) -> None:
        """Serves episodes until :meth:`stop` (or ``close``)."""
        self._idle.clear()
        try:
            self._serve()
        finally:
            self._idle.set()

    def _serve(self) -> None:
        pending: Optional[EpisodeRequest] = None
        while not self.stop_event.is_set():
            if pending is None:
                item = self._next(None)
                if item is _STOP:
                    return
                kind, msg = item
                if kind == "action":
                    self._stale(msg, "no episode is running")
                    continue
                pending = msg
            request, pending = pending, None
            end, value = self._run_episode(request)
            if end == "done":
                self.stats.episodes_completed += 1
                self._put(self._rollout_pub, self.keys.rollout, value)
                log.info("episode %d done, rollout published", request.episode)
            elif end == "preempted":
                self.stats.episodes_aborted += 1
                log.warning("episode %d preempted by episode %d; no rollout",
                            request.episode, value.episode)
                pending = value
            elif end == "aborted":
                self.stats.episodes_aborted += 1
            else:
                return

    def stop(self) -> None:
        self.stop_event.set()

    def serve_in_thread(self) -> threading.Thread:
        t = threading.Thread(target=self.serve, name=f"plant-{self.node}", daemon=True)
        t.start()
        return t

    def _sleep_until(self, t: float) -> bool:
        """Sleeps until clock time ``t``; False if stopped meanwhile."""
        while True:
            left = t - self.clock()
            if left <= 0:
                return True
            if self.stop_event.wait(min(left, 0.2)):
                return False

    def _observe(self, what: str) -> Optional[list[float]]:
        try:
            return wire.finite_vector("observation", self.plant.read_state(), self.plant.state_dim)
        except WireError as e:
            log.error("plant %s returned a bad state (%s); episode abandoned", what, e)
        except Exception as e:  # the robot's own failure
            log.error("plant read_state after %s failed: %s; episode abandoned", what, e)
        return None

    def _clip(self, u: Sequence[float]) -> list[float]:
        return [min(max(v, lo), hi) for v, lo, hi in zip(u, self.lower, self.upper)]

    def _fallback(self, last: Optional[list[float]]) -> list[float]:
        if self.timing.fallback == "hold-last" and last is not None:
            return list(last)
        return self._clip([0.0] * self.plant.action_dim)

    def _run_episode(self, req: EpisodeRequest):
        log.info("episode %d started (horizon %d, %s, seed %d)", req.episode, req.horizon,
                 req.mode, req.seed)
        try:
            self.plant.reset(req.seed)
        except Exception as e:
            log.error("plant reset failed: %s; episode abandoned", e)
            return "aborted", None
        x = self._observe("reset")
        if x is None:
            return "aborted", None
        realtime = self.timing.realtime
        deadline_after = self.timing.action_deadline_secs or self.dt
        states, actions, late = [x], [], 0
        t0 = self.clock()
        for step in range(req.horizon):
            tick = t0 + step * self.dt
            if realtime:
                if not self._sleep_until(tick):
                    return "stopped", None
                if step > 0:
                    x = self._observe("step")
                    if x is None:
                        return "aborted", None
                    states.append(x)
            t_secs = self.clock() - t0 if realtime else step * self.dt
            self._put(self._state_pub, self.keys.state,
                      wire.state_msg(req.episode, step, t_secs, states[-1],
                                     self.plant.state_dim))
            deadline = tick + deadline_after if realtime else None
            u = None
            while u is None:
                item = self._next(deadline)
                if item is _STOP:
                    return "stopped", None
                if item is _LATE:
                    late += 1
                    self.stats.late_steps += 1
                    u = self._fallback(actions[-1] if actions else None)
                    log.warning("episode %d step %d: action late; fallback %s applied",
                                req.episode, step, self.timing.fallback)
                    break
                kind, msg = item
                if kind == "episode":
                    if msg.episode == req.episode:
                        log.debug("repeated request of episode %d ignored", msg.episode)
                        continue
                    return "preempted", msg
                if msg.episode != req.episode or msg.step != step:
                    self._stale(msg, f"stale: waiting for episode {req.episode} step {step}")
                elif msg.policy_version != req.policy_version:
                    self._stale(msg, f"wrong policy version: the episode uses {req.policy_version}")
                else:
                    u = self._clip(msg.u)
            try:
                self.plant.apply(u)
                applied = wire.finite_vector("applied_action", self.plant.applied_action(u),
                                             self.plant.action_dim)
            except WireError as e:
                log.error("plant reported a bad applied action (%s); episode abandoned", e)
                return "aborted", None
            except Exception as e:
                log.error("plant apply failed: %s; episode abandoned", e)
                return "aborted", None
            actions.append(applied)
            if not realtime:
                x = self._observe("step")
                if x is None:
                    return "aborted", None
                states.append(x)
        if realtime:
            if not self._sleep_until(t0 + req.horizon * self.dt):
                return "stopped", None
            x = self._observe("step")
            if x is None:
                return "aborted", None
            states.append(x)
        try:
            costs = [self.cost(s) for s in states]
            payload = wire.rollout_msg(req, states, actions, late, costs,
                                       self.plant.state_dim, self.plant.action_dim)
        except WireError as e:
            log.error("rollout of episode %d is invalid (check the cost): %s; not published",
                      req.episode, e)
            return "aborted", None
        return "done", payload


__all__ = ["Plant", "PlantNode", "PlantError", "Stats", "Timing", "client_config"]
