"""Reports of a district classifier's figures (:func:`localize.classifier.metrics`): the confusion matrix."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geotiles.files import atomic_output


def plot_confusion(m: dict, path: str | Path, title: str = "") -> None:
    """A confusion-matrix PNG like the paper's Fig. 5 (rows: true district, columns: predicted)."""
    from geotiles.imaging import pyplot

    plt = pyplot()

    cm = np.array(m["confusion_matrix"], float)
    norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    names = m["classes"]
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax.set_yticks(range(len(names)), names)
    for i in range(len(names)):
        for j in range(len(names)):
            ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black", fontsize=8)
    ax.set_xlabel("predicted district")
    ax.set_ylabel("true district")
    ax.set_title(title or f"accuracy {m['accuracy']:.1%}")
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
