"""Patch datasets in HDF5: round trips against the GeoTIFF, balance, jitter, splits, bad input, PyTorch."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import rasterio
from conftest import leftovers, make_map
from rasterio.windows import Window

from geotiles.augment import Augment
from geotiles.dataset import PatchDataset
from geotiles.errors import InvalidParameter, OutputError, RasterError
from geotiles.patches import write_patches


@pytest.fixture
def maps(tmp_path):
    return [make_map(tmp_path / "alpha.tif", 300, 260, 1), make_map(tmp_path / "beta.tif", 180, 200, 2)]


def test_round_trip_against_geotiff(tmp_path, maps):
    s = write_patches(maps, tmp_path / "p.h5", window=64, stride=40)
    with h5py.File(s.path) as h5, rasterio.open(maps[0]) as a, rasterio.open(maps[1]) as b:
        src = [a, b]
        assert list(h5.attrs["district_names"]) == ["alpha", "beta"]
        assert h5["patches"].chunks == (1, 64, 64, 3) and h5["patches"].compression == "lzf"
        assert tuple(h5.attrs["transforms"][0]) == a.transform.to_gdal()
        for i in range(0, len(h5["label"]), 7):
            ds = src[h5["source"][i]]
            r, c = int(h5["row"][i]), int(h5["col"][i])
            want = ds.read(window=Window(c, r, 64, 64)).transpose(1, 2, 0)
            assert (h5["patches"][i] == want).all()
            x, y = ds.transform @ (c, r)
            assert (h5["x"][i], h5["y"][i]) == pytest.approx((x, y))
            cx, cy = ds.transform @ (c + 32, r + 32)
            assert (h5["cx"][i], h5["cy"][i]) == pytest.approx((cx, cy))
            from pyproj import Transformer

            lon, lat = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(cx, cy)
            assert (h5["lon"][i], h5["lat"][i]) == pytest.approx((lon, lat))
    assert s.per_district == {"alpha": 5 * 6, "beta": 4 * 3}


def test_balance_gives_counts_within_ten_percent(tmp_path):
    m = [make_map(tmp_path / f"d{i}.tif", w, h, i) for i, (w, h) in enumerate([(900, 700), (400, 380), (260, 300)])]
    s = write_patches(m, tmp_path / "p.h5", window=100, balance=60)
    for name, n in s.per_district.items():
        assert abs(n - 60) <= 6, (name, n)
    assert s.stride_px[0] > s.stride_px[1] > s.stride_px[2]  # small districts overlap more


def test_jitter_in_range_and_reproducible(tmp_path, maps):
    a = write_patches(maps, tmp_path / "a.h5", window=64, stride=40, jitter=10, seed=3)
    b = write_patches(maps, tmp_path / "b.h5", window=64, stride=40, jitter=10, seed=3)
    c = write_patches(maps, tmp_path / "c.h5", window=64, stride=40, jitter=10, seed=4)
    with h5py.File(a.path) as ha, h5py.File(b.path) as hb, h5py.File(c.path) as hc:
        assert (ha["row"][:] == hb["row"][:]).all() and (ha["col"][:] == hb["col"][:]).all()
        assert not (ha["row"][:] == hc["row"][:]).all()
        first = ha["source"][:] == 0
        dr = ha["row"][:][first] - np.repeat(np.arange(0, 260 - 64 + 1, 40), 6)
        dc = ha["col"][:][first] - np.tile(np.arange(0, 300 - 64 + 1, 40), 5)
        assert np.abs(dr).max() <= 10 and np.abs(dc).max() <= 10 and np.abs(dr).max() > 0
        assert ha["row"][:].min() >= 0 and (ha["row"][:][first] + 64 <= 260).all()


def test_masked_windows_are_skipped_and_counted(tmp_path):
    m = make_map(tmp_path / "holey.tif", 200, 200, hole=(0, 100, 0, 100))
    s = write_patches([m], tmp_path / "p.h5", window=50, stride=50, max_masked=0.1)
    assert s.skipped_masked == 4 and s.patches == 12


def test_spatial_split_never_overlaps(tmp_path, maps):
    s = write_patches(maps, tmp_path / "p.h5", window=64, stride=16, split=0.45, split_gap=8)
    with h5py.File(s.path) as h5:
        side, row, src = h5["split"][:], h5["row"][:], h5["source"][:]
    assert set(np.unique(side)) == {0, 1} and s.dropped_by_split > 0
    for k in (0, 1):
        tr, va = row[(side == 0) & (src == k)], row[(side == 1) & (src == k)]
        # one band each: every training window ends 8 px before any validation window starts, or after
        assert (tr.max() + 64 + 8 <= va.min()) or (va.max() + 64 + 8 <= tr.min())


def test_resize_keeps_geometry(tmp_path, maps):
    s = write_patches(maps, tmp_path / "p.h5", window=64, stride=64, resize=32)
    with h5py.File(s.path) as h5:
        assert h5["patches"].shape[1:] == (32, 32, 3) and h5.attrs["window_px"] == 64
        assert h5["col"][1] - h5["col"][0] == 64


def test_window_in_metres(tmp_path):
    m = make_map(tmp_path / "utm.tif", 200, 200, crs="EPSG:32636", origin=(330_000.0, 3_330_000.0), res=2.0)
    s = write_patches([m], tmp_path / "p.h5", window_m=100.0, stride_m=50.0)
    assert s.window_px == 50 and s.stride_px == [25]


@pytest.mark.parametrize("case", ["too_big", "stride0", "nogeo", "corrupt", "crs", "exists"])
def test_bad_input(tmp_path, run_dus, maps, case):
    out = tmp_path / "out.h5"
    args = [str(maps[0]), "--window", "64"]
    if case == "too_big":
        args = [str(maps[0]), "--window", "400"]
    elif case == "stride0":
        args += ["--stride", "0"]
    elif case == "nogeo":
        p = tmp_path / "plain.tif"
        with rasterio.open(p, "w", driver="GTiff", width=80, height=80, count=3, dtype="uint8") as ds:
            ds.write(np.zeros((3, 80, 80), np.uint8))
        args = [str(p), "--window", "64"]
    elif case == "corrupt":
        p = tmp_path / "bad.tif"
        p.write_bytes(maps[0].read_bytes()[:2000])
        args = [str(p), "--window", "64"]
    elif case == "crs":
        other = make_map(tmp_path / "utm.tif", 200, 200, crs="EPSG:32636", origin=(330_000.0, 3_330_000.0))
        args = [str(maps[0]), str(other), "--window", "64"]
    elif case == "exists":
        out.write_bytes(b"keep me")
    code, _, err = run_dus(["patches", *args, "-o", str(out)])
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("dus: error:"), err
    assert leftovers(tmp_path) == []
    assert (out.read_bytes() == b"keep me") if case == "exists" else not out.exists()


def test_python_errors(tmp_path, maps):
    with pytest.raises(InvalidParameter):
        write_patches(maps, tmp_path / "p.h5", window=64, stride=-5)
    with pytest.raises(RasterError):
        write_patches([tmp_path / "nope.tif"], tmp_path / "p.h5", window=64)
    (tmp_path / "p.h5").write_bytes(b"x")
    with pytest.raises(OutputError):
        write_patches(maps, tmp_path / "p.h5", window=64)


def test_dataset_with_dataloader_workers(tmp_path, maps):
    import torch
    from torch.utils.data import DataLoader

    s = write_patches(maps, tmp_path / "p.h5", window=64, stride=40, split=0.3)
    ds = PatchDataset(s.path, split="train", transform=Augment(seed=1))
    assert len(ds) == int((h5py.File(s.path)["split"][:] == 0).sum())
    sample = ds[0]
    assert sample["image"].shape == (3, 64, 64) and sample["image"].dtype == torch.uint8
    assert {"label", "x", "y", "lon", "lat", "district"} <= set(sample)
    seen = []
    for batch in DataLoader(ds, batch_size=8, shuffle=True, num_workers=2):
        assert batch["image"].shape[1:] == (3, 64, 64)
        seen += batch["index"].tolist()
    assert sorted(seen) == list(range(len(ds)))
    # augmentation is reproducible per (seed, epoch, index), whatever the worker
    again = PatchDataset(s.path, split="train", transform=Augment(seed=1))
    assert torch.equal(again[3]["image"], ds[3]["image"])


def test_augment_rotation_reflects_border():
    img = np.full((64, 64, 3), 200, np.uint8)
    img[:, :32] = 50
    aug = Augment(degrees=(10, 10), hflip=0, vflip=0)
    out = aug.apply(img, np.random.default_rng(0))
    assert out.min() >= 50  # no black corners
    assert not (out == img).all()
    flipped = Augment(degrees=(0, 0), hflip=1, vflip=0).apply(img, np.random.default_rng(0))
    assert (flipped == img[:, ::-1]).all()
