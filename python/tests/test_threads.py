"""Batched calls release the GIL: Python code runs while a batch is being solved."""

import threading
import time

import numpy as np

import cbfd
from conftest import ROOT


def test_a_batched_expert_releases_the_gil():
    sc = cbfd.Scenario(str(ROOT / "config" / "water_vehicle.toml"))
    lo, hi = sc.x0_bounds
    xs = np.random.default_rng(1).uniform(lo, hi, size=(400_000, 3))
    running = threading.Event()
    done = threading.Event()
    ticks_while_running = 0

    def solve():
        running.set()
        sc.expert(xs)
        done.set()

    worker = threading.Thread(target=solve)
    worker.start()
    running.wait()
    # This loop holds the GIL between ticks; it only runs while the batch does if the
    # batch has released it.
    while not done.is_set():
        ticks_while_running += 1
        time.sleep(0)
    worker.join()
    assert ticks_while_running > 100, ticks_while_running


def test_two_threads_solve_batches_at_once():
    sc = cbfd.Scenario(str(ROOT / "config" / "water_vehicle.toml"))
    lo, hi = sc.x0_bounds
    xs = np.random.default_rng(2).uniform(lo, hi, size=(200_000, 3))
    expected = sc.expert(xs)
    inside = 0
    most_inside = 0
    lock = threading.Lock()
    results = [None, None]

    def solve(i):
        nonlocal inside, most_inside
        with lock:
            inside += 1
            most_inside = max(most_inside, inside)
        results[i] = sc.expert(xs)
        with lock:
            inside -= 1

    threads = [threading.Thread(target=solve, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most_inside == 2
    assert all(np.array_equal(r, expected) for r in results)
