"""The pinned stack: the Dockerfile installs exactly the lock the Makefile uses."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from importlib import metadata

import pytest
from conftest import ROOT

LOCK = ROOT / "requirements.lock"


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def lock_pins() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.\-\[\]]+)==([^\s;]+)", line)
        assert m, f"requirements.lock: not an exact pin: {line!r}"
        pins[_norm(m.group(1).split("[")[0])] = m.group(2)
    return pins


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def makefile_install_recipe(tmp_path) -> list[str]:
    """The commands ``make`` runs to build the venv on a fresh clone (``make -n``, nothing runs)."""
    for name in ("Makefile", "requirements.lock", "pyproject.toml"):
        shutil.copy(ROOT / name, tmp_path / name)
    target = re.search(r"^(\$\(VENV\)/\.installed):", (ROOT / "Makefile").read_text(), re.M)
    assert target, "Makefile: no $(VENV)/.installed target"
    r = subprocess.run(["make", "-n", "PYTHON=python3", ".venv/.installed"], cwd=tmp_path, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    return [ln.strip() for ln in r.stdout.splitlines() if ln.strip()]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_dockerfile_installs_the_lock_through_the_makefile_target(tmp_path):
    recipe = makefile_install_recipe(tmp_path)
    assert ".venv/bin/python -m pip install -q -r requirements.lock" in recipe
    assert ".venv/bin/python -m pip install -q --no-deps -e ." in recipe
    assert not [c for c in recipe if "pip install" in c and "requirements.lock" not in c and "--no-deps" not in c]

    ins = dockerfile_instructions()
    runs = [arg for op, arg in ins if op == "RUN"]
    make_runs = [i for i, (op, arg) in enumerate(ins) if op == "RUN" and arg.startswith("make .venv/.installed")]
    assert len(make_runs) == 1, "the Dockerfile must build its venv with the Makefile's install target"
    # nothing else is pip-installed in the image
    assert not [r for r in runs if "pip" in r and "install" in r]
    # the lock (and what the target depends on) is in the image before that step
    copied = " ".join(arg for op, arg in ins[:make_runs[0]] if op == "COPY")
    for name in ("Makefile", "requirements.lock", "pyproject.toml"):
        assert name in copied.split()
    assert ("ENTRYPOINT", '["python", "jobs/launch.py"]') in ins
    volumes = " ".join(arg for op, arg in ins if op == "VOLUME")
    assert "/app/mlruns" in volumes and "/app/results" in volumes
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignored and "results" in ignored  # the host venv never overwrites the image's


def test_lock_pins_everything_exactly_and_agrees_with_pyproject():
    import tomllib

    pins = lock_pins()
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in deps:
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)(\[[^\]]*\])?\s*(?:==\s*([^\s;]+))?.*", dep)
        name = _norm(m.group(1))
        assert name in pins, f"pyproject dependency {dep!r} is not in requirements.lock"
        if m.group(3):
            assert pins[name] == m.group(3), f"{dep!r} but the lock pins {pins[name]}"


def test_this_environment_is_exactly_the_lock():
    """What the Makefile installed here is the lock, no more, no less (the editable project aside)."""
    pins = lock_pins()
    installed = {}
    # only site-packages: once Ray is imported (by another test) its vendored
    # ray/thirdparty_files (psutil, colorama) are on sys.path too, and they are not installs
    site = [p for p in sys.path if p.endswith("site-packages")]
    for dist in metadata.distributions(path=site):
        name = _norm(dist.metadata["Name"])
        if name in ("endurl", "pip", "setuptools", "wheel"):
            continue
        installed[name] = dist.version.split("+")[0]  # torch 2.13.0+cpu is pinned as 2.13.0
    pins = {k: v for k, v in pins.items() if k not in ("pip", "setuptools", "wheel")}
    assert {k: v for k, v in installed.items() if pins.get(k) != v} == {}, "installed but not as locked"
    assert sorted(set(pins) - set(installed)) == [], "locked but not installed"
