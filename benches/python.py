"""cbfd from Python, measured: the expert per call, batched throughput, the client's
round trip beside `cbfd bench`'s in the same run, and the environment's step rate.

    python benches/python.py [--quick]

Run from the repository root after `pip install ./python` and `cargo build --release`.
Prints one JSON object; docs/python.md has the numbers and this command.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

import cbfd
from cbfd.gym import CbfdEnv

CONFIG = "config/water_vehicle.toml"
BIN = os.environ.get("CBFD_BIN", "target/release/cbfd")
QUICK = "--quick" in sys.argv


def percentiles(ns):
    ns = np.asarray(ns)
    return {"p50": float(np.median(ns)), "p90": float(np.percentile(ns, 90)), "p99": float(np.percentile(ns, 99))}


def per_call(sc, count):
    x = np.array([8.5, 8.0, 0.3])
    clock = time.perf_counter_ns
    timer = [(-clock() + clock()) for _ in range(10_000)]
    ts = []
    for _ in range(count):
        t0 = clock()
        sc.expert(x)
        ts.append(clock() - t0)
    return {"expert_ns": percentiles(ts), "timer_ns_p50": float(np.median(timer))}


def batched(sc, count, repeats):
    lo, hi = sc.x0_bounds
    xs = np.random.default_rng(1).uniform(lo, hi, size=(count, sc.n))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sc.expert(xs)
        rates.append(count / (time.perf_counter() - t0))
    return {"states": count, "states_per_s_median": float(np.median(rates))}


def client_round_trip(samples):
    prefix = f"cbfdbench{os.getpid()}_"
    env = dict(os.environ, CBFD_IOX_PREFIX=prefix)
    proc = subprocess.Popen(
        [BIN, "controller", "--config", CONFIG, "--instance", "pybench", "--policy", "exact"],
        env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    ready = threading.Event()
    threading.Thread(target=lambda: [ready.set() for line in proc.stdout if "event-driven" in line], daemon=True).start()
    if not ready.wait(20):
        proc.kill()
        raise RuntimeError("the controller did not come up")
    try:
        client = cbfd.Client("pybench", prefix=prefix)
        sc = cbfd.Scenario(CONFIG)
        lo, hi = sc.x0_bounds
        xs = np.random.default_rng(2).uniform(lo, hi, size=(samples, 3))
        for x in xs[:200]:
            client.control(x, timeout=5.0)
        trips = [client.control(x, timeout=5.0)[1]["round_trip_ns"] for x in xs]
        del client
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(10)
    rust = subprocess.run(
        [BIN, "bench", "--config", CONFIG, "--policies", "exact", "--samples", str(samples), "--json"],
        check=True, capture_output=True, text=True,
    )
    bench = json.loads(rust.stdout)["round_trip_ns"]
    python = percentiles(trips)
    return {
        "python_client_ns": python,
        "rust_bench_event_ns": bench["exact/event"],
        "ratio_p50": python["p50"] / bench["exact/event"]["p50"],
    }


def env_steps(count):
    env = CbfdEnv(CONFIG, disturbance="random", max_steps=count + 1)
    env.reset(seed=1)
    u = np.array([0.1])
    t0 = time.perf_counter()
    done = 0
    while done < count:
        _, _, terminated, truncated, _ = env.step(u)
        done += 1
        if terminated or truncated:
            env.reset()
    return {"steps": count, "steps_per_s": count / (time.perf_counter() - t0)}


def main():
    sc = cbfd.Scenario(CONFIG)
    out = {
        "per_call": per_call(sc, 20_000 if QUICK else 200_000),
        "batched": batched(sc, 100_000, 3 if QUICK else 9),
        "client": client_round_trip(2_000 if QUICK else 20_000),
        "env": env_steps(20_000 if QUICK else 200_000),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
