"""cbfd from Python: robust control barrier functions under bounded disturbance.

The numbers come from cbfd's Rust crates, the same code the CLI and the daemon run:
``Scenario`` (the rows, the expert QP, the stepper), ``Network`` (the deployed f32
kernel), ``Client`` (a client of a running ``cbfd controller``), and ``simulate``,
``evaluate`` and ``certify``, which return what the CLI prints with ``--json``.
``cbfd.gym`` has the Gymnasium environment and the safety filter.
"""

from __future__ import annotations

import json as _json
from typing import Any, Dict, List, Optional, Sequence

from . import _cbfd
from ._cbfd import Client, Episode, Network, Scenario, ScenarioError, Solution

__all__ = [
    "Client",
    "Episode",
    "Network",
    "Scenario",
    "ScenarioError",
    "Solution",
    "certify",
    "evaluate",
    "simulate",
]


def simulate(
    scenario: Scenario,
    policy: str = "exact",
    network: Optional[Network] = None,
    disturbance: str = "random",
    episodes: int = 100,
    seed: int = 1,
) -> Dict[str, Any]:
    """Monte-Carlo episodes of one policy under one disturbance: ``cbfd simulate --json``."""
    return _json.loads(
        _cbfd.simulate_json(scenario, policy, network, disturbance, episodes, seed)
    )


def evaluate(
    scenario: Scenario,
    policies: Sequence[str] = ("exact",),
    disturbances: Sequence[str] = ("none", "random", "worst"),
    network: Optional[Network] = None,
    episodes: int = 100,
    seed: int = 1,
) -> List[Dict[str, Any]]:
    """Every policy under every disturbance: the cells of ``cbfd evaluate --json``."""
    return _json.loads(
        _cbfd.evaluate_json(
            scenario, list(policies), list(disturbances), network, episodes, seed
        )
    )


def certify(
    scenario: Scenario,
    network: Network,
    max_boxes: int = 20_000,
    seed: int = 1,
    hold: Optional[float] = None,
) -> Dict[str, Any]:
    """The certificate of ``network`` over the scenario's region: ``cbfd certify --json``
    (without the witnesses' commands and the files)."""
    return _json.loads(_cbfd.certify_json(scenario, network, max_boxes, seed, hold))
