"""The Gymnasium environment and the safety filter."""

import numpy as np
import gymnasium
from gymnasium.utils.env_checker import check_env

import cbfd
import cbfd.gym
from cbfd.gym import CbfdEnv, SafetyFilter
from conftest import ROOT

WATER = str(ROOT / "config" / "water_vehicle.toml")


def test_the_shipped_scenarios_are_registered():
    for name in ["WaterVehicle", "WaterVehicleTurnLimited", "DoubleIntegrator", "RobotTeam"]:
        assert f"cbfd/{name}-v0" in gymnasium.registry
    env = gymnasium.make("cbfd/WaterVehicle-v0", disturbance="worst")
    obs, info = env.reset(seed=3)
    assert obs.shape == (3,) and "h" in info


def test_it_passes_gymnasiums_checker():
    check_env(CbfdEnv(WATER, max_steps=50), skip_render_check=True)
    check_env(CbfdEnv(str(ROOT / "config" / "water_vehicle_turn_limited.toml"), max_steps=50), skip_render_check=True)


def episodes(env, count, seed, act):
    out = []
    for e in range(count):
        obs, _ = env.reset(seed=seed + e)
        rng = np.random.default_rng(seed + e)
        trajectory = [obs]
        while True:
            obs, reward, terminated, truncated, info = env.step(act(rng, obs))
            trajectory.append(obs)
            if terminated or truncated:
                break
        out.append(np.array(trajectory))
    return out


def test_a_fixed_seed_gives_the_same_trajectories_twice():
    act = lambda rng, obs: rng.normal(size=1)
    a = episodes(CbfdEnv(WATER, max_steps=300), 20, 11, act)
    b = episodes(CbfdEnv(WATER, max_steps=300), 20, 11, act)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    c = episodes(CbfdEnv(WATER, max_steps=300), 20, 12, act)
    assert not all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, c))


def collisions(env, count, seed):
    hits = 0
    filtered = 0
    for e in range(count):
        env.reset(seed=seed + e)
        env.action_space.seed(seed + e)
        while True:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            filtered += info.get("filtered", False)
            if info["cost"] > 0:
                hits += 1
            if terminated or truncated:
                break
    return hits, filtered


def test_the_filter_keeps_a_random_agent_safe_under_the_worst_disturbance():
    # A random turn rate in [-3, 3] rad/s, every step, for 20 s.
    def env(filtered):
        e = CbfdEnv(WATER, disturbance="worst", max_steps=2000)
        e.action_space = gymnasium.spaces.Box(-3.0, 3.0, shape=(1,), dtype=np.float64)
        return SafetyFilter(e) if filtered else e

    unsafe, _ = collisions(env(False), 100, 100)
    assert unsafe > 0, "the random agent alone never collides: the test could not fail"
    safe, changed = collisions(env(True), 100, 100)
    assert safe == 0 and changed > 0, (safe, changed)


def test_info_carries_cost_h_and_the_expert():
    env = CbfdEnv(WATER)
    env.reset(seed=1)
    _, reward, _, _, info = env.step(np.array([0.0]))
    assert set(info) >= {"cost", "h", "expert_u", "qp_status"}
    x = env.state
    assert np.array_equal(info["h"], env.scenario.h(x))
    assert np.array_equal(info["expert_u"], env.scenario.expert(x))
    assert info["qp_status"] == "solved" and info["cost"] == 0.0
    assert isinstance(reward, float)
