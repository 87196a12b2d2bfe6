"""Policies and CSCs named in an MLflow store, fetched to local files: ``endurl.rl`` and
``endurl.csc`` take paths, and this is where a reference to a store becomes one.

- a policy (:func:`local_policy`): ``models:/NAME@ALIAS`` or ``models:/NAME/VERSION`` (a
  registered version's files, :func:`endurl.experiments.tracking.registry.registered_model_dir`),
  or an MLflow run id (the ``policy`` artifacts of a training run);
- a CSC (:func:`fetch_csc`): ``runs:/<id>/…`` (the run's ``csc/csc_state.pt``), ``models:/…``,
  any other MLflow artifact URI, or a directory holding only an MLflow model of the network.

Anything else (a local path, ``train:<controller>``) is returned as it is.
"""
from __future__ import annotations

import hashlib
import re
from pathlib import Path

from endurl.csc.model import STATE_FILE, CongestionStageClassifier
from endurl.experiments.tracking.registry import _local_dir, registered_model_dir
from endurl.experiments.tracking.store import cached_download

_RUN_ID = re.compile(r"^[0-9a-f]{32}$")


def local_policy(reference, tracking_uri: str | None = None):
    """The local directory of a policy ``reference`` in the store at ``tracking_uri`` (MLflow's
    default when None); other references unchanged."""
    if reference is None:
        return None
    text = str(reference)
    if text.startswith("models:/"):
        return str(registered_model_dir(text, tracking_uri))
    if _RUN_ID.match(text) and not Path(text).exists():
        import mlflow

        return mlflow.artifacts.download_artifacts(run_id=text, artifact_path="policy", tracking_uri=tracking_uri)
    return reference


def _is_uri(text: str) -> bool:
    return "://" in text or ":/" in text


def fetch_csc(reference, tracking_uri: str | None = None) -> Path:
    """A local ``csc_state.pt`` (or a directory holding one) of the CSC ``reference``, which
    :meth:`endurl.csc.model.CongestionStageClassifier.load` reads."""
    text = str(reference)
    if not _is_uri(text):
        return _with_state(Path(text))
    if text.startswith("file:"):
        from urllib.parse import urlparse

        return _with_state(Path(urlparse(text).path))
    from mlflow import MlflowClient

    if text.startswith("runs:/"):
        # the run carries csc_state.pt itself: no model resolution through MLflow's global
        # tracking URI (which would fall back to ./mlflow.db)
        run_id = text[len("runs:/"):].split("/")[0]
        client = MlflowClient(tracking_uri)
        local = _local_dir(client.get_run(run_id).info.artifact_uri)
        if local is not None and (local / "csc" / STATE_FILE).is_file():
            return local / "csc" / STATE_FILE

        def run_state(into: Path) -> Path:
            into.mkdir(parents=True)
            client.download_artifacts(run_id, f"csc/{STATE_FILE}", str(into))
            return into

        return cached_download(f"csc-run-{run_id}", run_state) / "csc" / STATE_FILE
    if text.startswith("models:/"):
        return _with_state(registered_model_dir(text, tracking_uri))

    def artifacts(into: Path) -> str:
        import mlflow.artifacts

        return mlflow.artifacts.download_artifacts(artifact_uri=text, dst_path=str(into), tracking_uri=tracking_uri)

    digest = hashlib.sha1(f"{tracking_uri}|{text}".encode()).hexdigest()[:12]
    return _with_state(cached_download(f"csc-{digest}", artifacts))


def _with_state(path: Path) -> Path:
    """``path``, or for a directory with an MLflow model of the network and no ``csc_state.pt``,
    the state file saved from that model (cached)."""
    if not path.is_dir() or next(path.rglob(STATE_FILE), None) is not None or not (path / "MLmodel").exists():
        return path

    def from_model(into: Path) -> Path:
        import mlflow.pytorch

        from endurl.csc.model import CSCNet

        net = CSCNet()
        net.load_state_dict(mlflow.pytorch.load_model(str(path)).state_dict())
        CongestionStageClassifier(net, {}).save(into / STATE_FILE)
        return into

    stamp = f"{path.resolve()}|{(path / 'MLmodel').stat().st_mtime_ns}"
    return cached_download(f"csc-model-{hashlib.sha1(stamp.encode()).hexdigest()[:12]}", from_model) / STATE_FILE


def load_csc(reference, tracking_uri: str | None = None, num_threads: int | None = 1) -> CongestionStageClassifier:
    """The CSC ``reference`` names (a path or an MLflow URI, :func:`fetch_csc`), loaded."""
    return CongestionStageClassifier.load(fetch_csc(reference, tracking_uri), num_threads=num_threads)


def local_references(options: dict) -> dict:
    """A learned controller's options with its ``policy`` and ``csc`` as local files, fetched
    from the store at ``options["tracking_uri"]`` where they name one."""
    out = dict(options)
    if "policy" in out:
        out["policy"] = local_policy(out["policy"], out.get("tracking_uri"))
    if isinstance(out.get("csc"), (str, Path)):
        out["csc"] = fetch_csc(out["csc"], out.get("tracking_uri"))
    return out
