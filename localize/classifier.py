"""The district classifier: frozen backbone -> global average pooling -> dense -> softmax (Adam).

Because the backbone is frozen, its pooled features are computed once per
patch (and per augmented view) and cached beside the patch file, so training
the head takes seconds. Models are saved as a state dict (``MODEL.pt``, loaded
with ``weights_only=True``) plus JSON metadata (``MODEL.json``) that records the
classes, the backbone, its weights and preprocessing, the tap and the window.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from geotiles.errors import PatchFileError, first_line
from geotiles.files import atomic_output, atomic_write_text, dumps_json

from .backbones import Backbone, check_compatible, load_backbone, tensor_digest
from .errors import ModelError, QueryError
from .features import Grid
from .views import north_up_side_m, to_network


def check_districts(names: Iterable[str], classes: Sequence[str]) -> None:
    """Refuse districts ``names`` that are not among a model's ``classes`` (:class:`ModelError`)."""
    other = [n for n in names if n not in classes]
    if other:
        raise ModelError(f"districts {other} are not among the model's {list(classes)}: train and validate on "
                         "patch files of the same districts")


def relabel(y: np.ndarray, names: Sequence[str], classes: Sequence[str]) -> np.ndarray:
    """Labels ``y`` indexing ``names`` as indices into ``classes`` (districts matched by name)."""
    check_districts(names, classes)
    return np.array([list(classes).index(n) for n in names], np.int64)[y]


def _cache_path(patches: Path, backbone: Backbone, tap: str, view: int, seed: int, pooled: bool) -> Path:
    """One cache file per patch file and way of computing: a rebuilt patch file replaces its
    cache rather than adding one (the patch file's identity is kept inside, see :func:`_source_id`)."""
    key = f"{json.dumps(backbone.describe(), sort_keys=True)}|{tap}|{view}|{seed}|{'pooled' if pooled else 'maps'}"
    return patches.parent / f".{patches.stem}.feat-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"


def _source_id(patches: Path) -> str:
    st = patches.stat()
    return f"{patches.resolve()}|{st.st_size}|{st.st_mtime_ns}"


def _load_cache(path: Path, source: str) -> np.ndarray | None:
    try:
        with np.load(path) as z:
            return z["feats"] if str(z["source"]) == source else None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # damaged: computed again, replaced
        return None


