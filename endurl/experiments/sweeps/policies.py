"""The policy directories a sweep names (``stages.evaluate.policies``, ``stages.stability.policies``;
the shipped set in ``policies/``): found on disk (:func:`local_policy_path`), checked before
anything starts (:func:`check_policy_paths`) and registered in the sweep's store on first use
(:func:`register_named_policies`, docs/sweeps.md "Model registry")."""
from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from endurl.experiments.sweeps.schema import Sweep
from endurl.experiments.tracking.registry import SHIPPED, named_policies


def local_policy_path(ref: str, root: Path) -> Path | None:
    """The directory a policy reference names on disk (a relative one from ``root``, where the
    sweep's results and store live too), or None for ``train:``, ``models:/`` and MLflow run ids."""
    text = str(ref)
    if text.startswith(("train:", "models:")) or re.fullmatch(r"[0-9a-f]{32}", text):
        return None
    path = Path(text)
    return path if path.is_absolute() else Path(root) / path


def local_policy_dirs(sweep, root: Path) -> list[tuple[str, str, Path]]:
    """``(field: reference, controller, directory)`` of every policy directory the sweep's stages name."""
    out = []
    for field, controller, ref in named_policies(sweep):
        path = local_policy_path(ref, root)
        if path is not None:
            out.append((f"{field}: {ref}", controller, path))
    return out


def check_policy_paths(sweep, root: Path) -> None:
    """``ValueError`` "<field>: <what is wrong>" for the first policy directory the sweep names
    that does not exist, or whose files (``policy.json``, ``actor.npz``, its CSC, a follower's
    leader) are missing or corrupt: checked before anything starts."""
    from endurl.rl.policy import read_actor, read_policy_info

    for field_name, controller, path in local_policy_dirs(sweep, root):
        if not path.exists():
            raise ValueError(f"{field_name}: there is no such policy directory (relative paths start at {root})")
        try:
            for pdir in _policy_dirs(controller, path).values():
                info = read_policy_info(pdir)
                if info.actor_file.is_file():
                    read_actor(info.actor_file, int(info.meta["obs_size"]))
                csc = info.meta.get("csc_file")
                if csc and not (info.path / csc).is_file():
                    raise FileNotFoundError(f"policy: {info.path / csc} is missing (the CSC {info.path} observes with)")
        except (ValueError, OSError) as e:
            raise ValueError(f"{field_name}: {e}") from None


def _policy_dirs(controller: str, path: Path) -> dict[str, Path]:
    """``{role: policy directory}`` of a directory a sweep names (a follower's with its leader)."""
    from endurl.drivers.registry import policy_of
    from endurl.rl.controller import resolve_policies

    return resolve_policies(policy_of(controller), "ring", str(path))  # the env matters for train: only


def register_named_policies(sweep: Sweep, root: Path, tracker, echo: Callable[[str], None] = print) -> None:
    """Register the policy directories the sweep names (the shipped set, policies/) in its store
    on first use, alias ``shipped`` (docs/sweeps.md, "Model registry"); a tracking failure is a
    warning, never a stop."""
    from endurl.rl.policy import ACTOR_FILE

    seen: set[Path] = set()
    for _, controller, path in local_policy_dirs(sweep, root):
        for pdir in _policy_dirs(controller, path).values():
            pdir = Path(pdir).resolve()
            if pdir in seen or not (pdir / ACTOR_FILE).is_file():
                continue
            seen.add(pdir)
            try:
                mv, new = tracker.registry.register_shipped(pdir, tracker.experiment_id)
            except Exception as e:  # noqa: BLE001 -- tracking trouble must not stop the sweep; the next run retries
                echo(f"  warning: registering {pdir} failed: {e}")
                continue
            echo(f"[policies] {'registered' if new else 'registered before:'} {mv.name} version {mv.version} "
                 f"(alias {SHIPPED}): {pdir}")
