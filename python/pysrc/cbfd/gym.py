"""A Gymnasium environment on cbfd's stepper, and the robust CBF safety filter.

Importing this module registers ``cbfd/WaterVehicle-v0`` and the other shipped
scenarios (``cbfd/<Name>-v0``, the file's name in CamelCase; the files are built into
the module). ``register_scenarios(folder)`` registers a folder of your own.

The reward is progress to the goal: the decrease of the distance from the goal's
centre (over the goal's states) in the step, so an episode's return is how much
closer it ended; 0 for a scenario without a goal. ``info["cost"]`` is 1 on a step
that ends inside an obstacle (some ``h < 0``), else 0: the safety-gymnasium
convention.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import gymnasium
import numpy as np
from gymnasium import spaces

from . import Episode, Scenario, _cbfd

__all__ = ["CbfdEnv", "SafetyFilter", "register_scenarios"]


class CbfdEnv(gymnasium.Env):
    """One scenario as a Gymnasium environment: the state is the observation, the
    control the action, ``disturbance`` one of cbfd's (``none``, ``random``,
    ``worst``, ``constant:W``, ``knots:..``)."""

    metadata: Dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        scenario: Union[Scenario, str, os.PathLike, None] = None,
        disturbance: str = "random",
        seed: Optional[int] = None,
        max_steps: Optional[int] = None,
        scenario_toml: Optional[str] = None,
    ) -> None:
        super().__init__()
        if isinstance(scenario, Scenario):
            self.scenario = scenario
        elif scenario is not None:
            self.scenario = Scenario(os.fspath(scenario))
        elif scenario_toml is not None:
            self.scenario = Scenario.from_toml(scenario_toml)
        else:
            raise ValueError("argument `scenario`: a Scenario, a path, or scenario_toml")
        self.disturbance = disturbance
        self.max_steps = int(max_steps) if max_steps is not None else self.scenario.horizon
        n, m = self.scenario.n, self.scenario.m
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        bounds = self.scenario.u_bounds
        if bounds is None:
            self.action_space = spaces.Box(-np.inf, np.inf, shape=(m,), dtype=np.float64)
        else:
            self.action_space = spaces.Box(bounds[0], bounds[1], dtype=np.float64)
        self._x0_low, self._x0_high = self.scenario.x0_bounds
        goal = self.scenario.goal
        self._goal = None if goal is None else (np.asarray(goal[0]), np.asarray(goal[1]))
        self._episode: Optional[Episode] = None
        self._x = np.zeros(n)
        self._steps = 0
        self._distance = 0.0
        self._pending_seed = seed
        # Check that the disturbance is one cbfd knows now, not at the first reset.
        Episode(self.scenario, self._x0_low, disturbance, 0, 1)

    @property
    def state(self) -> np.ndarray:
        """The state now (what the last observation was)."""
        return self._x.copy()

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[np.ndarray, Dict[str, Any]]:
        if seed is None and self._pending_seed is not None:
            seed, self._pending_seed = self._pending_seed, None
        super().reset(seed=seed)
        if options is not None and "x0" in options:
            x0 = np.asarray(options["x0"], dtype=np.float64)
        else:
            x0 = self.np_random.uniform(self._x0_low, self._x0_high)
        w_seed = int(self.np_random.integers(0, 2**63 - 1))
        self._episode = Episode(self.scenario, x0, self.disturbance, w_seed, self.max_steps)
        self._x = self._episode.state()
        self._steps = 0
        self._distance = self._goal_distance(self._x)
        return self._x.copy(), {"h": self.scenario.h(self._x)}

    def _goal_distance(self, x: np.ndarray) -> float:
        if self._goal is None:
            return 0.0
        idx, center = self._goal
        return float(np.sqrt(np.sum((x[idx] - center) ** 2)))

    def step(self, action: Any) -> Tuple[np.ndarray, float, bool, bool, Dict[str, Any]]:
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        x, w, end, h, expert_u, status, distance, inside = self._episode.advance(action)
        self._x = x
        self._steps += 1
        reward = self._distance - distance
        self._distance = distance
        terminated = end == "goal" or end == "collision"
        truncated = not terminated and (end == "horizon" or self._steps >= self.max_steps)
        info = {
            "cost": 1.0 if inside else 0.0,
            "h": h,
            "w": w,
            "expert_u": expert_u,
            "qp_status": status,
        }
        # `x` is a new array each step: the caller may keep it.
        return x, reward, terminated, truncated, info


class SafetyFilter(gymnasium.ActionWrapper):
    """The robust CBF QP as a shield: the agent's action is the QP's ``u_ref``, and the
    environment gets the QP's solution. ``info["filtered"]`` says whether it changed
    the action."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, CbfdEnv):
            raise ValueError("SafetyFilter wraps a cbfd.gym.CbfdEnv")
        self._base = base
        self._filtered = False

    def action(self, action: Any) -> np.ndarray:
        u_ref = np.asarray(action, dtype=np.float64).reshape(self._base.scenario.m)
        safe = self._base.scenario.solve(self._base.state, u_ref=u_ref)
        u = np.asarray(safe.u)
        self._filtered = bool(np.any(np.abs(u - u_ref) > 1e-12 * (1.0 + np.abs(u_ref))))
        return u

    def step(self, action: Any) -> Tuple[np.ndarray, float, bool, bool, Dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        info["filtered"] = self._filtered
        return obs, reward, terminated, truncated, info


def _camel(stem: str) -> str:
    return "".join(part.capitalize() for part in stem.split("_"))


def register_scenarios(config_dir: Optional[Union[str, os.PathLike]] = None) -> Dict[str, str]:
    """Registers ``cbfd/<Name>-v0`` for every scenario file in ``config_dir`` (default:
    the shipped ones, built into the module); returns the ids and their sources."""
    ids: Dict[str, str] = {}
    if config_dir is None:
        entries = [(name, {"scenario_toml": text}, f"shipped {name}.toml") for name, text in _cbfd.shipped_scenarios()]
    else:
        entries = [(p.stem, {"scenario": str(p)}, str(p)) for p in sorted(Path(config_dir).glob("*.toml"))]
    for name, kwargs, source in entries:
        env_id = f"cbfd/{_camel(name)}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=CbfdEnv, kwargs=kwargs)
        ids[env_id] = source
    return ids


register_scenarios()
