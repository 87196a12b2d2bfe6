"""What made a run (docs/sweeps.md, "Lineage"): the checkout's git commit, the lock's digest and
the versions of the stack, as the tags every MLflow run carries (:func:`lineage_tags`)."""
from __future__ import annotations

import functools
import json
import re
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[3]

BUILD_LINEAGE = ".lineage.json"  # the commit and dirty flag of a tree without .git (the image, Dockerfile)
_COMMIT = re.compile(r"[0-9a-f]{40}([0-9a-f]{24})?")  # a SHA-1 or SHA-256 object name


def _build_lineage(root: Path) -> dict[str, str]:
    """The git tags recorded in ``root/.lineage.json`` when the tree was built without its .git
    (the Dockerfile writes it from the build context's .git or its GIT_COMMIT / GIT_DIRTY build
    arguments); only a well-formed commit, and a dirty flag ``true`` / ``false`` beside it."""
    try:
        data = json.loads((root / BUILD_LINEAGE).read_text())
    except (OSError, ValueError):
        return {}
    commit = data.get("mlflow.source.git.commit") if isinstance(data, dict) else None
    if not isinstance(commit, str) or not _COMMIT.fullmatch(commit):
        return {}
    dirty = data.get("lineage.git_dirty")
    return {"mlflow.source.git.commit": commit, **({"lineage.git_dirty": dirty} if dirty in ("true", "false") else {})}


@functools.cache
def _lineage(root: Path) -> tuple[tuple[str, str], ...]:
    import hashlib
    import importlib.metadata
    import platform
    import subprocess

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                                 check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    tags: dict[str, str] = {}
    commit = git("rev-parse", "HEAD")
    if commit:
        tags["mlflow.source.git.commit"] = commit
        changes = git("status", "--porcelain", "--untracked-files=no")
        if changes is not None:
            tags["lineage.git_dirty"] = "true" if changes else "false"
    else:
        tags.update(_build_lineage(root))
    lock = root / "requirements.lock"
    if lock.is_file():
        tags["lineage.lock_sha256"] = hashlib.sha256(lock.read_bytes()).hexdigest()
    for tag, dists in (("sumo", ("libsumo", "eclipse-sumo")), ("ray", ("ray",)), ("torch", ("torch",)),
                       ("mlflow", ("mlflow",))):
        for dist in dists:
            try:
                tags[f"lineage.{tag}"] = importlib.metadata.version(dist)
                break
            except importlib.metadata.PackageNotFoundError:
                continue
    tags["lineage.python"] = platform.python_version()
    return tuple(tags.items())


def lineage_tags(root: Path = REPO_ROOT) -> dict[str, str]:
    """What made a run (docs/sweeps.md, "Lineage"): the checkout's git commit
    (``mlflow.source.git.commit``; ``lineage.git_dirty`` when tracked files had changes), read
    from ``.lineage.json`` where there is no git checkout (the Docker image), the sha256 of
    ``requirements.lock`` and the SUMO (libsumo), Ray, torch, MLflow and Python versions."""
    return dict(_lineage(Path(root).resolve()))
