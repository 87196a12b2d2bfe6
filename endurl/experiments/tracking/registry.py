"""The store's model registry (docs/sweeps.md, "Model registry"): the CSCs and policies the
sweeps train as registered model versions with aliases (:class:`Registry`), the
``models:/NAME@ALIAS`` / ``models:/NAME/VERSION`` references that name them
(:func:`registered_version`, :func:`registered_model_dir`), and a sweep's references checked
before it starts (:func:`resolve_references`)."""
from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path

from endurl.experiments.tracking.store import cached_download, tracking_uri

CHAMPION = "champion"
SHIPPED = "shipped"  # alias of a policy directory a sweep named, registered on first use
MODEL_REFERENCE = re.compile(r"^models:/(?P<name>[A-Za-z0-9][\w.\-]*)(?:@(?P<alias>[\w\-]+)|/(?P<version>[0-9]+))$")

_POLICY_SHORT = {"endurl_safety": "safety", "endurl_efficiency": "efficiency"}


def csc_model_name(env: str) -> str:
    """``csc-ring``, ``csc-bottleneck``."""
    return f"csc-{env}"


def policy_model_name(env: str, controller: str, role: str) -> str:
    """``endurl-<env>-<controller>[-<role>]``: e.g. ``endurl-ring-safety-leader``,
    ``endurl-ring-safety-follower``, ``endurl-bottleneck-efficiency``, ``endurl-ring-rl-local``
    (the ring's EnduRL policies come as a 5 % leader and a platoon follower)."""
    base = f"endurl-{env}-{_POLICY_SHORT.get(controller, controller.replace('_', '-'))}"
    return f"{base}-{role}" if role in ("leader", "follower") else base


def sweep_alias(sweep_name: str) -> str:
    """The alias naming a sweep's own version of a model (MLflow aliases: letters, digits, ``_ -``)."""
    alias = re.sub(r"[^\w\-]", "_", sweep_name)
    reserved = alias.lower() in ("latest", CHAMPION) or re.fullmatch(r"[vV]\d+", alias)
    return f"sweep-{alias}" if reserved else alias


def _tag_text(value) -> str:
    """A tag value as text: whole numbers without ``.0``, other floats to 6 significant digits."""
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else f"{value:.6g}"
    return str(value)


def _lineage_of(run) -> dict[str, str]:
    return {k: v for k, v in run.data.tags.items() if k.startswith("lineage.") or k == "mlflow.source.git.commit"}


def _local_dir(uri: str) -> Path | None:
    from urllib.parse import unquote, urlparse

    parsed = urlparse(uri)
    path = Path(unquote(parsed.path))
    return path if parsed.scheme in ("", "file") and path.is_dir() else None


