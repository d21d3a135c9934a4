"""A network trained in PyTorch, then certified and served by cbfd.

It fits an nn.Sequential to the water vehicle's robust CBF expert, saves its
state_dict with safetensors, reads it with the scenario's feature map
(``cbfd.Network.from_torch``, or ``cbfd import-torch`` on the command line), checks
that cbfd's f32 kernel computes what PyTorch computes, and certifies it over the
obstacles' layers. Needs torch (the CPU build is enough) and safetensors:

    pip install torch safetensors ./python
    python examples/python/torch_network.py

Then ``cbfd import-torch --config config/water_vehicle.toml --state-dict
runs/torch/net.safetensors --out runs/torch/weights.safetensors`` makes the weights
file that ``cbfd controller --policy nn`` (or ``certified``) serves.
"""

from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

import cbfd

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "runs" / "torch"

sc = cbfd.Scenario(str(ROOT / "config" / "water_vehicle.toml"))
rng = np.random.default_rng(0)
lo, hi = sc.x0_bounds
x = rng.uniform(lo, hi, size=(20_000, 3))
u = np.asarray(sc.expert(x)).reshape(len(x), -1)


def features(x):
    """The scenario's feature map (the paper's): x1, x2, sin and cos of the heading."""
    return np.stack([x[:, 0], x[:, 1], np.sin(x[:, 2]), np.cos(x[:, 2])], axis=1)


torch.manual_seed(0)
net = torch.nn.Sequential(
    torch.nn.Linear(4, 32), torch.nn.ReLU(),
    torch.nn.Linear(32, 32), torch.nn.ReLU(),
    torch.nn.Linear(32, 1),
)
z, target = torch.tensor(features(x), dtype=torch.float32), torch.tensor(u, dtype=torch.float32)
opt = torch.optim.Adam(net.parameters(), lr=3e-3)
for step in range(2_000):
    batch = torch.randint(0, len(z), (256,))
    loss = torch.nn.functional.huber_loss(net(z[batch]), target[batch])
    opt.zero_grad()
    loss.backward()
    opt.step()
print(f"trained: huber loss {loss.item():.4f}")

OUT.mkdir(parents=True, exist_ok=True)
path = OUT / "net.safetensors"
save_file(net.state_dict(), str(path))

imported = cbfd.Network.from_torch(str(path), sc)
with torch.no_grad():
    theirs = net(z[:1000]).numpy()
ours = np.asarray(imported(x[:1000])).reshape(-1, 1)
print(f"cbfd against PyTorch: largest difference {np.max(np.abs(ours - theirs)):.2e}")

report = cbfd.certify(sc, imported, max_boxes=200_000)
print(
    "certified over the layers: "
    + ", ".join(f"{k} {100 * report[k]:.1f}%" for k in
                ["verified", "proven_infeasible", "falsified", "undecided"])
)
