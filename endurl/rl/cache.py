"""The policy cache (docs/rl.md, "Reproducing a policy"): a policy trained earlier with the same
configuration (:meth:`endurl.rl.config.TrainSpec.key`) is copied instead of trained again.

The cache is ``<results>/.policies/`` for a sweep trial (``<results>/<sweep>/trials/<key>``),
else ``$ENDURL_POLICY_CACHE`` or ``~/.cache/endurl/policies``. A file lock per key makes a
second trial that needs the same policy (a follower trial needs the 5 % leader) wait for the
first instead of training it twice.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from pathlib import Path

from endurl.rl.config import TrainSpec
from endurl.rl.loop import Training
from endurl.rl.meta import write_meta
from endurl.rl.policy import CHECKPOINT_DIR, POLICY_FILE


def default_cache_dir(out_dir: Path | None) -> Path:
    if out_dir is not None and out_dir.parent.name == "trials" and len(out_dir.parents) >= 3:
        return out_dir.parents[2] / ".policies"
    if os.environ.get("ENDURL_POLICY_CACHE"):
        return Path(os.environ["ENDURL_POLICY_CACHE"])
    return Path(os.environ.get("ENDURL_CACHE", Path.home() / ".cache" / "endurl")) / "policies"


@contextlib.contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _copy_dir(src: Path, dst: Path) -> None:
    """Replace ``dst`` by a copy of ``src`` (via a temporary sibling, then rename)."""
    tmp = dst.parent / f".{dst.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    if dst.exists():
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def _is_policy(path: Path) -> bool:
    return (path / POLICY_FILE).is_file() and (path / CHECKPOINT_DIR).is_dir()


def ensure_policy(spec: TrainSpec, cache_dir: Path, target: Path, reuse: bool = True,
                  echo=print, csc_file=None, validator=None, on_iteration=None) -> tuple[dict, bool]:
    """``target`` holds the policy of ``spec`` afterwards: copied from the cache (reused) or
    trained (:class:`endurl.rl.loop.Training`; an interrupted run in ``target`` starts again) and
    published to the cache. Returns the policy's metadata and whether it was reused."""
    key = spec.key()
    cached = cache_dir / key
    with _locked(cache_dir / f"{key}.lock"):
        if reuse and _is_policy(cached):
            if target.resolve() != cached.resolve():
                _copy_dir(cached, target)
            echo(f"reusing policy {key} from {cached}")
            return json.loads((target / POLICY_FILE).read_text()), True
        leader_dir = None
        if spec.role == "follower":
            ensure_policy(spec.leader_spec(), cache_dir, cache_dir / spec.leader_spec().key(),
                          reuse=True, echo=echo, csc_file=csc_file, validator=validator,
                          on_iteration=on_iteration)
            leader_dir = target / "leader"
            target.mkdir(parents=True, exist_ok=True)
            _copy_dir(cache_dir / spec.leader_spec().key(), leader_dir)
        summary = Training(spec, target, leader_dir, echo, csc_file, validator, on_iteration).run()
        meta = write_meta(spec, target, summary, leader_dir)
        if target.resolve() != cached.resolve():
            _copy_dir(target, cached)
        return meta, False
