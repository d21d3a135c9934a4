"""The client, against a real `cbfd controller` process that the test starts and ends
by its pid, in a shared-memory domain of its own."""

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import cbfd
from conftest import ROOT

WATER = str(ROOT / "config" / "water_vehicle.toml")


def leftovers(prefix):
    found = []
    for folder in ["/dev/shm", "/tmp/iceoryx2"]:
        for dirpath, _, files in os.walk(folder):
            found += [os.path.join(dirpath, f) for f in files if prefix in f]
    return found


@pytest.fixture
def controller(cbfd_bin):
    prefix = f"cbfdpy{os.getpid()}x{time.monotonic_ns() % 100000}_"
    instance = "pyclient"
    proc = subprocess.Popen(
        [str(cbfd_bin), "controller", "--config", WATER, "--instance", instance, "--policy", "exact"],
        cwd=ROOT,
        env=dict(os.environ, CBFD_IOX_PREFIX=prefix),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    ready = threading.Event()

    def watch():
        for line in proc.stdout:
            if "event-driven" in line:
                ready.set()

    threading.Thread(target=watch, daemon=True).start()
    assert ready.wait(20), "the controller did not come up"
    yield proc, instance, prefix
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
    proc.wait(10)
    for f in leftovers(prefix):
        os.remove(f)


def test_the_client_gets_the_controllers_control(controller):
    proc, instance, prefix = controller
    client = cbfd.Client(instance, prefix=prefix)
    sc = cbfd.Scenario(WATER)
    lo, hi = sc.x0_bounds
    for x in np.random.default_rng(4).uniform(lo, hi, size=(50, 3)):
        u, info = client.control(x, timeout=5.0)
        assert np.array_equal(u, sc.expert(x)), x
        assert info["status"] == "solved"
        assert info["round_trip_ns"] > 0 and info["compute_ns"] >= 0
    with pytest.raises(ValueError, match="entry \\[2\\] is NaN"):
        client.control(np.array([8.5, 8.0, np.nan]))
    with pytest.raises(ValueError, match="the controller refused the state"):
        client.control(np.array([8.5, 8.0]), timeout=5.0)
    del client


def test_a_killed_controller_gives_a_timeout_not_a_hang(controller):
    proc, instance, prefix = controller
    client = cbfd.Client(instance, prefix=prefix)
    x = np.array([8.5, 8.0, 0.3])
    client.control(x, timeout=5.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    start = time.monotonic()
    with pytest.raises(TimeoutError, match="no controller answered within 0.5 s"):
        client.control(x, timeout=0.5)
    assert time.monotonic() - start < 3.0
    del client
