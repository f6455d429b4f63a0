"""The Gymnasium adapter: resolution against the experiment, the state
mapping, subsampling, and the program lab runs."""

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from pilco_bridge import FieldError, load_view
from pilco_bridge.experiment import view_of
from pilco_bridge.gym import GymPlant, build, resolve

from conftest import REPO

PENDULUM = REPO / "experiments" / "pendulum.toml"


def pendulum_doc():
    return tomllib.loads(PENDULUM.read_text())


def test_pendulum_resolves_from_the_experiment():
    s = resolve(load_view(PENDULUM))
    assert s["env"] == "Pendulum-v1" and s["subsample"] == 3 and s["state"] == "internal"
    assert s["dt_secs"] == pytest.approx(0.15, abs=1e-12)
    assert (s["state_dim"], s["action_dim"], s["action_max"]) == (2, 1, [2.0])
    assert s["start_mean"] == [math.pi, 0.0]
    assert s["cost"] == {"target": [0.0, 0.0], "weights": [2.0, 0.3], "wrap_angles": [0]}
    # Resolving the result again gives the same (lab's contract).
    doc = pendulum_doc()
    doc["plant"] = {"binary": "pilco-gym", **s}
    assert resolve(view_of(doc)) == s


@pytest.mark.parametrize("change, field", [
    (lambda d: d["plant"].update(env="NoSuchEnv-v0"), "plant.env"),
    (lambda d: d["plant"].pop("env"), "plant.env"),
    (lambda d: d["plant"].update(subsample=0), "plant.subsample"),
    (lambda d: d["plant"].update(state="pixels"), "plant.state"),
    (lambda d: d["plant"].update(dt_secs=0.05), "plant.dt_secs"),
    (lambda d: d["plant"].update(colour="red"), "plant.colour"),
    (lambda d: d["task"].update(action_max=[3.0]), "task.action_max[0]"),
    (lambda d: d["plant"].update(state="observation"), "task.start_mean"),
    (lambda d: d["plant"].update(env="CartPole-v1"), "plant.env"),  # discrete actions
])
def test_what_does_not_fit_is_refused_naming_the_field(change, field):
    doc = pendulum_doc()
    change(doc)
    with pytest.raises(FieldError) as e:
        resolve(view_of(doc))
    assert e.value.field == field


def test_observation_mode_is_the_gym_observation():
    doc = pendulum_doc()
    doc["plant"]["state"] = "observation"
    doc["task"].update(start_mean=[-1.0, 0.0, 0.0], start_std=[0.1, 0.2, 0.1])
    doc["cost"] = {"target": [1.0, 0.0, 0.0], "weights": [2.0, 2.0, 0.3]}
    plant, cost = build(resolve(view_of(doc)))
    plant.reset(5)
    cos, sin, rate = plant.read_state()
    assert cos**2 + sin**2 == pytest.approx(1.0)
    assert cost([1.0, 0.0, 0.0]) == 0.0


def test_internal_state_starts_from_the_experiment_and_subsamples():
    plant, cost = build(resolve(load_view(PENDULUM)))
    starts = []
    for seed in range(200):
        plant.reset(seed)
        starts.append(plant.read_state())
    starts = np.array(starts)
    # N(start_mean, start_std²): 200 draws, mean within 4 standard errors.
    assert np.all(np.abs(starts.mean(axis=0) - [math.pi, 0.0]) < 4 * 0.1 / math.sqrt(200))
    assert np.all(np.abs(starts.std(axis=0) - 0.1) < 0.03)
    plant.reset(1)
    again = GymPlant(plant.settings)
    again.reset(1)
    assert plant.read_state() == again.read_state()  # seeded
    # One plant step is 3 environment steps of the held torque: compare
    # with stepping the environment by hand.
    ref = GymPlant({**plant.settings, "subsample": 1})
    ref.reset(1)
    for _ in range(3):
        ref.apply([1.5])
    plant.apply([1.5])
    assert plant.read_state() == pytest.approx(ref.read_state(), rel=1e-12)
    assert cost([0.0, 0.0]) == 0.0
    assert cost([math.pi, 0.0]) == pytest.approx(1 - math.exp(-0.5 * 2.0 * 4.0))


def test_the_program_resolves_and_refuses_as_lab_expects(tmp_path):
    out = subprocess.run([sys.executable, "-m", "pilco_bridge.gym", "resolve", "--experiment",
                          str(PENDULUM)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    printed = tomllib.loads(out.stdout)
    assert printed["plots"] is False
    assert printed["settings"] == resolve(load_view(PENDULUM))
    bad = tmp_path / "bad.toml"
    bad.write_text(PENDULUM.read_text().replace("subsample = 3", "subsample = -3"))
    out = subprocess.run([sys.executable, "-m", "pilco_bridge.gym", "resolve", "--experiment",
                          str(bad)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "experiment field `plant.subsample`" in out.stderr