class Registry:
    """The store's model registry (docs/sweeps.md, "Model registry"): a registered model per kind
    of CSC and policy, one version per distinct trained model (a reused one is never registered
    twice), tagged with its configuration key, budget and lineage; the sweep points the aliases
    ``champion`` and its own name at the version it trained or reused."""

    def __init__(self, client, sweep_name: str) -> None:
        self.client = client
        self.sweep_name = sweep_name
        self.alias = sweep_alias(sweep_name)

    # -- lookup ----------------------------------------------------------------------------------
    def _run(self, run_id: str | None):
        from mlflow.exceptions import MlflowException

        if not run_id:
            return None
        try:
            run = self.client.get_run(run_id)
        except MlflowException:  # a run purged by `mlflow gc`
            return None
        return run if run.info.lifecycle_stage == "active" else None

    def _versions(self, filter_string: str) -> list:
        """Versions matching the filter whose run is still active, newest first."""
        found = self.client.search_model_versions(filter_string)
        return sorted((v for v in found if self._run(v.run_id) is not None), key=lambda v: -int(v.version))

    def find(self, name: str, key_tag: str, key: str, run_id: str, reused: bool):
        """The version already holding this model: same configuration key, and the same run (any
        run when the trial reused a model trained before), or None."""
        for v in self._versions(f"name = '{name}' AND tags.{key_tag} = '{key}'"):
            if reused or v.run_id == run_id:
                return v
        return None

    def describe_csc(self, ref: str | None) -> str:
        """``csc-ring/3`` for the CSC reference a policy was trained with (``runs:/…``, ``models:/…``)."""
        if not ref:
            return "none (ground-truth labels)"
        ref = str(ref)
        if ref.startswith("models:/"):
            try:
                mv = registered_version(ref, self.client.tracking_uri)
                return f"{mv.name}/{mv.version}"
            except ValueError:
                return f"unregistered ({ref})"
        if ref.startswith("runs:/"):
            found = [v for v in self._versions(f"run_id = '{ref.split('/')[1]}'") if v.tags.get("kind") == "csc"]
            if found:
                return f"{found[0].name}/{found[0].version}"
        return f"unregistered ({ref})"

    def describe_policy(self, key: str, pinned: str | None = None) -> str:
        """``endurl-ring-safety-leader/2`` for the policy of configuration ``key`` (``pinned``: the
        ``NAME/VERSION`` the sweep named, when it holds that key)."""
        if pinned:
            name, version = pinned.split("/")
            if self.client.get_model_version(name, version).tags.get("policy_key") in (None, key):
                return pinned
        found = self._versions(f"tags.policy_key = '{key}'")
        return f"{found[0].name}/{found[0].version}" if found else f"unregistered (policy key {key})"

    def describe_used(self, used: dict) -> dict[str, str]:
        """Run tags (without the ``model.`` prefix) naming the registered versions an evaluation
        loaded: ``policy.<role>`` per policy, ``csc`` (``csc.<role>`` when the policies differ)."""
        out: dict[str, str] = {}
        cscs: dict[str, str] = {}
        for role, info in sorted((used.get("policies") or {}).items()):
            out[f"policy.{role}"] = self.describe_policy(info["key"], used.get("pinned"))
            if role not in ("local", "global"):  # RL+L and RL+G observe no congestion stage
                cscs[role] = self.describe_csc(info.get("csc"))
        if len(set(cscs.values())) == 1:
            out["csc"] = next(iter(cscs.values()))
        else:
            out.update({f"csc.{role}": v for role, v in cscs.items()})
        return out

    # -- writing ----------------------------------------------------------------------------------
    def _ensure_model(self, name: str, description: str, tags: dict[str, str]) -> None:
        from mlflow.exceptions import MlflowException

        try:
            self.client.get_registered_model(name)
        except MlflowException:
            self.client.create_registered_model(name, tags=tags, description=description)

    def register(self, name: str, *, key_tag: str, run_id: str, source: str, tags: dict, description: str,
                 model_description: str, model_tags: dict[str, str], reused: bool = False,
                 model_id: str | None = None, champion: bool = True) -> tuple[object, bool]:
        """The version of this model (found, or created from ``source``), with the aliases
        ``champion`` and the sweep's when ``champion``; returns it and whether it is new."""
        tags = {k: _tag_text(v) for k, v in tags.items() if v is not None}
        mv = self.find(name, key_tag, tags[key_tag], run_id, reused)
        new = mv is None
        if new:
            self._ensure_model(name, model_description, model_tags)
            mv = self.client.create_model_version(name, source, run_id=run_id, tags=tags, description=description,
                                                  model_id=model_id)
        if champion:
            for alias in (CHAMPION, self.alias):
                self.client.set_registered_model_alias(name, alias, mv.version)
        return mv, new

    def register_csc(self, record: dict, champion: bool = True) -> tuple[object, bool]:
        """The CSC of a finished ``csc`` train trial (trained or reused) as a version of
        ``csc-<env>``: source its logged MLflow model (carrying ``csc_state.pt``)."""
        params = record["params"]
        env, conf = params["env"], params["config"]
        run_id = str(record["model_uri"]).split("/")[1]
        run = self.client.get_run(run_id)
        source, model_id = f"{run.info.artifact_uri.rstrip('/')}/csc", None
        for out in (run.outputs.model_outputs if run.outputs else []):
            logged = self.client.get_logged_model(out.model_id)
            if logged.name == "model":
                source, model_id = logged.artifact_location, logged.model_id
        m = run.data.metrics
        tags = {"kind": "csc", "env": env, "config_key": record["tags"]["csc_config_key"],
                "budget.epochs": conf.get("epochs"), "budget.collection_runs": len(params.get("collection_trials", [])),
                "budget.steps_per_run": conf.get("steps"), "test_accuracy": m.get("test_accuracy"),
                "train_samples": m.get("train_samples"), "dataset_digest": run.data.tags.get("csc.dataset_digest"),
                "sweep": self.sweep_name, "trial_key": record["key"], **_lineage_of(run)}
        return self.register(
            csc_model_name(env), key_tag="config_key", run_id=run_id, source=source, tags=tags, model_id=model_id,
            description=f"CSC of the {env}, configuration {tags['config_key']}, trained by run {run_id}",
            model_description=f"Congestion Stage Classifier of the {env} (docs/method.md §4, docs/csc.md)",
            model_tags={"kind": "csc", "env": env}, champion=champion)

    def register_policy(self, record: dict, champion: bool = True) -> tuple[object, bool]:
        """The policy of a finished ``train`` trial as a version of its model (see
        :func:`policy_model_name`): source the ``policy`` directory its training run logged."""
        params, m = record["params"], record["metrics"]
        run_id = record["run_id"]
        run = self.client.get_run(run_id)
        source = f"{run.info.artifact_uri.rstrip('/')}/policy"
        local = _local_dir(source)
        meta = json.loads((local / "policy.json").read_text()) if local and (local / "policy.json").is_file() else {}
        spec = meta.get("spec") or {}
        controller, env, role = params["policy"], params["env"], m["role"]
        tags = {"kind": "policy", "controller": controller, "env": env, "role": role,
                "penetration": f"{float(m['trained_penetration']):g}", "policy_key": m["policy_key"],
                "budget.iterations": spec.get("iterations", params.get("iterations")),
                "budget.train_batch_size": spec.get("train_batch_size", params.get("train_batch_size")),
"iterations_done": m.get("iterations_done"),
                "env_steps": m.get("env_steps"), "train_time_s": m.get("train_time_s"),
                "selection": (f"validation seeds {params['select_seeds']}, kept iteration {m.get('selected_iteration')}"
                              if params.get("select_seeds") and role == "leader" else "last checkpoint"),
                "csc": self.describe_csc(meta.get("csc")) if meta.get("csc") else "none (ground-truth labels)",
                "sweep": self.sweep_name, "trial_key": record["key"], **_lineage_of(run)}
        if role in ("local", "global"):
            tags.pop("csc")  # RL+L and RL+G observe no congestion stage
        name = policy_model_name(env, controller, role)
        return self.register(
            name, key_tag="policy_key", run_id=run_id, source=source, tags=tags, reused=bool(m.get("reused")),
            description=f"{controller} {role} policy of the {env} at {tags['penetration']}, "
                        f"{tags['budget.iterations']} PPO iterations, trained by run {run_id}",
            model_description=f"PPO policy of {controller} ({role}) in the {env} (docs/method.md §5, docs/rl.md)",
            model_tags={"kind": "policy", "controller": controller, "env": env, "role": role}, champion=champion)

    def register_shipped(self, policy_dir: Path, experiment_id: str) -> tuple[object, bool]:
        """A policy directory a sweep names (e.g. one of the shipped set, policies/) as a version
        of its model with the alias ``shipped``, on first use: its files are logged to a run of
        their own (a follower with its leader inside, as ``leader/``), so that
        ``models:/NAME@shipped`` resolves in this store. The same files (by the sha256 of their
        ``actor.npz``) are registered once."""
        import hashlib

        from endurl.rl.policy import ACTOR_FILE, read_policy_info

        info = read_policy_info(policy_dir)
        meta = info.meta
        digest = hashlib.sha256(info.actor_file.read_bytes()).hexdigest()
        name = policy_model_name(meta["env"], meta["controller"], meta["role"])
        found = self._versions(f"name = '{name}' AND tags.actor_sha256 = '{digest}'")
        if found:
            mv, new = found[0], False
        else:
            with tempfile.TemporaryDirectory() as tmp:
                files = Path(tmp) / "policy"
                shutil.copytree(info.path, files, ignore=shutil.ignore_patterns("checkpoint", "selected_checkpoint"))
                if meta.get("leader"):  # inside, so that the registered files stand alone
                    leader = (info.path / meta["leader"]).resolve()
                    shutil.rmtree(files / "leader", ignore_errors=True)
                    shutil.copytree(leader, files / "leader",
                                    ignore=shutil.ignore_patterns("checkpoint", "selected_checkpoint"))
                    (files / "policy.json").write_text(json.dumps({**meta, "leader": "leader"}, indent=1) + "\n")
                trained = meta.get("trained_at") or {}
                run = self.client.create_run(experiment_id, run_name=f"shipped {name}", tags={
                    "kind": "shipped_policy", "policy_dir": str(info.path), "policy_key": meta["key"],
                    **({"mlflow.source.git.commit": trained["git_commit"]} if trained.get("git_commit") else {})})
                self.client.log_artifacts(run.info.run_id, str(files), artifact_path="policy")
                self.client.set_terminated(run.info.run_id)
            self._ensure_model(name, f"PPO policy of {meta['controller']} ({meta['role']}) in the {meta['env']} "
                                     "(docs/method.md §5, docs/rl.md)",
                               {"kind": "policy", "controller": meta["controller"], "env": meta["env"],
                                "role": meta["role"]})
            tags = {"kind": "policy", "controller": meta["controller"], "env": meta["env"], "role": meta["role"],
                    "penetration": f"{float(meta['penetration']):g}", "policy_key": meta["key"],
                    "actor_sha256": digest, "shipped": str(info.path), "source_trial": meta.get("source"),
                    "trained_at_commit": trained.get("git_commit")}
            mv = self.client.create_model_version(
                name, f"{run.info.artifact_uri.rstrip('/')}/policy", run_id=run.info.run_id,
                tags={k: _tag_text(v) for k, v in tags.items() if v is not None},
                description=f"{info.path.name}: {ACTOR_FILE} and policy.json from {info.path}")
            new = True
        self.client.set_registered_model_alias(name, SHIPPED, mv.version)
        return mv, new


