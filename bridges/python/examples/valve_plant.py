#!/usr/bin/env python3
"""The throttle valve of sim-valve (PILCO paper Eq. 17), written again in
Python on pilco_bridge: a plant nobody wrote in Rust, for the end-to-end
tests and as an example of a simulator behind the Plant class.

    valve_plant.py resolve --experiment experiments/valve.toml
    valve_plant.py --config plant.toml --run RUN --connect tcp/127.0.0.1:7447 [--realtime]

State (α in degrees, ω in degrees per second), action the voltage. Per
sub-step h of the period dt, with τ = Cs + Kj/R·u − Ks·α: a valve at rest
sticks while |τ| ≤ Kf, else breaks away; a moving one follows
ω' = ω + h (τ − Kd ω − Kf sgn ω) and stops where ω changes sign; then
α ← α + h ω, with inelastic stops at 0° and 100°. The observation adds
Gaussian noise (σ 0.2°, 1°/s), seeded by the episode's seed. The start,
the bounds and the cost are the experiment's.
"""

import math
import random
import sys

from pilco_bridge import Cost, FieldError, Plant
from pilco_bridge import cli

# sim-valve's specification values.
KS, KD, KF, CS, KJ, R_OHM = 1.5, 3.0, 6.0, 20.0, 50.0, 4.0
ALPHA_MIN, ALPHA_MAX = 0.0, 100.0
NOISE = (0.2, 1.0)


class Valve(Plant):
    state_dim, action_dim = 2, 1

    def __init__(self, settings):
        self.dt_secs = settings["dt_secs"]
        self.substeps = settings["substeps"]
        self.action_max = settings["action_max"]
        self.start = settings["start_mean"]
        self.alpha = self.omega = 0.0
        self.rng = random.Random(0)

    def reset(self, seed):
        self.rng = random.Random(seed)
        self.alpha, self.omega = self.start

    def apply(self, action):
        h = self.dt_secs / self.substeps
        drive = CS + KJ / R_OHM * action[0]
        a, w = self.alpha, self.omega
        for _ in range(self.substeps):
            tau = drive - KS * a
            if w == 0.0:
                if abs(tau) <= KF:
                    continue
                w = h * (tau - math.copysign(KF, tau))
            else:
                nxt = w + h * (tau - KD * w - math.copysign(KF, w))
                w = nxt if nxt * w > 0.0 else 0.0
            a += h * w
            if a <= ALPHA_MIN:
                a, w = ALPHA_MIN, max(w, 0.0)
            elif a >= ALPHA_MAX:
                a, w = ALPHA_MAX, min(w, 0.0)
        self.alpha, self.omega = a, w

    def read_state(self):
        return [self.alpha + self.rng.gauss(0.0, NOISE[0]),
                self.omega + self.rng.gauss(0.0, NOISE[1])]


def resolve(view):
    if view.state_dim != 2 or view.action_dim != 1:
        raise FieldError("task.start_mean", "the valve has 2 states (α, ω) and 1 action")
    if view.cost.wrap_angles:
        raise FieldError("cost.wrap_angles", "the valve has no wrapping angle")
    s = view.settings
    for k in s:
        if k not in ("dt_secs", "substeps", "action_max", "start_mean", "cost"):
            raise FieldError(f"plant.{k}", "unknown setting of the Python valve")
    resolved = {
        "dt_secs": float(s.get("dt_secs", 0.2)),
        "substeps": int(s.get("substeps", 2000)),
        "action_max": view.action_max,
        "start_mean": view.start_mean,
        "cost": view.cost.to_table(),
    }
    # The experiment is the one source of the bounds, the start and the cost.
    for key, source in (("action_max", "task.action_max"), ("start_mean", "task.start_mean"),
                        ("cost", "[cost]")):
        if key in s and s[key] != resolved[key]:
            raise FieldError(f"plant.{key}", f"conflicts with {source}; set it there only")
    return resolved


def build(settings):
    return Valve(settings), Cost.from_table(settings["cost"], 2)


if __name__ == "__main__":
    sys.exit(cli.main("valve_plant", resolve, build))
