"""Shared fixtures: the repository, the `cbfd` binary the tests compare against, and
the shipped scenarios."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "config").glob("*.toml"))


def cbfd_binary() -> Path:
    """`CBFD_BIN`, else the release build `cargo test --release` leaves."""
    path = Path(os.environ.get("CBFD_BIN", ROOT / "target" / "release" / "cbfd"))
    if not path.is_file():
        subprocess.run(["cargo", "build", "--release", "--bin", "cbfd"], cwd=ROOT, check=True)
    return path


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def cbfd_bin() -> Path:
    return cbfd_binary()


@pytest.fixture(scope="session")
def trained_weights(cbfd_bin, tmp_path_factory) -> Path:
    """A water-vehicle network of one DAgger iteration (about 10 s)."""
    out = tmp_path_factory.mktemp("dagger")
    subprocess.run(
        [str(cbfd_bin), "dagger", "--config", str(ROOT / "config" / "water_vehicle.toml"),
         "--inproc", "--iterations", "1", "--out", str(out)],
        cwd=ROOT, check=True, capture_output=True,
    )
    return out / "best.safetensors"
