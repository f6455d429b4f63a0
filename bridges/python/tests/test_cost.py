"""The plant's cost: the experiment's sum of saturating costs, angle
errors as chords (docs/protocol.md §4, RolloutMsg)."""

import math

import pytest

from pilco_bridge import Cost, FieldError


def test_single_term_is_the_valve_cost():
    c = Cost.from_table({"target": [90.0, 0.0], "weights": [0.01, 0.0]}, 2)
    # sim-valve: 1 − exp(−½ · 0.01 · (10 − 90)²) at the start.
    assert c([10.0, 5.0]) == pytest.approx(1 - math.exp(-0.5 * 0.01 * 80**2), rel=1e-15)
    assert c([90.0, 123.0]) == 0.0


def test_sum_of_terms_and_wrapped_angle():
    c = Cost.from_table({"target": [0.0, 0.0], "weights": [[2.0, 0.3], [8.0, 0.0]],
                         "wrap_angles": [0]}, 2)
    theta, rate = 3.0, 0.5
    chord2 = (math.cos(theta) - 1) ** 2 + math.sin(theta) ** 2
    want = (1 - math.exp(-0.5 * (2.0 * chord2 + 0.3 * rate**2))) + (1 - math.exp(-0.5 * 8.0 * chord2))
    assert c([theta, rate]) == pytest.approx(want, rel=1e-14)
    # 2π-periodic in the wrapped angle.
    assert c([theta + 2 * math.pi, rate]) == pytest.approx(want, rel=1e-12)
    assert c.to_table() == {"target": [0.0, 0.0], "weights": [[2.0, 0.3], [8.0, 0.0]],
                            "wrap_angles": [0]}


@pytest.mark.parametrize("table, field", [
    ({"target": [0.0], "weights": [1.0]}, "cost.target"),
    ({"target": [0.0, 0.0], "weights": [1.0]}, "cost.weights"),
    ({"target": [0.0, 0.0], "weights": [1.0, -1.0]}, "cost.weights[1]"),
    ({"target": [0.0, 0.0], "weights": [1.0, 1.0], "wrap_angles": [2]}, "cost.wrap_angles"),
])
def test_bad_costs_name_the_field(table, field):
    with pytest.raises(FieldError) as e:
        Cost.from_table(table, 2)
    assert e.value.field == field
