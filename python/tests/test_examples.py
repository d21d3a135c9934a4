"""The two example scripts run as a user runs them."""

import subprocess
import sys

from conftest import ROOT


def run(script):
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "python" / script)],
        cwd=ROOT, check=True, capture_output=True, text=True, timeout=600,
    ).stdout


def test_rows_and_expert():
    out = run("rows_and_expert.py")
    assert "expert" in out and "the filter changed" in out


def test_safe_rl():
    out = run("safe_rl.py")
    assert "with the filter: 0 of 10 episodes" in out, out
