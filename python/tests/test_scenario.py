"""The module's numbers are the CLI's: rows, expert, h and the network equal
`cbfd eval --json` on 200 states of every shipped scenario; batches equal loops."""

import json
import subprocess
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import cbfd
from conftest import CONFIGS, ROOT

STATES = 200


def draw(sc: cbfd.Scenario, count: int, seed: int) -> np.ndarray:
    lo, hi = sc.x0_bounds
    # X0 widened by a unit, so states outside the safe set and relaxed QPs come too.
    return np.random.default_rng(seed).uniform(lo - 1.0, hi + 1.0, size=(count, sc.n))


def cli_eval(cbfd_bin, config, x, weights=None):
    args = [str(cbfd_bin), "eval", "--config", str(config), "--state", ",".join(repr(float(v)) for v in x), "--json"]
    if weights is not None:
        args += ["--weights", str(weights)]
    out = subprocess.run(args, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    return json.loads(out)


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_rows_expert_and_h_equal_the_cli(cbfd_bin, config):
    sc = cbfd.Scenario(str(config))
    xs = draw(sc, STATES, seed=7)
    with ThreadPoolExecutor(2) as pool:
        evals = list(pool.map(lambda x: cli_eval(cbfd_bin, config, x), xs))
    A, b = sc.rows(xs)
    h = sc.h(xs)
    qp = sc.solve(xs, solver="clarabel")
    u_ref = sc.reference(xs)
    for i, (x, e) in enumerate(zip(xs, evals)):
        assert np.array_equal(u_ref[i], e["u_ref"]), (x, e["u_ref"])
        for k, bar in enumerate(e["barriers"]):
            assert h[i, k] == bar["h"], (x, k)
            assert np.array_equal(A[i, k], bar["lg_lf_h"]), (x, k)
            expected_b = -bar["psi_x"] - bar["p_opt"] + bar["rate_term"]
            assert b[i, k] == pytest.approx(expected_b, rel=1e-12, abs=1e-12), (x, k)
        # `cbfd eval`'s expert is the `qp` policy: Clarabel, bit for bit.
        assert np.array_equal(qp.u[i], e["u_qp"]), (x, qp.u[i], e["u_qp"])
        assert qp.status[i] == e["status"]
        # The exact expert agrees with it where the QP is solved.
        if e["status"] == "solved":
            assert np.allclose(sc.expert(x), e["u_qp"], rtol=1e-5, atol=1e-5), x


def test_the_network_equals_the_cli(cbfd_bin, root, trained_weights):
    config = root / "config" / "water_vehicle.toml"
    weights = trained_weights
    sc = cbfd.Scenario(str(config))
    net = cbfd.Network.load(str(weights), sc)
    xs = draw(sc, STATES, seed=8)
    with ThreadPoolExecutor(2) as pool:
        evals = list(pool.map(lambda x: cli_eval(cbfd_bin, config, x, weights), xs))
    u = net(xs)
    for i, e in enumerate(evals):
        assert np.array_equal(u[i], e["network_u"]), (xs[i], u[i], e["network_u"])


def test_a_network_of_another_scenario_is_refused(root, trained_weights):
    other = cbfd.Scenario(str(root / "config" / "water_vehicle_expr.toml"))
    with pytest.raises(ValueError, match="trained for scenario"):
        cbfd.Network.load(str(trained_weights), other)


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_batched_calls_equal_looped_ones(config):
    sc = cbfd.Scenario(str(config))
    xs = draw(sc, 50, seed=9)
    A, b = sc.rows(xs)
    h, u_ref, u = sc.h(xs), sc.reference(xs), sc.expert(xs)
    us = np.random.default_rng(3).uniform(-1, 1, size=(50, sc.m))
    ws = np.zeros((50, len(sc.w_bounds[0])))
    steps = sc.step(xs, us, ws)
    filtered = sc.expert(xs, u_ref=us)
    # An empty batch is an empty answer of the right shape.
    empty = np.zeros((0, sc.n))
    assert sc.expert(empty).shape == (0, sc.m) and sc.h(empty).shape == (0, len(sc.barrier_names))
    for i, x in enumerate(xs):
        a1, b1 = sc.rows(x)
        assert np.array_equal(a1, A[i]) and np.array_equal(b1, b[i])
        assert np.array_equal(sc.h(x), h[i])
        assert np.array_equal(sc.reference(x), u_ref[i])
        assert np.array_equal(sc.expert(x), u[i])
        assert np.array_equal(sc.expert(x, u_ref=us[i]), filtered[i])
        assert np.array_equal(sc.step(x, us[i], ws[i]), steps[i])


def test_a_scenario_without_disturbance_channels_steps_its_batches(tmp_path):
    text = (ROOT / "config" / "water_vehicle.toml").read_text()
    for old, new in [
        ("matrix = [[1.0], [1.0], [0.0]]", "matrix = [[], [], []]"),
        ("lower = [-0.1]", "lower = []"),
        ("upper = [0.1]", "upper = []"),
    ]:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / "no_w.toml"
    path.write_text(text)
    sc = cbfd.Scenario(str(path))
    assert len(sc.w_bounds[0]) == 0
    xs = draw(sc, 20, seed=4)
    us = np.random.default_rng(5).uniform(-1, 1, size=(20, sc.m))
    steps = sc.step(xs, us, np.zeros((20, 0)))
    assert not np.array_equal(steps, xs), "the batch was not stepped"
    for i, x in enumerate(xs):
        assert np.array_equal(sc.step(x, us[i], np.zeros(0)), steps[i])


def test_the_scenario_describes_itself(root):
    sc = cbfd.Scenario(str(root / "config" / "water_vehicle_turn_limited.toml"))
    assert (sc.n, sc.m, sc.dt) == (3, 1, 0.01)
    assert sc.state_names == ["x1", "x2", "x3"] or len(sc.state_names) == 3
    assert len(sc.barrier_names) == len(sc.h(np.array([8.5, 8.0, 0.3])))
    lo, hi = sc.u_bounds
    assert lo[0] == -5.0 and hi[0] == 5.0
    assert cbfd.Scenario(str(root / "config" / "water_vehicle.toml")).u_bounds is None
    window = sc.safe_window(np.array([8.0, 6.0, -2.29]))
    assert window is not None and window[0] == -5.0
    assert sc.safe_window(np.array([8.0, 6.0, -2.25])) is None
    text = (root / "config" / "double_integrator.toml").read_text()
    assert cbfd.Scenario.from_toml(text).n == 2


def test_simulate_equals_the_cli(cbfd_bin, root):
    config = root / "config" / "water_vehicle.toml"
    sc = cbfd.Scenario(str(config))
    py = cbfd.simulate(sc, policy="exact", disturbance="worst", episodes=20, seed=3)
    out = subprocess.run(
        [str(cbfd_bin), "simulate", "--config", str(config), "--policy", "exact", "--disturbance", "worst",
         "--episodes", "20", "--seed", "3", "--json"],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    assert py == json.loads(out)


def test_evaluate_and_certify_equal_the_cli(cbfd_bin, root, trained_weights, tmp_path):
    config = root / "config" / "water_vehicle.toml"
    sc = cbfd.Scenario(str(config))
    net = cbfd.Network.load(str(trained_weights), sc)
    cells = cbfd.evaluate(sc, policies=["exact", "nn"], disturbances=["none", "worst"], network=net, episodes=10, seed=2)
    out = subprocess.run(
        [str(cbfd_bin), "evaluate", "--config", str(config), "--weights", str(trained_weights),
         "--policy", "exact", "--policy", "nn", "--disturbance", "none", "--disturbance", "worst",
         "--episodes", "10", "--seed", "2", "--json", "--out", str(tmp_path / "evaluate")],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    assert cells == json.loads(out)
    report = cbfd.certify(sc, net, max_boxes=2000, seed=3)
    out = subprocess.run(
        [str(cbfd_bin), "certify", "--config", str(config), "--weights", str(trained_weights),
         "--max-boxes", "2000", "--seed", "3", "--json", "--out", str(tmp_path / "certify")],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    cli = json.loads(out)
    for key in ["verified", "proven_infeasible", "falsified", "undecided", "falsified_apart",
                "falsified_gap", "lipschitz", "hold", "boxes", "witnesses"]:
        assert report[key] == cli[key], key


def test_evaluate_sees_ctrl_c_between_cells(root):
    import os
    import signal
    import threading
    import time

    sc = cbfd.Scenario(str(root / "config" / "water_vehicle.toml"))
    # Twelve cells of 200 qp episodes: far longer than the half second before Ctrl-C.
    policies, disturbances = ["qp", "exact", "nominal-qp"], ["none", "random", "worst", "constant:0.1"]
    timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    # A shell starts background jobs with SIGINT ignored, and Python keeps that: put
    # Python's own handler in place, as an interactive session has it.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        t0 = time.monotonic()
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            cbfd.evaluate(sc, policies=policies, disturbances=disturbances, episodes=200, seed=1)
        interrupted_after = time.monotonic() - t0
    finally:
        timer.cancel()
        # None: the handler was set outside Python, which Python cannot put back.
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    t0 = time.monotonic()
    cbfd.evaluate(sc, policies=policies[:1], disturbances=disturbances[:1], episodes=200, seed=1)
    one_cell = time.monotonic() - t0
    # Seen at the end of the cell running at the signal, not after all twelve.
    assert interrupted_after < 0.5 + 3 * one_cell + 1.0, (interrupted_after, one_cell)
