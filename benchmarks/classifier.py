"""Benchmark: backbone patches/s (VGG16, EfficientNet-Lite0) on the CPU, head training time,
and training on cached features against training through the frozen backbone, in one run.

Both trainings see the same patches, the same head and the same number of epochs; the
through-backbone run recomputes the frozen features every epoch, as a naive loop would.

Run: .venv/bin/python benchmarks/classifier.py [--patches 64] [--epochs 5]
"""

from __future__ import annotations

import argparse
import json
import time

import mercantile
import numpy as np
import torch
from torch import nn

from geotiles.synthetic import SyntheticCity
from localize.backbones import load_backbone
from localize.classifier import DistrictHead, train_head


def synthetic_patches(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` 224 px reference patches of the synthetic city, labelled by district."""
    city = SyntheticCity("synthetic7", "reference", 1024)
    imgs, labels = [], []
    for i in range(n):
        k = i % len(city.districts)
        d = city.districts[k]
        t = mercantile.tile(d.lon, d.lat, 17)
        off = i // len(city.districts)
        imgs.append(city.tile_rgb(mercantile.Tile(t.x + off % 3 - 1, t.y + off // 3 % 3 - 1, 17)))
        labels.append(k)
    x = torch.from_numpy(np.stack(imgs).transpose(0, 3, 1, 2).copy())
    x = nn.functional.interpolate(x.float(), size=224, mode="area").round().to(torch.uint8)
    return x, torch.tensor(labels)


def patches_per_second(backbone, x: torch.Tensor, batch: int = 16) -> float:
    backbone.features(x[:2])  # warm-up
    t = time.perf_counter()
    for i in range(0, len(x), batch):
        backbone.features(x[i:i + batch])
    return len(x) / (time.perf_counter() - t)


def through_backbone(backbone, x, y, epochs: int, batch: int = 16) -> float:
    """Seconds to train the head for ``epochs`` with features recomputed every epoch."""
    torch.manual_seed(0)
    t = time.perf_counter()
    head = None
    for _ in range(epochs):
        for i in range(0, len(x), batch):
            f = backbone.features(x[i:i + batch]).mean(dim=(2, 3))
            if head is None:
                head = DistrictHead(f.shape[1], 7)
                opt = torch.optim.Adam(head.fc.parameters(), lr=1e-2)
            opt.zero_grad()
            nn.functional.cross_entropy(head(f), y[i:i + batch]).backward()
            opt.step()
    return time.perf_counter() - t


def cached(backbone, x, y, epochs: int, batch: int = 16) -> tuple[float, float, np.ndarray]:
    """Seconds for one feature pass and for the head's training on the cached features; the features."""
    t = time.perf_counter()
    f = torch.cat([backbone.features(x[i:i + batch]).mean(dim=(2, 3)) for i in range(0, len(x), batch)]).numpy()
    t_feat = time.perf_counter() - t
    t = time.perf_counter()
    train_head(f, y.numpy(), [str(k) for k in range(7)], epochs=epochs)
    return t_feat, time.perf_counter() - t, f


def head_time(f: np.ndarray, y: np.ndarray, n: int = 504, epochs: int = 300) -> float:
    """Seconds to train the head on ``n`` cached features (the demo's 7 x 36 patches x 2 views)."""
    reps = -(-n // len(f))
    rng = np.random.default_rng(0)
    fx = np.tile(f, (reps, 1))[:n] * rng.uniform(0.9, 1.1, (n, f.shape[1])).astype(np.float32)
    t = time.perf_counter()
    train_head(fx, np.tile(y, reps)[:n], [str(k) for k in range(7)], epochs=epochs)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patches", type=int, default=64)
    ap.add_argument("--epochs", type=int, default=5, help="Epochs of the through-backbone comparison.")
    a = ap.parse_args()
    x, y = synthetic_patches(a.patches)
    out = {"threads": torch.get_num_threads(), "patches": a.patches, "input_px": 224, "backbones": {}}
    for name in ("vgg16", "efficientnet-lite0"):
        b = load_backbone(name)
        pps = patches_per_second(b, x)
        t_feat, t_head, f = cached(b, x, y, a.epochs)
        t_head300 = head_time(f, y.numpy())
        t_through = through_backbone(b, x, y, a.epochs)
        out["backbones"][name] = {
            "patches_per_s": round(pps, 2),
            "cached": {"feature_pass_s": round(t_feat, 2), "head_s": round(t_head, 3), "epochs": a.epochs},
            "head_504_features_300_epochs_s": round(t_head300, 3),
            "through_backbone": {"s": round(t_through, 2), "epochs": a.epochs},
            "speedup_cached_vs_through": round(t_through / (t_feat + t_head), 2),
            # the real training runs 300 epochs: through the backbone that is 300 feature passes
            "speedup_at_300_epochs_projected": round(t_through / a.epochs * 300 / (t_feat + t_head300), 1),
        }
    v, e = out["backbones"]["vgg16"], out["backbones"]["efficientnet-lite0"]
    out["efficientnet_vs_vgg16_patches_per_s"] = round(e["patches_per_s"] / v["patches_per_s"], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
