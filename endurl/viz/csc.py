"""Figures of a trained CSC (docs/csc.md): the confusion matrix of its test set and a k-means +
t-SNE cluster plot of zone observations (scikit-learn)."""
from __future__ import annotations

import numpy as np

from endurl.csc.labels import N_STAGES, STAGE_NAMES


def confusion_figure(confusion: np.ndarray, title: str):
    """Counts of true (rows) × predicted (columns) stages."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.metrics import ConfusionMatrixDisplay

    fig, ax = plt.subplots(figsize=(7, 6))
    ConfusionMatrixDisplay(confusion, display_labels=list(STAGE_NAMES)).plot(
        ax=ax, values_format="d", colorbar=False, cmap="Blues", xticks_rotation=45)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def cluster_figure(X: np.ndarray, y: np.ndarray, n_points: int = 1000, seed: int = 0, title: str = ""):
    """k-means (k = 6) of a subset of zone observations, shown on their t-SNE embedding, next
    to the same points coloured by their true stage (how well the inputs separate the stages)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.cluster import KMeans
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(seed)
    idx = rng.choice(len(y), size=min(n_points, len(y)), replace=False)
    Xs, ys = X[idx], y[idx]
    # one BLAS/OpenMP thread: on a shared 2-core machine more threads made t-SNE ~5× slower
    with threadpool_limits(1):
        clusters = KMeans(n_clusters=N_STAGES, n_init=10, random_state=seed).fit_predict(Xs)
        emb = TSNE(n_components=2, init="pca", perplexity=min(30.0, max(5.0, len(ys) / 10)),
                   random_state=seed, n_jobs=1).fit_transform(Xs)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    cmap = plt.get_cmap("tab10")
    for k in range(N_STAGES):
        m = clusters == k
        axes[0].scatter(emb[m, 0], emb[m, 1], s=6, color=cmap(k), label=f"cluster {k}")
        m = ys == k
        axes[1].scatter(emb[m, 0], emb[m, 1], s=6, color=cmap(k), label=STAGE_NAMES[k])
    axes[0].set_title("k-means clusters (k = 6)")
    axes[1].set_title("true stage (t + 10)")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(markerscale=3, fontsize=8, loc="best")
    fig.suptitle(title or f"t-SNE of {len(ys)} zone observations")
    fig.tight_layout()
    return fig
