"""Real pretrained weights, taps, and the district classifier."""

from __future__ import annotations

import mercantile
import numpy as np
import pytest
import torch

from localize.backbones import (
    CAFFE,
    PACKAGED_VGG16_SHA256,
    check_compatible,
    load_backbone,
    packaged_state_dict,
    tensor_digest,
)
from localize.classifier import DistrictClassifier, metrics, train_head
from localize.classifierreport import plot_confusion
from localize.errors import ModelError, PreprocessingMismatch, WeightsNotFound


@pytest.fixture(scope="module")
def vgg():
    return load_backbone("vgg16", "packaged")


@pytest.fixture(scope="module")
def lite():
    return load_backbone("efficientnet-lite0")


def test_packaged_weights_are_the_real_ones(vgg):
    state = packaged_state_dict()
    assert tensor_digest(state) == PACKAGED_VGG16_SHA256
    assert len(state) == 26 and state["features.0.weight"].shape == (64, 3, 3, 3)
    assert vgg.preprocessing == CAFFE and vgg.weights == "packaged"
    # trained filters, not an initialisation: first-layer filters are smooth colour/edge detectors
    w = state["features.0.weight"]
    assert 0.05 < w.abs().mean() < 1.0 and w.std() > 0.1


def test_tampered_cache_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("DUS_CACHE_DIR", str(tmp_path))
    state = packaged_state_dict()  # converted into the fresh cache
    path = tmp_path / "weights" / "vgg16_imagenet_conv_packaged.pt"
    assert path.is_file()
    state["features.0.bias"] = state["features.0.bias"] + 1e-3
    torch.save(state, path)
    with pytest.raises(WeightsNotFound):
        packaged_state_dict()
    assert not path.exists()  # the bad file is dropped; the next call converts again
    assert tensor_digest(packaged_state_dict()) == PACKAGED_VGG16_SHA256


@pytest.mark.parametrize("tap, shape", [("layer14", (512, 14, 14)), ("layer18", (512, 7, 7)),
                                        ("block3_conv3", (256, 56, 56))])
def test_taps_have_documented_shapes(vgg, tap, shape):
    x = torch.randint(0, 255, (1, 3, 224, 224), dtype=torch.uint8)
    assert tuple(vgg.features(x, tap).shape) == (1, *shape)


def test_torchvision_layout_file_loads_unchanged(vgg, tmp_path):
    path = tmp_path / "vgg16.pth"
    torch.save({k: v for k, v in vgg.module.state_dict().items()}, path)
    other = load_backbone("vgg16", str(path))
    x = torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8)
    # a state-dict file is taken as torchvision's, whose preprocessing differs: same weights, other input
    assert other.weights == "file:vgg16.pth" and other.preprocessing != vgg.preprocessing
    with torch.no_grad():
        a = vgg.module(vgg.preprocessing(x), (30,))[30]
        b = other.module(vgg.preprocessing(x), (30,))[30]
    assert torch.equal(a, b)
    with pytest.raises(PreprocessingMismatch):
        check_compatible(vgg.describe(), other)


def test_missing_weights_file_says_so():
    with pytest.raises(WeightsNotFound):
        load_backbone("vgg16", "/nonexistent/vgg16.pth")


def synthetic_tiles(role: str, per: int = 4):
    from geotiles.synthetic import SyntheticCity

    city = SyntheticCity("synthetic7", role, 768)
    imgs, labels = [], []
    for k, d in enumerate(city.districts):
        t0 = mercantile.tile(d.lon, d.lat, 17)
        for dx, dy in [(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1), (1, 1)][:per]:
            imgs.append(city.tile_rgb(mercantile.Tile(t0.x + dx, t0.y + dy, 17)))
            labels.append(k)
    x = torch.from_numpy(np.stack(imgs).transpose(0, 3, 1, 2).copy())
    return torch.nn.functional.interpolate(x.float(), size=224, mode="area").round().to(torch.uint8), np.array(labels)


def test_classifier_on_tiny_synthetic_set_and_round_trip(lite, tmp_path):
    xtr, ytr = synthetic_tiles("reference", 6)
    xte, yte = synthetic_tiles("query", 2)
    views = [xtr, xtr.flip(-1), xtr.flip(-2)]
    ftr = np.vstack([lite.features(v).mean(dim=(2, 3)).numpy() for v in views])
    ytr = np.concatenate([ytr] * len(views))
    fte = lite.features(xte).mean(dim=(2, 3)).numpy()
    classes = [f"d{k}" for k in range(7)]
    head, hist = train_head(ftr, ytr, classes, epochs=200, seed=0)
    meta = {"classes": classes, "backbone": lite.describe(), "tap": "head", "channels": ftr.shape[1]}
    clf = DistrictClassifier(head, meta)
    pred = clf.predict_features(fte).argmax(1)
    acc = float((pred == yte).mean())
    assert acc >= 0.5, acc  # chance is 1/7: far above it, across the two renderings, on 265 m tiles
    clf.save(tmp_path / "m.pt")
    again = DistrictClassifier.load(tmp_path / "m.pt")
    assert np.allclose(again.predict_features(fte), clf.predict_features(fte))
    assert np.allclose(again.predict_images(xte[:3], lite), clf.predict_features(fte[:3]), atol=1e-5)
    m = metrics(yte, pred, classes)
    assert m["accuracy"] == pytest.approx(acc) and np.array(m["confusion_matrix"]).sum() == len(yte)
    plot_confusion(m, tmp_path / "cm.png")
    assert (tmp_path / "cm.png").stat().st_size > 1000
    with pytest.raises(PreprocessingMismatch):
        check_compatible(again.meta["backbone"], load_backbone("vgg16", "packaged"))


def test_corrupt_model_is_refused(tmp_path):
    (tmp_path / "m.pt").write_bytes(b"junk")
    (tmp_path / "m.json").write_text("{}")
    with pytest.raises(ModelError):
        DistrictClassifier.load(tmp_path / "m.pt")
    with pytest.raises(ModelError):
        DistrictClassifier.load(tmp_path / "absent.pt")


def test_the_device_is_a_choice_and_an_absent_one_is_refused(vgg, tmp_path, run_dus):
    """``auto`` is the CPU on a machine without a GPU, and features come back on the CPU; a device
    the machine lacks is one line, exit 2, naming what it has."""
    from localize.backbones import resolve_device

    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type in (want, "mps")
    img = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (1, 3, 64, 64), dtype=np.uint8))
    assert vgg.device.type == "cpu" and vgg.features(img, "block3_conv3").device.type == "cpu"
    if not torch.cuda.is_available():
        (tmp_path / "map.tif").write_bytes(b"")  # refused before it is read
        code, _, err = run_dus(["index", tmp_path / "map.tif", "-o", tmp_path / "s.h5", "--device", "cuda"])
        assert code == 2 and "no CUDA device here" in err and len(err.splitlines()) == 1, err
