"""The CSC network (docs/method.md §4: MLP 20 → 32 → 16 → 16 → 6, ReLU) and its run-time wrapper.

:class:`CSCNet` is the one definition, trained by :mod:`endurl.csc.train` and evaluated by
:class:`CongestionStageClassifier` at run time for every RV every step (vectorised over RVs,
a numpy forward pass over its weights). Output unit ``k`` is ``CongestionStage(k)``.

A trained CSC is stored as ``csc_state.pt``: ``{"state_dict", "meta"}`` loaded with
``torch.load(weights_only=True)`` (no pickled code). ``load`` reads a local file or a directory
holding one; MLflow runs carry it next to the logged ``mlflow.pytorch`` model, and
:func:`endurl.experiments.tracking.fetch.load_csc` fetches it from an MLflow URI
(``runs:/<run_id>/model``, ``models:/…``) first.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import torch
from torch import nn

from endurl.csc.labels import N_STAGES, CongestionStage
from endurl.csc.observation import OBS_SIZE, check_observations, zone_observations
from endurl.sim.session import VehicleState

LAYER_SIZES = (OBS_SIZE, 32, 16, 16, N_STAGES)
STATE_FILE = "csc_state.pt"


class CSCNet(nn.Module):
    """MLP 20 → 32 → 16 → 16 → 6 with ReLU; returns logits over :class:`CongestionStage`."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(LAYER_SIZES)):
            layers.append(nn.Linear(a, b))
            if i < len(LAYER_SIZES) - 2:
                layers.append(nn.ReLU())
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class CongestionStageClassifier:
    """Raw zone observations (n, 20) → stages (n,), for every RV every step.

    ``num_threads`` sets torch's intra-op threads for this process (1: the per-step calls are
    tiny and extra threads only add overhead and contend with the simulation).
    """

    def __init__(self, net: CSCNet, meta: dict | None = None, num_threads: int | None = 1) -> None:
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.net = net.eval()
        self.meta = dict(meta or {})
        self._layers: list[tuple[np.ndarray, np.ndarray]] | None = None

    # -- inference ---------------------------------------------------------------------------
    def logits(self, obs) -> np.ndarray:
        x = check_observations(obs)
        if len(x) == 0:
            return np.zeros((0, N_STAGES), dtype=np.float32)
        with torch.inference_mode():
            return self.net(torch.from_numpy(np.ascontiguousarray(x))).numpy()

    def predict(self, obs) -> np.ndarray:
        """Stage value (int64) of each observation: the stage expected 10 steps ahead.

        A numpy forward pass over the network's weights (copied at the first call: the wrapper
        holds a trained network): 4× faster than a torch call for the one to few RVs of a
        step, which is how every env and controller runs it; tests check it equals
        ``logits(obs).argmax(1)``.
        """
        x = check_observations(obs)
        if len(x) == 0:
            return np.zeros(0, dtype=np.int64)
        if self._layers is None:
            linear = [m for m in self.net.layers if isinstance(m, nn.Linear)]
            self._layers = [(m.weight.detach().cpu().numpy().T.astype(np.float32).copy(),
                             m.bias.detach().cpu().numpy().astype(np.float32).copy()) for m in linear]
        last = len(self._layers) - 1
        for i, (w, b) in enumerate(self._layers):
            x = x @ w
            x += b
            if i < last:
                np.maximum(x, 0.0, out=x)
        return x.argmax(axis=1)

    def one_hot(self, obs) -> np.ndarray:
        """(n, 6) float32 one-hot of :meth:`predict`, the vector RL observations carry (docs/method.md §5)."""
        stage = self.predict(obs)
        out = np.zeros((len(stage), N_STAGES), dtype=np.float32)
        out[np.arange(len(stage)), stage] = 1.0
        return out

    def predict_state(self, state: VehicleState, rv_indices, ring_length_m: float | None) -> np.ndarray:
        """Zone observations of ``rv_indices`` in ``state``, classified."""
        return self.predict(zone_observations(state, rv_indices, ring_length_m))

    @staticmethod
    def stage_names(stages) -> list[str]:
        return [CongestionStage(int(s)).name for s in np.asarray(stages).ravel()]

    # -- storage -----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": self.net.state_dict(), "meta": self.meta}, path)
        return path

    @classmethod
    def from_state(cls, blob: dict, num_threads: int | None = 1) -> CongestionStageClassifier:
        net = CSCNet()
        net.load_state_dict(blob["state_dict"])
        return cls(net, blob.get("meta") or {}, num_threads=num_threads)

    @classmethod
    def load(cls, path: str | Path, num_threads: int | None = 1) -> CongestionStageClassifier:
        """From a ``csc_state.pt`` file or a directory holding one. A CSC in an MLflow store
        (``runs:/…``, ``models:/…``) is fetched to such a file first:
        :func:`endurl.experiments.tracking.fetch.load_csc`."""
        text = str(path)
        if "://" in text or ":/" in text:
            raise ValueError(f"path: {text} is in an MLflow store; endurl.experiments.tracking.fetch.load_csc "
                             f"fetches and loads it")
        local = Path(text)
        if not local.exists():
            raise FileNotFoundError(f"path_or_uri: no CSC at {text}")
        if local.is_dir():
            found = sorted(local.rglob(STATE_FILE))
            if not found:
                raise FileNotFoundError(f"path_or_uri: {local} holds no {STATE_FILE} (an MLflow model of the "
                                        f"network: endurl.experiments.tracking.fetch.load_csc)")
            local = found[0]
        return cls._load_state(local, num_threads)

    @classmethod
    def _load_state(cls, path: Path, num_threads: int | None) -> CongestionStageClassifier:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(blob, dict) or "state_dict" not in blob:
            raise ValueError(f"path_or_uri: {path} is not a CSC state file")
        return cls.from_state(blob, num_threads=num_threads)
