"""Acceleration histograms, real against simulated (docs/method.md §2.2–2.3; the paper's Fig. of 68 % vs 92 %).

:class:`AccelHistogram` accumulates counts in fixed bins as samples stream by (a data set of
many GB never has to sit in memory) and counts the share inside ``±band`` exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BIN_WIDTH_MPS2 = 0.1
RANGE_MPS2 = 8.0  # bins cover ±8 m/s²; values beyond land in the outermost bins
SMOOTH_BAND_MPS2 = 0.5


def share_within(accel: np.ndarray, band_mps2: float = SMOOTH_BAND_MPS2) -> float:
    """Share of accelerations with ``|a| ≤ band`` (nan for no samples)."""
    a = np.asarray(accel, dtype=float)
    return float(np.mean(np.abs(a) <= band_mps2)) if a.size else float("nan")


@dataclass
class AccelHistogram:
    """Streaming histogram of accelerations with exact ``|a| ≤ band`` and ``|a| > 2`` counts."""

    band_mps2: float = SMOOTH_BAND_MPS2
    edges: np.ndarray = field(default_factory=lambda: np.linspace(
        -RANGE_MPS2, RANGE_MPS2, int(round(2 * RANGE_MPS2 / BIN_WIDTH_MPS2)) + 1))
    counts: np.ndarray | None = None
    n: int = 0
    n_within: int = 0
    n_beyond_2: int = 0
    lo: float = float("inf")
    hi: float = float("-inf")

    @classmethod
    def of(cls, accel: np.ndarray, band_mps2: float = SMOOTH_BAND_MPS2) -> AccelHistogram:
        h = cls(band_mps2=band_mps2)
        h.add(accel)
        return h

    def add(self, accel: np.ndarray) -> None:
        a = np.asarray(accel, dtype=float)
        a = a[np.isfinite(a)]
        if self.counts is None:
            self.counts = np.zeros(len(self.edges) - 1, dtype=np.int64)
        if not a.size:
            return
        self.counts += np.histogram(np.clip(a, self.edges[0], self.edges[-1]), self.edges)[0]
        self.n += a.size
        self.n_within += int(np.count_nonzero(np.abs(a) <= self.band_mps2))
        self.n_beyond_2 += int(np.count_nonzero(np.abs(a) > 2.0))
        self.lo, self.hi = min(self.lo, float(a.min())), max(self.hi, float(a.max()))

    @property
    def share_within(self) -> float:
        return self.n_within / self.n if self.n else float("nan")

    @property
    def share_beyond_2(self) -> float:
        return self.n_beyond_2 / self.n if self.n else float("nan")

    def density(self) -> np.ndarray:
        widths = np.diff(self.edges)
        return self.counts / (self.counts.sum() * widths) if self.n else np.zeros_like(widths)


def acceleration_histogram_figure(histograms: dict[str, AccelHistogram], path: str | Path, title: str,
                                  log_scale: bool = True) -> Path:
    """Overlaid densities, one step line per histogram; the legend gives n and the share inside ±band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.2), dpi=110)
    band = None
    for label, h in histograms.items():
        band = h.band_mps2
        ax.stairs(h.density(), h.edges, fill=False, linewidth=1.6,
                  label=f"{label}: {h.share_within:.1%} inside ±{h.band_mps2:g} m/s² "
                        f"(n = {h.n:,}; range {h.lo:.2f}…{h.hi:.2f})")
    if band is not None:
        for x in (-band, band):
            ax.axvline(x, color="grey", linestyle=":", linewidth=1)
    if log_scale:
        ax.set_yscale("log")
    lo = min([h.lo for h in histograms.values() if h.n] or [-4.0])
    hi = max([h.hi for h in histograms.values() if h.n] or [4.0])
    ax.set_xlim(max(-RANGE_MPS2, min(lo, -4.0)) - 0.5, min(RANGE_MPS2, max(hi, 4.0)) + 0.5)
    ax.set_xlabel("acceleration (m/s²)")
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