@torch.no_grad()
def backbone_features(backbone: Backbone, patches: str | Path | Sequence[str | Path], tap: str | None = None, split: str | None = None,
                      view: int = 0, seed: int = 0, batch: int = 16, cache: bool = True, pooled: bool = True,
                      progress=None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Backbone outputs of a patch file, labels (N,) and class names.

    ``pooled``: globally average-pooled features (N, C) float32; else the whole
    feature maps (N, C, h, w) as float16. ``view`` 0 is the patch itself; view k > 0
    is an augmented copy (seeded rotation in [-10, 10] degrees and flips). Outputs of
    every patch are cached beside the patch file; ``split`` selects after.
    """
    from geotiles.augment import Augment
    from geotiles.dataset import PatchDataset

    if not isinstance(patches, (str, Path)):  # several files: their districts are matched by name
        parts = [backbone_features(backbone, p, tap, split, view, seed, batch, cache, pooled, progress) for p in patches]
        classes = list(dict.fromkeys(c for _, _, cs in parts for c in cs))
        labels = [relabel(y, cs, classes) for _, y, cs in parts]
        return np.concatenate([f for f, _, _ in parts]), np.concatenate(labels), classes
    patches = Path(patches)
    tap = tap or backbone.default_tap
    full = PatchDataset(patches, transform=Augment(seed=seed, epoch=view) if view else None)
    path = _cache_path(patches, backbone, tap, view, seed, pooled)
    source = _source_id(patches)
    feats = _load_cache(path, source) if cache and path.is_file() else None
    if feats is None:
        out = []
        for i in range(0, len(full), batch):
            imgs = torch.stack([full[j]["image"] for j in range(i, min(i + batch, len(full)))])
            f = backbone.features(imgs, tap)
            out.append(f.mean(dim=(2, 3)).numpy().astype(np.float32) if pooled else f.numpy().astype(np.float16))
            if progress:
                progress(min(i + batch, len(full)), len(full))
        feats = np.concatenate(out)
        if cache:
            with atomic_output(path) as tmp:
                np.savez(tmp, feats=feats, source=np.array(source))
            for stale in patches.parent.glob(f".{patches.stem}.feat-*.npy"):  # older, one-per-version caches
                stale.unlink(missing_ok=True)
    labels = full.labels
    if split is not None:
        sel = PatchDataset(patches, split=split)
        idx = sel.rows
        return feats[idx], labels[idx], full.classes
    return feats, labels, full.classes


def pooled_features(backbone: Backbone, patches: str | Path | Sequence[str | Path], tap: str | None = None, split: str | None = None,
                    view: int = 0, seed: int = 0, batch: int = 16, cache: bool = True,
                    progress=None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Globally average-pooled features (N, C), labels (N,) and class names (see :func:`backbone_features`)."""
    return backbone_features(backbone, patches, tap, split, view, seed, batch, cache, True, progress)


class DistrictHead(nn.Module):
    """Dense layer over pooled features (softmax is applied in the loss and at prediction)."""

    def __init__(self, channels: int, classes: int) -> None:
        super().__init__()
        self.norm_mean = nn.Parameter(torch.zeros(channels), requires_grad=False)
        self.norm_std = nn.Parameter(torch.ones(channels), requires_grad=False)
        self.fc = nn.Linear(channels, classes)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return self.fc((f - self.norm_mean) / self.norm_std)


@dataclass
class DistrictClassifier:
    """A trained head (and, when fine-tuned, the backbone's retrained last block) with its metadata."""

    head: DistrictHead
    meta: dict
    tuned: dict[str, torch.Tensor] | None = None  # backbone tensors replaced by fine-tuning (torchvision keys)

    @property
    def classes(self) -> list[str]:
        return list(self.meta["classes"])

    def save(self, path: str | Path) -> None:
        """Write ``path`` (state dict) and ``path.json`` (metadata), each atomically."""
        path = Path(path)
        state = dict(self.head.state_dict())
        state.update({f"backbone.{k}": v for k, v in (self.tuned or {}).items()})
        with atomic_output(path) as tmp:
            torch.save(state, tmp)
        atomic_write_text(path.with_suffix(".json"), dumps_json(self.meta, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> DistrictClassifier:
        path = Path(path)
        side = path.with_suffix(".json")
        if not path.is_file() or not side.is_file():
            raise ModelError(f"model not found: {path} (and {side.name} beside it)")
        try:
            meta = json.loads(side.read_text())
            state = torch.load(path, map_location="cpu", weights_only=True)
            tuned = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
            head = DistrictHead(int(meta["channels"]), len(meta["classes"]))
            head.load_state_dict({k: v for k, v in state.items() if not k.startswith("backbone.")})
        except Exception as exc:  # torch.load raises many types for a damaged file
            raise ModelError(f"{path} is not a district classifier: {first_line(exc)}") from exc
        head.eval()
        return cls(head, meta, tuned or None)

    def backbone(self) -> Backbone:
        """The backbone the model was trained on (with its fine-tuned block, if any)."""
        rec = self.meta["backbone"]
        base = rec["weights"].split("+")[0]
        b = load_backbone(rec["backbone"], base if not base.startswith("file:") else "auto")
        if self.tuned:
            b = with_tuned(b, self.tuned)
        check_compatible(rec, b)
        return b

    @torch.no_grad()
    def predict_features(self, feats: np.ndarray) -> np.ndarray:
        """Class probabilities (N, K) of pooled features."""
        return torch.softmax(self.head(torch.from_numpy(np.asarray(feats, np.float32))), 1).numpy()

    @torch.no_grad()
    def check_ground_size(self, side_m: float, name: str = "the image") -> None:
        """Refuse an image less than half the model's window on the ground (``side_m``: its
        shorter side in ground metres): it shows too little of a district to tell which."""
        window_m = self.meta.get("window_m")
        if window_m and side_m < 0.5 * window_m:
            raise QueryError(f"{name} covers {side_m:.0f} m, too small to classify: the model saw {window_m:.0f} m "
                             "windows (give an image at least half that wide)")

    def view(self, image: np.ndarray, gsd_m: float, heading_deg: float | None = None) -> np.ndarray:
        """What the model is shown of a camera frame (H, W, 3) uint8 of ``gsd_m`` ground metres per
        pixel whose top points to ``heading_deg`` (clockwise from north): its north-up window about
        the centre, as large as the model's (``window_m``) or the largest the frame holds, at the
        model's ground scale, as the model saw its windows (a whole frame resized would show it
        the ground smaller, and turned): (S, S, 3) uint8, S the model's input or less."""
        window_m, window_px = self.meta["window_m"], self.meta["window_px"]
        side_m = min(window_m, 0.97 * north_up_side_m(image, gsd_m, heading_deg))
        self.check_ground_size(side_m, "the frame's north-up view")
        input_px = int(self.meta.get("input_px", 224))
        px_m = window_m / window_px  # ground metres per pixel of the model's windows
        grid = Grid(max(1, int(side_m / px_m)), max(32, int(round(input_px * side_m / window_m))), 32)
        return to_network(image, gsd_m, _ModelWindow(grid, px_m), heading_deg)

    def predict_view(self, image: np.ndarray, gsd_m: float, heading_deg: float | None = None,
                     backbone: Backbone | None = None) -> np.ndarray:
        """Class probabilities (K,) of a camera frame's :meth:`view`; a model that does not know
        its window's ground size classifies the whole image (:meth:`predict_image`)."""
        if not self.meta.get("window_m") or not self.meta.get("window_px"):
            return self.predict_image(image, backbone)
        x = self.view(image, gsd_m, heading_deg)
        return self.predict_images(torch.from_numpy(x.transpose(2, 0, 1).copy())[None], backbone)[0]

    def predict_image(self, image: np.ndarray, backbone: Backbone | None = None) -> np.ndarray:
        """Class probabilities (K,) of one RGB image (H, W, 3) uint8, resized to the model's input."""
        import cv2

        from geotiles.samplers import MIN_WINDOW_PX

        if image.ndim != 3 or min(image.shape[:2]) < MIN_WINDOW_PX:
            raise QueryError(f"image of {image.shape[1]}x{image.shape[0]} px is too small to classify: at least "
                             f"{MIN_WINDOW_PX} px a side, ideally the model's {self.meta.get('window_px')} px window")
        size = int(self.meta.get("input_px", 224))
        x = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
        return self.predict_images(torch.from_numpy(x.transpose(2, 0, 1).copy())[None], backbone)[0]

    @torch.no_grad()
    def predict_images(self, images: torch.Tensor, backbone: Backbone | None = None) -> np.ndarray:
        """Class probabilities of uint8 RGB images (N, 3, H, W)."""
        b = backbone or self.backbone()
        f = b.features(images, self.meta["tap"]).mean(dim=(2, 3)).numpy()
        return self.predict_features(f)


@dataclass(frozen=True)
class _ModelWindow:
    """A classifier's window as :func:`localize.views.to_network` cuts it."""

    grid: Grid
    gsd_m: float


def with_tuned(backbone: Backbone, tuned: dict[str, torch.Tensor]) -> Backbone:
    """A copy of ``backbone`` with some tensors replaced; its weights tag names them by digest."""
    module = copy.deepcopy(backbone.module)
    missing = set(tuned) - set(module.state_dict())
    if missing:
        raise ModelError(f"fine-tuned tensors {sorted(missing)[:2]} do not fit {backbone.name}")
    module.load_state_dict(tuned, strict=False)
    module.eval()
    tag = f"{backbone.weights}+tuned:{tensor_digest(tuned)[:12]}"
    # a new runtime for the new module (torch fp32: the tuned classifier's own backbone)
    return dataclasses.replace(backbone, weights=tag, module=module, runtime=None)


#: Where VGG16's last conv block starts (features index) for fine-tuning: block5_conv1 after block4_pool.
VGG16_LAST_BLOCK = 24
#: The map fine-tuning caches: the input of that block.
VGG16_TUNE_INPUT = "block4_pool"


def train_classifier(backbone: Backbone, train: str | Path | Sequence[str | Path], val=None, *, tap: str | None = None,
                     views: int = 1, epochs: int = 300, lr: float = 1e-2, seed: int = 0, fine_tune: bool = False,
                     tune_epochs: int = 6, progress=None) -> tuple[DistrictClassifier, dict]:
    """Train a district classifier on a patch file (reference rendering), validated on ``val``.

    Without ``val``, the file's validation split is used when it has one. The frozen
    backbone's pooled features are cached per augmented view, so training takes seconds.
    ``fine_tune`` then retrains VGG16's last conv block together with the head (Adam,
    mini-batches over cached block4_pool maps), the paper's proposed future work.
    """
    import h5py

    files = [Path(train)] if isinstance(train, (str, Path)) else [Path(t) for t in train]
    tap = tap or backbone.default_tap
    if fine_tune and (backbone.name != "vgg16" or tap not in ("block5_pool", "layer18")):
        raise ModelError("--fine-tune retrains VGG16's last conv block: use --backbone vgg16 with the block5_pool tap")
    has_split, windows, ground, names = False, set(), [], set()
    vals = [] if val is None else [Path(val)] if isinstance(val, (str, Path)) else [Path(v) for v in val]
    for f in vals:
        try:
            with h5py.File(f, "r") as h5:
                names |= {str(n) for n in h5.attrs["district_names"]}
        except (OSError, KeyError, ValueError) as exc:
            raise PatchFileError(f"{f} is not a patch file (make one with dus patches): {first_line(exc)}") from None
    train_names: set[str] = set()
    for f in files:
        try:
            with h5py.File(f, "r") as h5:
                train_names |= {str(n) for n in h5.attrs["district_names"]}
                has_split |= bool((h5["split"][:] == 1).any())
                windows.add(int(h5.attrs["window_px"]))
                old = h5.attrs.get("ground_m_per_px", [])  # patch files before gsd_m
                ground += [float(g) for g in np.atleast_1d(h5.attrs.get("gsd_m", old))]
        except (OSError, KeyError, ValueError) as exc:
            raise PatchFileError(f"{f} is not a patch file (make one with dus patches): {first_line(exc)}") from None
    check_districts(sorted(names), sorted(train_names))  # before any feature is computed and cached
    if len(windows) > 1:
        raise ModelError(f"training files have different window sizes {sorted(windows)}: one model per window size")
    window = windows.pop()
    train = files[0] if len(files) == 1 else files
    split = "train" if has_split and val is None else None
    xs, ys = [], []
    for v in range(views + 1):
        x, y, classes = pooled_features(backbone, train, tap, split=split, view=v, seed=seed,
                                        progress=progress and (lambda d, t, v=v: progress(f"features (view {v})", d, t)))
        xs.append(x)
        ys.append(y)
    xv = yv = None
    if val is not None or has_split:
        xv, yv, vclasses = pooled_features(backbone, val or train, tap, split=None if val else "val",
                                           progress=progress and (lambda d, t: progress("validation features", d, t)))
        yv = relabel(yv, vclasses, classes)
    head, hist = train_head(np.vstack(xs), np.concatenate(ys), classes, epochs=epochs, lr=lr, seed=seed,
                            x_val=xv, y_val=yv)
    meta = {"classes": classes, "backbone": backbone.describe(), "tap": tap, "channels": int(xs[0].shape[1]),
            "window_px": window, "window_m": round(window * float(np.median(ground)), 2) if ground else None,
            "input_px": 224, "views": views, "epochs": epochs, "lr": lr, "seed": seed,
            "train_patches": [str(f) for f in files], "train_accuracy": hist["train_accuracy"],
            "val_accuracy": hist.get("val_accuracy"), "fine_tuned": None}
    clf = DistrictClassifier(head, meta)
    if fine_tune:
        data = TrainingData(train, val, split, views, seed)
        clf, tune_hist = _fine_tune(backbone, clf, data, epochs=tune_epochs, progress=progress)
        hist.update(tune_hist)
        clf.meta.update({"fine_tuned": "block5", "tune_epochs": tune_epochs, **tune_hist})
    return clf, hist


@dataclass(frozen=True)
class TrainingData:
    """What a classifier trains on: patch file(s), validation patches (or the training file's
    validation split when ``split`` is ``"train"``), augmented views per patch, and the seed."""

    train: Path | list[Path]
    val: str | Path | None
    split: str | None
    views: int
    seed: int


def _fine_tune(backbone: Backbone, clf: DistrictClassifier, data: TrainingData, *, epochs: int,
               progress=None) -> tuple[DistrictClassifier, dict]:
    """Retrain VGG16's last conv block with the head on cached block4_pool maps (Adam)."""
    seed, val = data.seed, data.val

    def maps(path, sp, v=0):
        return backbone_features(backbone, path, VGG16_TUNE_INPUT, split=sp, view=v, seed=seed, pooled=False,
                                 progress=progress and (lambda d, t: progress(f"block4 maps (view {v})", d, t)))

    xs, ys = zip(*[maps(data.train, data.split, v)[:2] for v in range(data.views + 1)])
    x, y = torch.from_numpy(np.concatenate(xs)), torch.from_numpy(np.concatenate(ys))
    tail = copy.deepcopy(nn.Sequential(*backbone.module.features[VGG16_LAST_BLOCK:])).cpu()  # tuned on the CPU
    for p in tail.parameters():
        p.requires_grad_(True)
    head = copy.deepcopy(clf.head)
    opt = torch.optim.Adam([{"params": tail.parameters(), "lr": 1e-5},
                            {"params": [head.fc.weight, head.fc.bias], "lr": 1e-3}])
    loss_fn = nn.CrossEntropyLoss()
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    tail.train()
    losses = []
    for ep in range(epochs):
        order = torch.randperm(len(x), generator=g)
        total = 0.0
        for i in range(0, len(x), 32):
            idx = order[i:i + 32]
            opt.zero_grad()
            loss = loss_fn(head(tail(x[idx].float()).mean(dim=(2, 3))), y[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(x))
        if progress:
            progress("fine-tuning (epochs)", ep + 1, epochs)
    tail.eval()
    head.eval()
    tuned = {f"features.{VGG16_LAST_BLOCK + int(k.split('.')[0])}.{k.split('.', 1)[1]}": v.detach().clone()
             for k, v in tail.state_dict().items()}
    out = DistrictClassifier(head, dict(clf.meta), tuned)
    out.meta["backbone"] = with_tuned(backbone, tuned).describe()
    hist = {"tune_loss": losses}
    if val is not None or data.split == "train":
        xv, yv, vclasses = maps(val or data.train, None if val else "val")
        yv = relabel(yv, vclasses, clf.classes)
        with torch.no_grad():
            pv = head(tail(torch.from_numpy(xv).float()).mean(dim=(2, 3))).argmax(1).numpy()
        hist["tuned_val_accuracy"] = float((pv == yv).mean())
    return out, hist


def evaluate_classifier(clf: DistrictClassifier, patches: str | Path | Sequence[str | Path], backbone: Backbone | None = None,
                        progress=None) -> dict:
    """:func:`metrics` of a classifier on a patch file (districts matched by name)."""
    b = backbone or clf.backbone()
    x, y, classes = pooled_features(b, patches, clf.meta["tap"],
                                    progress=progress and (lambda d, t: progress("features", d, t)))
    unknown = set(classes) - set(clf.classes)
    if unknown:
        raise ModelError(f"test districts {sorted(unknown)} are unknown to the model (it knows {clf.classes})")
    y = relabel(y, classes, clf.classes)
    return metrics(y, clf.predict_features(x).argmax(1), clf.classes)


def train_head(x: np.ndarray, y: np.ndarray, classes: list[str], *, epochs: int = 300, lr: float = 1e-2,
               weight_decay: float = 1e-4, seed: int = 0, x_val=None, y_val=None) -> tuple[DistrictHead, dict]:
    """Train the dense layer with Adam (full batch: the cached features fit in memory)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xt, yt = torch.from_numpy(x.astype(np.float32)), torch.from_numpy(y.astype(np.int64))
    head = DistrictHead(x.shape[1], len(classes))
    head.norm_mean.data = xt.mean(0)
    head.norm_std.data = xt.std(0) + 1e-6
    with torch.no_grad():
        nn.init.normal_(head.fc.weight, std=0.01, generator=g)
        head.fc.bias.zero_()
    opt = torch.optim.Adam([head.fc.weight, head.fc.bias], lr=lr, weight_decay=weight_decay)
    loss_fn = nn.CrossEntropyLoss()
    hist = {"loss": []}
    for _ in range(epochs):
        opt.zero_grad()
        loss = loss_fn(head(xt), yt)
        loss.backward()
        opt.step()
        hist["loss"].append(float(loss.detach()))
    head.eval()
    with torch.no_grad():
        hist["train_accuracy"] = float((head(xt).argmax(1) == yt).float().mean())
        if x_val is not None and len(x_val):
            hist["val_accuracy"] = float((head(torch.from_numpy(x_val.astype(np.float32))).argmax(1).numpy() == y_val).mean())
    return head, hist


def metrics(y_true: np.ndarray, y_pred: np.ndarray, classes: list[str]) -> dict:
    """Accuracy, per-district precision and recall, and the confusion matrix (rows: truth)."""
    k = len(classes)
    cm = np.zeros((k, k), np.int64)
    for t, p in zip(y_true, y_pred):
        cm[t, p] += 1
    per = {}
    for i, c in enumerate(classes):
        tp = cm[i, i]
        per[c] = {"precision": float(tp / cm[:, i].sum()) if cm[:, i].sum() else 0.0,
                  "recall": float(tp / cm[i].sum()) if cm[i].sum() else 0.0, "support": int(cm[i].sum())}
    return {"accuracy": float(np.trace(cm) / max(cm.sum(), 1)), "per_district": per, "confusion_matrix": cm.tolist(),
            "classes": classes}
