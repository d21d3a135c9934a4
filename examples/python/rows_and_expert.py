"""Load a scenario, read its robust rows at a state, ask the expert, and filter a
batch of controls: the rows and the QP that cbfd's controller runs, from Python.

    python examples/python/rows_and_expert.py [config/water_vehicle.toml]
"""

import sys

import numpy as np

import cbfd

path = sys.argv[1] if len(sys.argv) > 1 else "config/water_vehicle.toml"
sc = cbfd.Scenario(path)
print(sc, "states", sc.state_names, "inputs", sc.input_names)

x = np.array([8.5, 8.0, 0.3])[: sc.n] if sc.n == 3 else sc.x0_bounds[0]
A, b = sc.rows(x)
for name, a, bi, h in zip(sc.barrier_names, A, b, sc.h(x)):
    print(f"{name:12s} h = {h:9.4f}   row {a} . u >= {bi:.4f}")
solution = sc.solve(x)
print("u_ref", sc.reference(x), "-> expert", solution.u, solution.status)
if sc.m == 1:
    print("safe controls", sc.safe_window(x))

# A batch: 10 000 states of X0, each with a random nominal control, filtered at once.
rng = np.random.default_rng(0)
lo, hi = sc.x0_bounds
xs = rng.uniform(lo, hi, size=(10_000, sc.n))
nominal = rng.normal(size=(10_000, sc.m))
safe = sc.expert(xs, u_ref=nominal)
changed = np.any(np.abs(safe - nominal) > 1e-12, axis=1)
print(f"the filter changed {changed.mean():.1%} of 10 000 random controls")
