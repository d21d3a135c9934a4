"""A network trained elsewhere: an nn.Sequential's state_dict in PyTorch's layout
(`Linear` k at module index 2k, its weight `[out, in]`, as
`safetensors.torch.save_file(net.state_dict(), path)` writes it), here written with
the safetensors package from numpy arrays (the example under examples/python/ makes
it with torch). It is imported, computes what PyTorch's `x @ W.T + b` computes,
serves from a real `cbfd controller` and certifies."""

import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from safetensors.numpy import save_file

import cbfd
from conftest import ROOT
from test_client import leftovers

WATER = str(ROOT / "config" / "water_vehicle.toml")


def sequential(seed, widths):
    """The state_dict of nn.Sequential(Linear, ReLU, ..., Linear)."""
    rng = np.random.default_rng(seed)
    tensors = {}
    for k in range(len(widths) - 1):
        scale = 1.0 / np.sqrt(widths[k])
        tensors[f"{2 * k}.weight"] = rng.uniform(-scale, scale, (widths[k + 1], widths[k])).astype(np.float32)
        tensors[f"{2 * k}.bias"] = rng.uniform(-scale, scale, widths[k + 1]).astype(np.float32)
    return tensors


def torch_forward(tensors, z):
    """PyTorch's forward of the Sequential (in float64: the reference)."""
    layers = len(tensors) // 2
    for k in range(layers):
        w, b = tensors[f"{2 * k}.weight"].astype(np.float64), tensors[f"{2 * k}.bias"].astype(np.float64)
        z = z @ w.T + b
        if k + 1 < layers:
            z = np.maximum(z, 0.0)
    return z


def features(x):
    """The water vehicle's feature map (the paper's): x1, x2, sin, cos of the heading."""
    return np.stack([x[:, 0], x[:, 1], np.sin(x[:, 2]), np.cos(x[:, 2])], axis=1)


@pytest.fixture
def state_dict(tmp_path):
    tensors = sequential(7, [4, 16, 16, 1])
    path = tmp_path / "net.safetensors"
    save_file(tensors, str(path))
    return tensors, path


def test_the_network_computes_what_pytorch_computes(state_dict):
    tensors, path = state_dict
    sc = cbfd.Scenario(WATER)
    net = cbfd.Network.from_torch(str(path), sc)
    lo, hi = sc.x0_bounds
    x = np.random.default_rng(3).uniform(lo, hi, size=(500, 3))
    # The paper's water vehicle has no input bound: no saturation.
    want = torch_forward(tensors, features(x))
    got = np.asarray(net(x))
    # f32 layers against float64: a few units of f32 rounding per layer.
    assert np.max(np.abs(got - want)) < 1e-4 * (1.0 + np.max(np.abs(want)))
    assert np.std(want) > 0.01, "a network that does not depend on the state checks nothing"


def test_a_wrong_layout_is_refused_by_tensor_name(tmp_path):
    sc = cbfd.Scenario(WATER)
    tensors = sequential(7, [3, 8, 1])  # 3 inputs; the feature map gives 4
    save_file(tensors, str(tmp_path / "three.safetensors"))
    with pytest.raises(ValueError, match="tensor `0.weight` takes 3 inputs where 4 arrive"):
        cbfd.Network.from_torch(str(tmp_path / "three.safetensors"), sc)
    tensors = sequential(7, [4, 8, 1])
    tensors["2.weight"] = tensors["2.weight"].astype(np.float64)
    save_file(tensors, str(tmp_path / "double.safetensors"))
    with pytest.raises(ValueError, match="tensor `2.weight` is F64"):
        cbfd.Network.from_torch(str(tmp_path / "double.safetensors"), sc)
    tensors = sequential(7, [4, 8, 1])
    tensors["0.bias"][3] = np.nan
    save_file(tensors, str(tmp_path / "nan.safetensors"))
    with pytest.raises(ValueError, match="non-finite parameters"):
        cbfd.Network.from_torch(str(tmp_path / "nan.safetensors"), sc)


def test_imported_it_serves_from_the_controller_and_certifies(state_dict, cbfd_bin, tmp_path):
    tensors, path = state_dict
    weights = tmp_path / "weights.safetensors"
    run = lambda *args: subprocess.run(
        [str(cbfd_bin), *args], cwd=ROOT, check=True, capture_output=True, text=True, timeout=600
    ).stdout
    out = run("import-torch", "--config", WATER, "--state-dict", str(path), "--out", str(weights))
    assert "layers [4, 16, 16, 1], relu" in out, out
    # Given to a command as weights, the state_dict itself is refused with the way out.
    refused = subprocess.run(
        [str(cbfd_bin), "eval", "--config", WATER, "--state", "8.5,8,0.3", "--weights", str(path)],
        cwd=ROOT, capture_output=True, text=True,
    )
    assert refused.returncode != 0 and "cbfd import-torch" in refused.stderr, refused.stderr
    sc = cbfd.Scenario(WATER)
    net = cbfd.Network.load(str(weights), sc)
    same = cbfd.Network.from_torch(str(path), sc)
    lo, hi = sc.x0_bounds
    states = np.random.default_rng(5).uniform(lo, hi, size=(20, 3))
    assert np.array_equal(np.asarray(net(states)), np.asarray(same(states)))

    # Served by a real controller process, in a shared-memory domain of its own.
    prefix = f"cbfdtorch{os.getpid()}x{time.monotonic_ns() % 100000}_"
    proc = subprocess.Popen(
        [str(cbfd_bin), "controller", "--config", WATER, "--instance", "torch",
         "--policy", "nn", "--weights", str(weights)],
        cwd=ROOT, env=dict(os.environ, CBFD_IOX_PREFIX=prefix),
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    ready = threading.Event()
    threading.Thread(
        target=lambda: [ready.set() for line in proc.stdout if "event-driven" in line], daemon=True
    ).start()
    try:
        assert ready.wait(20), "the controller did not come up"
        client = cbfd.Client("torch", prefix=prefix)
        for x in states:
            u, _ = client.control(x, timeout=5.0)
            assert np.array_equal(u, np.asarray(net(x))), x
        del client
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
        proc.wait(10)
        for f in leftovers(prefix):
            os.remove(f)

    # Certified over the layers like a network cbfd trained.
    report = json.loads(run("certify", "--config", WATER, "--weights", str(weights),
                            "--max-boxes", "3000", "--out", str(tmp_path / "cert"), "--json"))
    shares = report["verified"] + report["falsified"] + report["proven_infeasible"] + report["undecided"]
    assert abs(shares - 1.0) < 1e-9, report
    assert report["boxes"] > 1000
    assert (tmp_path / "cert" / "certificate.safetensors").is_file()
