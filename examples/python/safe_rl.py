"""Train a small policy on the water vehicle with the Gymnasium environment and the
robust CBF safety filter, then count its collisions with and without the filter.

The policy is a linear map of the heading error to the turn rate, trained by random
search on the return (progress to the goal): a stand-in for any RL agent, which the
filter shields during training and at deployment.

    python examples/python/safe_rl.py
"""

import numpy as np

import cbfd.gym
from cbfd.gym import CbfdEnv, SafetyFilter

CONFIG = "config/water_vehicle.toml"
STEPS = 1500


def features(obs):
    x1, x2, theta = obs
    error = np.arctan2(1.0 - x2, 1.0 - x1) - theta
    return np.array([np.sin(error), np.cos(error), 1.0])


def rollout(env, weights, seed):
    obs, _ = env.reset(seed=seed)
    total, hits = 0.0, 0
    while True:
        u = np.clip(np.array([features(obs) @ weights]), -3.0, 3.0)
        obs, reward, terminated, truncated, info = env.step(u)
        total += reward
        hits += int(info["cost"] > 0)
        if terminated or truncated:
            return total, hits


def main():
    rng = np.random.default_rng(1)
    shielded = SafetyFilter(CbfdEnv(CONFIG, disturbance="random", max_steps=STEPS))
    weights = np.zeros(3)
    best = np.mean([rollout(shielded, weights, s)[0] for s in range(3)])
    for it in range(8):
        trial = weights + 0.5 * rng.normal(size=3)
        score = np.mean([rollout(shielded, trial, s)[0] for s in range(3)])
        if score > best:
            weights, best = trial, score
        print(f"iteration {it}: return {best:.3f}")
    bare = CbfdEnv(CONFIG, disturbance="worst", max_steps=STEPS)
    filtered = SafetyFilter(CbfdEnv(CONFIG, disturbance="worst", max_steps=STEPS))
    for name, env in [("without the filter", bare), ("with the filter", filtered)]:
        hits = sum(rollout(env, weights, 100 + s)[1] > 0 for s in range(10))
        print(f"{name}: {hits} of 10 episodes under `worst` touch an obstacle")


if __name__ == "__main__":
    main()
