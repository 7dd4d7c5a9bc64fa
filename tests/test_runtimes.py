"""Backbone runtimes: graphs exported from our own weights (ONNX Runtime, OpenVINO) and bf16
arithmetic give the maps torch gives at fp32, on real imagery where ../shared is present."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest
import rasterio
import torch
from conftest import SHARED, make_map

from localize.backbones import load_backbone
from localize.errors import RuntimeUnavailable
from localize.runtimes import exported_graph, file_sha256, make_runtime

TAPS = ("block3_conv3", "block4_pool")
CASES = [("torch", "bf16"), ("onnxruntime", "fp32"), ("openvino", "fp32"), ("openvino", "bf16")]


@pytest.fixture(scope="module")
def windows(tmp_path_factory) -> torch.Tensor:
    """Six 500 m windows of the NAIP 2020 map at the network's 224 px (a generated map without ../shared)."""
    path = SHARED / "naip" / "m_4709963_se_14_1_20200831.tif"
    if not path.is_file():
        path = make_map(tmp_path_factory.mktemp("rt") / "map.tif", 700, 500, seed=3)
    with rasterio.open(path) as src:
        rgb = np.moveaxis(src.read((1, 2, 3)), 0, -1)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(6):
        r, c = rng.integers(0, rgb.shape[0] - 100), rng.integers(0, rgb.shape[1] - 100)
        out.append(cv2.resize(rgb[r:r + 100, c:c + 100], (224, 224), interpolation=cv2.INTER_AREA))
    return torch.from_numpy(np.stack(out).transpose(0, 3, 1, 2).copy())


@pytest.mark.parametrize("runtime,precision", CASES)
def test_runtime_maps_agree_with_torch_fp32(vgg, windows, runtime, precision):
    if runtime != "torch":
        pytest.importorskip(runtime)
    ref = vgg.multi_features(windows, TAPS)
    other = load_backbone("vgg16", "packaged", runtime=runtime, precision=precision)
    got = other.multi_features(windows, TAPS)
    for tap in TAPS:
        assert got[tap].shape == ref[tap].shape and got[tap].dtype == torch.float32
        per_cell = torch.nn.functional.cosine_similarity(got[tap], ref[tap], dim=1)
        per_window = torch.nn.functional.cosine_similarity(got[tap].flatten(1), ref[tap].flatten(1), dim=1)
        assert float(per_window.min()) >= 0.999, (tap, per_window)
        if precision == "fp32":  # the same arithmetic: equal to rounding
            assert float(per_cell.min()) > 0.99999, (tap, float(per_cell.min()))
        else:  # bfloat16 rounds each product: a few faint cells drift a little more
            assert float(per_cell.mean()) > 0.9999 and float(per_cell.min()) > 0.995, (tap, float(per_cell.min()))
    # a backbone's description (what stores and models record) does not depend on how it runs
    assert other.describe() == vgg.describe()


def test_graphs_are_cached_by_checksum_and_exported_again_when_damaged(vgg):
    pytest.importorskip("onnx")
    path = exported_graph(vgg.module, "vgg16-test", (8,))
    record = path.with_suffix(".sha256")
    assert record.read_text().strip() == file_sha256(path)
    stamp = path.stat().st_mtime_ns
    assert exported_graph(vgg.module, "vgg16-test", (8,)) == path and path.stat().st_mtime_ns == stamp
    with open(path, "ab") as f:  # a damaged cache file
        f.write(b"junk")
    exported_graph(vgg.module, "vgg16-test", (8,))
    assert record.read_text().strip() == file_sha256(path)
    assert not path.read_bytes().endswith(b"junk")
    assert not [p.name for p in path.parent.iterdir() if p.name.startswith(".")]  # no temporary left


def test_runtimes_refuse_what_they_cannot_run(vgg, monkeypatch):
    with pytest.raises(RuntimeUnavailable, match="fp32 only"):
        make_runtime("onnxruntime", "bf16", vgg.module, vgg.device, "vgg16")
    with pytest.raises(RuntimeUnavailable, match="on the CPU"):
        make_runtime("openvino", "fp32", vgg.module, torch.device("cuda"), "vgg16")
    with pytest.raises(RuntimeUnavailable, match="unknown runtime"):
        make_runtime("tensorrt", "fp32", vgg.module, vgg.device, "vgg16")
    with pytest.raises(RuntimeUnavailable, match="unknown precision"):
        make_runtime("torch", "int4", vgg.module, vgg.device, "vgg16")
    monkeypatch.setitem(sys.modules, "openvino", None)  # as if not installed
    with pytest.raises(RuntimeUnavailable, match="pip install openvino"):
        make_runtime("openvino", "fp32", vgg.module, vgg.device, "vgg16")


def test_cli_refuses_a_runtime_it_cannot_run_before_any_work(tmp_path, run_dus):
    m = make_map(tmp_path / "map.tif", 256, 256)
    code, out, err = run_dus(["index", m, "-o", tmp_path / "s.h5", "--window", "100", "--stride", "50",
                              "--runtime", "onnxruntime", "--precision", "bf16", "-q"])
    assert code == 2 and len(err.splitlines()) == 1 and "RuntimeUnavailable" in err
    assert not (tmp_path / "s.h5").exists()
