"""Any Gymnasium environment with Box observation and action spaces as a
PILCO Lab plant.

    python -m pilco_bridge.gym Pendulum-v1 --subsample 3 --experiment experiments/pendulum.toml \\
        --run my-run --connect tcp/127.0.0.1:7447
    pilco-gym resolve --experiment experiments/pendulum.toml     # what lab asks first
    pilco-gym --config plant.toml --run ... --node pilco-gym     # what lab starts

Settings (``[plant]`` of the experiment, besides ``binary = "pilco-gym"``):

=============  ==========================================================
``env``        the Gymnasium id, e.g. ``"Pendulum-v1"`` (required)
``subsample``  environment steps per plant step (the action is held), default 1;
               the plant's period is ``subsample × env.dt``
``state``      ``"observation"`` (default): the state is the observation,
               and the start is the environment's own ``reset(seed)``;
               ``"internal"``: the state is ``env.unwrapped.state`` (the
               classic-control environments' physical state) and every
               episode starts from ``N(task.start_mean, diag(task.start_std²))``,
               drawn with the episode's seed and written into it
``env_kwargs`` keyword arguments of ``gymnasium.make`` (a table), default none
=============  ==========================================================

The cost and the start distribution are the experiment's (``[cost]``,
``[task]``); ``resolve`` copies them into the settings with the period and
the dimensions, and refuses an experiment whose dimensions or action bounds
do not fit the environment. Pendulum-v1 with ``state = "internal"`` is the
state ``(θ, θ̇)`` in radians and radians per second, ``θ = 0`` upright,
``θ`` not wrapped (declare ``cost.wrap_angles = [0]``); with the default
``"observation"`` it is ``(cos θ, sin θ, θ̇)``, as the TensorFlow PILCO's
example learns it, but then the start cannot be set from the experiment.

An environment that terminates (or is truncated) before the episode's end
holds its last state for the remaining steps (logged once); PILCO's
episodes have a fixed length.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from . import cli
from .experiment import Cost, FieldError, PlantView, load_view
from .plant import Plant

log = logging.getLogger("pilco_bridge.gym")

PROG = "pilco-gym"
STATE_MODES = ("observation", "internal")
OWN = ("env", "subsample", "state", "env_kwargs")
DERIVED = {
    "dt_secs": "the environment's dt × subsample",
    "state_dim": "task.start_mean",
    "action_dim": "task.action_max",
    "action_max": "task.action_max",
    "start_mean": "task.start_mean",
    "start_std": "task.start_std",
    "cost": "[cost]",
}
# Long enough for any episode (MAX_HORIZON × a generous subsample).
MAX_ENV_STEPS = 10**9


def make_env(env_id: str, env_kwargs: dict):
    import gymnasium

    try:
        return gymnasium.make(env_id, max_episode_steps=MAX_ENV_STEPS, **env_kwargs)
    except Exception as e:  # unknown id, missing extra, bad kwargs
        raise FieldError("plant.env", f"gymnasium.make({env_id!r}) failed: {e}") from None


def _box(space, what: str):
    from gymnasium.spaces import Box

    if not isinstance(space, Box) or len(space.shape) != 1:
        raise FieldError("plant.env", f"its {what} space is {space}, not a 1-D Box")
    return space


def env_dt(env) -> float:
    dt = getattr(env.unwrapped, "dt", None)
    if dt is None:
        fps = env.metadata.get("render_fps")
        dt = 1.0 / fps if fps else None
    if dt is None or not math.isfinite(dt) or dt <= 0:
        raise FieldError("plant.env", "the environment has no period (unwrapped.dt or render_fps)")
    return float(dt)


def internal_state(env) -> np.ndarray:
    state = getattr(env.unwrapped, "state", None)
    if state is None:
        raise FieldError("plant.state", "the environment has no `unwrapped.state`; use \"observation\"")
    return np.asarray(state, dtype=float).reshape(-1)


def resolve(view: PlantView) -> dict:
    """The resolved settings of ``view``; see the module docs."""
    s = dict(view.settings)
    for k in s:
        if k not in OWN and k not in DERIVED:
            raise FieldError(f"plant.{k}", f"unknown setting (known: {', '.join(OWN + tuple(DERIVED))})")
    env_id = s.get("env")
    if not isinstance(env_id, str) or not env_id:
        raise FieldError("plant.env", "missing: the Gymnasium id, e.g. \"Pendulum-v1\"")
    subsample = s.get("subsample", 1)
    if isinstance(subsample, bool) or not isinstance(subsample, int) or subsample < 1:
        raise FieldError("plant.subsample", f"{subsample!r} is not a positive integer")
    state = s.get("state", "observation")
    if state not in STATE_MODES:
        raise FieldError("plant.state", f"{state!r} is not one of {STATE_MODES}")
    env_kwargs = s.get("env_kwargs", {})
    if not isinstance(env_kwargs, dict):
        raise FieldError("plant.env_kwargs", "must be a table")
    env = make_env(env_id, env_kwargs)
    try:
        obs_space = _box(env.observation_space, "observation")
        act_space = _box(env.action_space, "action")
        env.reset(seed=0)
        state_dim = len(internal_state(env)) if state == "internal" else obs_space.shape[0]
        action_dim = act_space.shape[0]
        dt = round(env_dt(env) * subsample, 12)
    finally:
        env.close()
    if view.state_dim != state_dim:
        raise FieldError("task.start_mean", f"has {view.state_dim} entries; {env_id}'s state "
                         f"({state}) has {state_dim}")
    if view.action_dim != action_dim:
        raise FieldError("task.action_max", f"has {view.action_dim} entries; {env_id} has "
                         f"{action_dim} actions")
    for i, a in enumerate(view.action_max):
        lo, hi = float(act_space.low[i]), float(act_space.high[i])
        if a > hi or -a < lo:
            raise FieldError(f"task.action_max[{i}]", f"{a} exceeds {env_id}'s bounds [{lo}, {hi}]")
    resolved = {
        "env": env_id,
        "subsample": subsample,
        "state": state,
        "env_kwargs": env_kwargs,
        "dt_secs": dt,
        "state_dim": state_dim,
        "action_dim": action_dim,
        "action_max": view.action_max,
        "start_mean": view.start_mean,
        "start_std": view.start_std,
        "cost": view.cost.to_table(),
    }
    for key, source in DERIVED.items():
        if key in s and _normal(s[key]) != _normal(resolved[key]):
            raise FieldError(f"plant.{key}", f"conflicts with {source}; set it there only")
    return resolved


def _normal(v):
    """Numbers compared as floats (TOML may hold 2 or 2.0)."""
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, (list, tuple)):
        return [_normal(x) for x in v]
    if isinstance(v, dict):
        return {k: _normal(x) for k, x in v.items()}
    return v


class GymPlant(Plant):
    """A Gymnasium environment behind the :class:`Plant` interface."""

    def __init__(self, settings: dict):
        self.settings = settings
        self.env = make_env(settings["env"], settings.get("env_kwargs", {}))
        self.subsample = int(settings["subsample"])
        self.internal = settings["state"] == "internal"
        self.state_dim = int(settings["state_dim"])
        self.action_dim = int(settings["action_dim"])
        self.action_max = [float(a) for a in settings["action_max"]]
        self.dt_secs = float(settings["dt_secs"])
        self.start_mean = np.asarray(settings["start_mean"], dtype=float)
        self.start_std = np.asarray(settings["start_std"], dtype=float)
        self._obs = None
        self._done = False

    def reset(self, seed: int) -> None:
        self._obs, _ = self.env.reset(seed=seed)
        self._done = False
        if self.internal:
            rng = np.random.default_rng(seed)
            x0 = self.start_mean + self.start_std * rng.standard_normal(self.state_dim)
            self.env.unwrapped.state = x0
            if hasattr(self.env.unwrapped, "last_u"):
                self.env.unwrapped.last_u = None

    def apply(self, action: list[float]) -> None:
        a = np.asarray(action, dtype=self.env.action_space.dtype)
        for _ in range(self.subsample):
            if self._done:
                return
            self._obs, _r, terminated, truncated, _info = self.env.step(a)
            if terminated or truncated:
                self._done = True
                log.warning("the environment %s; its last state is held to the episode's end",
                            "terminated" if terminated else "was truncated")

    def read_state(self) -> Sequence[float]:
        x = internal_state(self.env) if self.internal else np.asarray(self._obs, dtype=float)
        return [float(v) for v in x]

    def close(self) -> None:
        self.env.close()


def build(settings: dict):
    return GymPlant(settings), Cost.from_table(settings["cost"], int(settings["state_dim"]))


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["resolve"] or "--config" in argv:
        return cli.main(PROG, resolve, build, argv)
    # Standalone: python -m pilco_bridge.gym ENV --subsample N --experiment FILE ...
    p = cli.serve_parser(PROG)
    p.add_argument("env", help="the Gymnasium id, e.g. Pendulum-v1")
    p.add_argument("--subsample", type=int, default=None)
    p.add_argument("--state", choices=STATE_MODES, default=None)
    p.add_argument("--experiment", type=Path, required=True,
                   help="the experiment whose [task] and [cost] the plant takes")
    args = p.parse_args(argv)
    cli.init_logging()
    try:
        view = load_view(args.experiment)
        view.settings["env"] = args.env
        if args.subsample is not None:
            view.settings["subsample"] = args.subsample
            view.settings.pop("dt_secs", None)
        if args.state is not None:
            view.settings["state"] = args.state
        plant, cost = build(resolve(view))
    except (FieldError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    return cli.serve(plant, cost, args)


if __name__ == "__main__":
    sys.exit(main())
