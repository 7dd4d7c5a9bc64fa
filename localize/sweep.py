"""Accuracy against window size (the paper's Fig. 3): one district classifier per window.

For each window size the reference maps are cut into balanced training patches and
the query maps into jittered test patches (the paper's protocol: train on one
provider, test on the other); a classifier is trained and tested; the results go to
``sweep.json`` and the accuracy-vs-window plot to ``sweep.png``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from geotiles.files import atomic_output, atomic_write_text, dumps_json

from .backbones import Backbone
from .classifier import evaluate_classifier, train_classifier


def sweep(reference_maps: Sequence[str | Path], query_maps: Sequence[str | Path], names: Sequence[str],
          windows: Sequence[int], out: str | Path, backbone: Backbone, *, train_per_district: int = 40,
          test_per_district: int = 30, views: int = 1, seed: int = 0, fine_tune: bool = False,
          log: Callable[[str], None] | None = None) -> dict:
    """Train and test one classifier per window size (px); returns and writes the results."""
    from geotiles.patches import write_patches

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for w in windows:
        t0 = time.perf_counter()
        tr = write_patches(reference_maps, out / f"reference-{w}.h5", window=w, balance=train_per_district,
                           resize=224, names=names, overwrite=True)
        te = write_patches(query_maps, out / f"query-{w}.h5", window=w, balance=test_per_district,
                           jitter=max(1, w // 10), seed=seed + 1, resize=224, names=names, overwrite=True)
        clf, hist = train_classifier(backbone, tr.path, views=views, seed=seed, fine_tune=fine_tune)
        name = f"classifier-{backbone.name}-{w}.pt"
        clf.save(out / name)
        m = evaluate_classifier(clf, te.path, clf.backbone() if fine_tune else backbone)
        rows.append({"window_px": w, "train_patches": tr.patches, "test_patches": te.patches,
                     "train_accuracy": round(hist["train_accuracy"], 4), "accuracy": round(m["accuracy"], 4),
                     "per_district_recall": {k: round(v["recall"], 4) for k, v in m["per_district"].items()},
                     "model": name, "seconds": round(time.perf_counter() - t0, 1)})
        if log:
            log(f"window {w} px: {m['accuracy']:.1%} on {te.patches} query patches ({rows[-1]['seconds']} s)")
    result = {"backbone": backbone.describe(), "fine_tuned": fine_tune, "views": views, "seed": seed,
              "protocol": "train on the reference maps, test on jittered windows of the query maps", "rows": rows}
    atomic_write_text(out / "sweep.json", dumps_json(result, indent=2) + "\n")
    plot_sweep([result], out / "sweep.png")
    return result


def plot_sweep(results: Sequence[dict], path: str | Path, title: str = "") -> None:
    """Accuracy against window size, one line per sweep (the paper's Fig. 3)."""
    from geotiles.imaging import pyplot

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in results:
        xs = [row["window_px"] for row in r["rows"]]
        ys = [100 * row["accuracy"] for row in r["rows"]]
        label = r["backbone"]["backbone"] + (" (fine-tuned)" if r.get("fine_tuned") else "")
        ax.plot(xs, ys, marker="o", label=label)
    ax.set_xlabel("window size (px)")
    ax.set_ylabel("cross-provider accuracy (%)")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title or "district classification against window size")
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