def named_policies(sweep) -> list[tuple[str, str, str]]:
    """``(field, controller, reference)`` for every policy the enabled stages of ``sweep`` name
    (``stages.evaluate.policies``, ``stages.stability.policies``)."""
    out = []
    for stage_name in ("evaluate", "stability"):
        stage = getattr(sweep.stages, stage_name)
        if stage is None or not stage.enabled:
            continue
        for controller, ref in stage.policies.items():
            per_env = ref if isinstance(ref, dict) else {None: ref}
            out += [(f"stages.{stage_name}.policies.{controller}" + (f".{env}" if env else ""), controller, r)
                    for env, r in per_env.items()]
    return out


def model_references(sweep) -> list[tuple[str, str, str]]:
    """``(field, controller, reference)`` for every ``models:/`` policy the sweep names."""
    return [(field, controller, str(ref)) for field, controller, ref in named_policies(sweep)
            if str(ref).startswith("models:")]


def resolve_references(sweep, store_dir: Path) -> dict[str, str]:
    """``reference → NAME/VERSION`` for every ``models:/`` policy of ``sweep`` in the store at
    ``store_dir``; ``ValueError`` "<field>: <what is wrong>" for the first one that does not resolve
    to a policy of its controller (checked before anything starts)."""
    refs = model_references(sweep)
    if not refs:
        return {}
    from endurl.drivers.registry import policy_of

    db = Path(store_dir) / "mlflow.db"
    out: dict[str, str] = {}
    for field_name, controller, ref in refs:
        if not db.is_file():
            raise ValueError(f"{field_name}: {ref}: there is no MLflow store at {db} (tracking.store)")
        try:
            mv = registered_version(ref, tracking_uri(store_dir))
        except ValueError as e:
            raise ValueError(f"{field_name}: {e}") from None
        want = policy_of(controller)
        kind, trained_for = mv.tags.get("kind", "policy"), mv.tags.get("controller", want)
        if kind != "policy" or trained_for != want:
            raise ValueError(f"{field_name}: {ref} is version {mv.version} of {mv.name}, "
                             f"{'a CSC' if kind == 'csc' else f'a {trained_for} policy'}, not a {want} policy")
        out[ref] = f"{mv.name}/{mv.version}"
    return out


