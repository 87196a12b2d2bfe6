import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


def run_job(*args: str, timeout: float = 600):
    """Run a job script as a user would, in its own process (libsumo: one simulation each)."""
    import subprocess

    env = dict(os.environ)
    return subprocess.run([PYTHON, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
