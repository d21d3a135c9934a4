"""Bad input gets a clear error naming what is wrong, and no panic crosses into Python."""

import numpy as np
import pytest

import cbfd
from conftest import ROOT

WATER = str(ROOT / "config" / "water_vehicle.toml")


def test_a_bad_scenario_names_the_key_and_column():
    text = (ROOT / "config" / "double_integrator.toml").read_text().replace("dt = 0.01", "dt = -1.0")
    with pytest.raises(cbfd.ScenarioError, match="dt"):
        cbfd.Scenario.from_toml(text)
    with pytest.raises(cbfd.ScenarioError, match="column"):
        cbfd.Scenario.from_toml("name = 3")
    with pytest.raises(ValueError):
        cbfd.Scenario.from_toml("name = 3")
    with pytest.raises(cbfd.ScenarioError, match="no_such_file"):
        cbfd.Scenario("no_such_file.toml")


@pytest.mark.parametrize("bad, message", [
    (np.zeros(2), r"argument `x`: expected shape \(3,\) or \(N, 3\)"),
    (np.zeros((4, 2)), r"expected shape"),
    (np.zeros((2, 3, 1)), r"expected shape"),
    (np.array([8.0, np.nan, 0.0]), r"entry \[1\] is NaN"),
    (np.array([[8.0, 5.0, 0.0], [8.0, 5.0, np.inf]]), r"entry \[1, 2\] is inf"),
    ("abc", r"argument `x`: not an array of numbers"),
])
def test_wrong_shapes_and_non_finite_states_are_refused(bad, message):
    sc = cbfd.Scenario(WATER)
    for call in (sc.h, sc.rows, sc.expert, sc.reference):
        with pytest.raises(ValueError, match=message):
            call(bad)


def test_wrong_controls_solvers_and_policies_are_refused():
    sc = cbfd.Scenario(WATER)
    x = np.array([8.5, 8.0, 0.3])
    with pytest.raises(ValueError, match="argument `u_ref`"):
        sc.expert(x, u_ref=np.array([np.nan]))
    with pytest.raises(ValueError, match="argument `u_ref`"):
        sc.expert(np.stack([x, x]), u_ref=np.zeros((3, 1)))
    with pytest.raises(ValueError, match="argument `solver`: unknown solver `osqp`"):
        sc.solve(x, solver="osqp")
    with pytest.raises(ValueError, match="argument `policy`: unknown policy `best`"):
        cbfd.simulate(sc, policy="best")
    with pytest.raises(ValueError, match="argument `disturbance`"):
        cbfd.simulate(sc, disturbance="storm")
    with pytest.raises(ValueError, match="argument `w`"):
        sc.step(x, [0.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="argument `disturbance`"):
        cbfd.gym.CbfdEnv(WATER, disturbance="storm")
    with pytest.raises(ValueError, match="weights"):
        cbfd.simulate(sc, policy="nn")


def test_a_rust_panic_becomes_a_python_exception():
    with pytest.raises(RuntimeError, match="internal error: on purpose"):
        cbfd._cbfd._panic_for_test("on purpose")
    # The module still works after it.
    assert cbfd.Scenario(WATER).n == 3


import cbfd.gym  # noqa: E402