def registered_version(reference: str, tracking_uri: str | None = None):
    """The :class:`mlflow.entities.model_registry.ModelVersion` that ``models:/NAME@ALIAS`` or
    ``models:/NAME/VERSION`` names; ``ValueError`` with one line naming what does not exist."""
    m = MODEL_REFERENCE.match(str(reference))
    if m is None:
        raise ValueError(f"{reference}: not a registered-model reference (models:/NAME@ALIAS or models:/NAME/VERSION)")
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri)
    name, alias, version = m["name"], m["alias"], m["version"]
    try:
        model = client.get_registered_model(name)
    except MlflowException:
        raise ValueError(f"{reference}: no registered model {name!r} in {client.tracking_uri}") from None
    if alias is not None:
        if alias not in model.aliases:
            known = ", ".join(sorted(model.aliases)) or "none"
            raise ValueError(f"{reference}: registered model {name!r} has no alias {alias!r} (its aliases: {known})")
        version = str(model.aliases[alias])
    try:
        return client.get_model_version(name, version)
    except MlflowException:
        raise ValueError(f"{reference}: registered model {name!r} has no version {version}") from None


def registered_model_dir(reference: str, tracking_uri: str | None = None) -> Path:
    """A local directory with the files of the version ``reference`` names: its artifact directory
    when the store is local, else a download cached under ``$ENDURL_CACHE/models`` (a version's
    files never change)."""
    import hashlib

    from mlflow import MlflowClient

    mv = registered_version(reference, tracking_uri)
    location = MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri).get_model_version_download_uri(
        mv.name, mv.version)
    local = _local_dir(location)
    if local is not None:
        return local

    def download(into: Path) -> str:
        import mlflow.artifacts

        return mlflow.artifacts.download_artifacts(artifact_uri=location, dst_path=str(into), tracking_uri=tracking_uri)

    return cached_download(f"{mv.name}-v{mv.version}-{hashlib.sha1(location.encode()).hexdigest()[:10]}", download)
