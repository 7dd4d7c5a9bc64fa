"""The district classifier as a build stage, the window sweep, and fine-tuning the last block."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest
import torch

from catalog.build import build
from catalog.store import DistrictCatalog
from localize.backbones import load_backbone
from localize.classifier import (
    VGG16_LAST_BLOCK,
    DistrictClassifier,
    evaluate_classifier,
    train_classifier,
)
from localize.errors import ModelError


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """A synthetic7 catalog of 768 px districts with maps and patches built."""
    root = tmp_path_factory.mktemp("city") / "catalog"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DUS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        DistrictCatalog.init(root, "synthetic7", size_px=768)
        build(root, stages=["fetch", "patches"], jobs=2)
    return root


def test_build_classifier_stage(city, tmp_path, run_dus):
    rep = build(city, stages=["classifier"], backbone="efficientnet-lite0")
    assert rep.built == ["catalog/classifier"]
    cat = DistrictCatalog.open(city)
    art = cat.city_artefacts()["classifier"]
    assert art.path.is_file() and art.provenance["parameters"]["backbone"] == "efficientnet-lite0"
    cat.validate()
    meta = json.loads(art.path.with_suffix(".json").read_text())
    assert meta["classes"] == cat.slugs() and meta["window_px"] == 500
    # trained on the reference rendering, tested on the query one: far above chance (1/7)
    assert meta["test"]["accuracy"] >= 0.6 and meta["test"]["patches"] >= 40
    assert art.path.with_name(f"{art.path.stem}-confusion.png").stat().st_size > 1000
    assert build(city, stages=["classifier"], backbone="efficientnet-lite0").built == []
    # a different backbone is a different artefact: rebuilt, not reused
    assert cat.up_to_date(None, "classifier", {**art.provenance["parameters"], "backbone": "vgg16"}) is False

    # dus classify on a query patch written as a PNG
    d = cat.district("heliopolis")
    with h5py.File(d.artefacts["query-patches"].path) as h5:
        img = h5["patches"][0]
    png = tmp_path / "q.png"
    cv2.imwrite(str(png), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    code, out, err = run_dus(["classify", "--model", str(art.path), str(png)])
    assert code == 0, err
    line = json.loads(out)
    assert set(line["probabilities"]) == set(cat.slugs())
    assert line["probability"] == max(line["probabilities"].values())
    assert abs(sum(line["probabilities"].values()) - 1) < 1e-4


def test_a_turned_frame_is_classified_as_the_model_saw_its_windows(city):
    """A camera frame is shown to the classifier north-up, cut to the model's window at its ground
    scale: a frame turned 40 degrees and wider than the window is shown (and classified as) the
    north-up window itself; a frame smaller than half the window is refused."""
    import rasterio

    from localize.errors import QueryError

    build(city, stages=["classifier"], backbone="efficientnet-lite0")
    cat = DistrictCatalog.open(city)
    clf = DistrictClassifier.load(cat.city_artefacts()["classifier"].path)
    b = clf.backbone()
    px_m, win = clf.meta["window_m"] / clf.meta["window_px"], clf.meta["window_px"]
    with rasterio.open(cat.district("heliopolis").artefacts["query-map"].path) as ds:
        rgb = np.moveaxis(ds.read([1, 2, 3]), 0, -1)
    gsd_m = px_m  # the query map is at the model's scale
    cy, cx = rgb.shape[0] // 2, rgb.shape[1] // 2
    north_up = rgb[cy - win // 2:cy + win // 2, cx - win // 2:cx + win // 2]
    # the frame's top points 40 degrees east of north: the ground turned 40 degrees anticlockwise
    turned = cv2.warpAffine(rgb, cv2.getRotationMatrix2D((cx, cy), 40.0, 1.0), rgb.shape[1::-1],
                            flags=cv2.INTER_LINEAR)
    frame = turned[cy - 384:cy + 384, cx - 384:cx + 384]  # holds the turned window, corners and all
    size = clf.meta["input_px"]
    shown = cv2.resize(north_up, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
    assert np.abs(clf.view(frame, gsd_m, 40.0) - shown).mean() < 6  # grey levels: interpolation only
    assert np.abs(clf.view(frame, gsd_m, -40.0) - shown).mean() > 20  # turned the wrong way
    want = clf.predict_image(north_up, b)
    got = clf.predict_view(frame, gsd_m, 40.0, b)
    assert np.abs(got - want).max() < 0.1, (got, want)
    with pytest.raises(QueryError, match="too small to classify"):
        clf.predict_view(frame[:200, :200], gsd_m, 0.0, b)


def test_sweep_writes_table_and_figure(city, tmp_path, run_dus):
    out = tmp_path / "sweep"
    code, stdout, err = run_dus(["sweep", "-c", str(city), "--windows", "200,300", "--out-dir", str(out),
                                         "--backbone", "efficientnet-lite0", "--train-per-district", "8",
                                         "--test-per-district", "6", "-q"])
    assert code == 0, err
    r = json.loads((out / "sweep.json").read_text())
    assert [row["window_px"] for row in r["rows"]] == [200, 300]
    for row in r["rows"]:
        assert row["test_patches"] >= 7 * 4 and row["accuracy"] > 2 / 7
        with h5py.File(out / f"query-{row['window_px']}.h5") as h5:
            assert h5.attrs["window_px"] == row["window_px"] and h5.attrs["jitter_px"] > 0
        assert DistrictClassifier.load(out / row["model"]).meta["window_px"] == row["window_px"]
    assert (out / "sweep.png").stat().st_size > 1000
    assert json.loads(stdout)["accuracy"] == {"200": r["rows"][0]["accuracy"], "300": r["rows"][1]["accuracy"]}


@pytest.mark.parametrize("windows", ["", "10,20", "a,b"])
def test_sweep_bad_windows(city, tmp_path, run_dus, windows):
    code, _, err = run_dus(["sweep", "-c", str(city), "--windows", windows, "--out-dir", str(tmp_path / "s")])
    assert code == 2 and "Traceback" not in err


def test_fine_tune_last_block(city, tmp_path):
    cat = DistrictCatalog.open(city)
    from geotiles.patches import write_patches

    maps = [d.artefacts["reference-map"].path for d in cat.districts()]
    tr = write_patches(maps, tmp_path / "tr.h5", window=200, balance=3, resize=224, names=cat.slugs())
    vgg = load_backbone("vgg16", "packaged")
    clf, hist = train_classifier(vgg, tr.path, views=0, epochs=50, fine_tune=True, tune_epochs=1)
    assert clf.meta["fine_tuned"] == "block5" and len(hist["tune_loss"]) == 1
    assert sorted(clf.tuned) == sorted(f"features.{i}.{p}" for i in (24, 26, 28) for p in ("weight", "bias"))
    base = vgg.module.state_dict()
    assert not torch.equal(clf.tuned["features.24.weight"], base["features.24.weight"])  # it did train
    assert "+tuned:" in clf.meta["backbone"]["weights"]
    clf.save(tmp_path / "ft.pt")
    again = DistrictClassifier.load(tmp_path / "ft.pt")
    b = again.backbone()
    assert torch.equal(b.module.state_dict()["features.24.weight"], clf.tuned["features.24.weight"])
    assert torch.equal(vgg.module.state_dict()["features.24.weight"], base["features.24.weight"])  # base untouched
    m = evaluate_classifier(again, tr.path, b)
    assert np.array(m["confusion_matrix"]).sum() == tr.patches
    with h5py.File(tr.path) as h5:
        x = torch.from_numpy(h5["patches"][:2].transpose(0, 3, 1, 2).copy())
    assert np.allclose(again.predict_images(x, b), clf.predict_images(x, b), atol=1e-5)
    # the tuned backbone's maps come from its tuned tensors, not from the base module's runtime
    assert not torch.allclose(b.features(x, "block5_pool"), vgg.features(x, "block5_pool"))
    assert VGG16_LAST_BLOCK == 24
    with pytest.raises(ModelError, match="VGG16"):
        train_classifier(load_backbone("efficientnet-lite0"), tr.path, views=0, epochs=5, fine_tune=True)


def test_cli_fine_tune_needs_vgg16(city, tmp_path, run_dus):
    patches = DistrictCatalog.open(city).district("heliopolis").artefacts["reference-patches"].path
    out = tmp_path / "m.pt"
    code, _, err = run_dus(["train", "--patches", str(patches), "-o", str(out), "--backbone",
                                    "efficientnet-lite0", "--fine-tune", "-q"])
    assert code == 2 and "VGG16" in err and err.count("\n") == 0
    assert not out.exists() and not out.with_suffix(".json").exists()
