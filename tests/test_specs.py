"""Backbones as data: every spec's taps match its module, a third backbone indexes and refines
end to end, and a backbone without the refinement's roles is refused naming the role. Store
attributes parse into one checked record; the search's one peak finder stays finite."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import rasterio
import torch
from rasterio.windows import Window

from geotiles.geodesy import geodesic_m, to_lonlat
from localize.backbones import load_backbone
from localize.errors import MissingRole, StoreError, UnknownBackbone
from localize.featurestore import FeatureStore, StoreOptions, build_store
from localize.refine import ReferenceMap, find_peak, parabola_offset
from localize.registry import BACKBONE_SPECS, REFINE_ROLE, backbone_spec


@pytest.mark.parametrize("name", ["efficientnet-lite0", "efficientnet-lite1"])
def test_every_tap_of_a_spec_has_its_stride(name):
    b = load_backbone(name)
    x = torch.randint(0, 255, (1, 3, 224, 224), dtype=torch.uint8)
    maps = b.multi_features(x, tuple(b.taps))
    for tap, t in b.taps.items():
        assert maps[tap].shape[-1] == 224 // t.stride, (name, tap)
    # the head is the library's own last feature map
    with torch.no_grad():
        assert torch.equal(maps["head"], b.module.net.extract_features(b.preprocessing(x)))


def test_vgg16_spec_strides_and_roles(vgg):
    x = torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8)
    maps = vgg.multi_features(x, tuple(vgg.taps))
    assert all(maps[t].shape[-1] == 64 // s.stride for t, s in vgg.taps.items())
    assert vgg.role(REFINE_ROLE) == ("block3_conv3",) and vgg.spec.store_tap == "block4_pool"


def test_a_tap_name_means_one_stride_in_every_backbone():
    """TAP_STRIDE keys strides by tap name alone: two backbones may share a name only with its stride."""
    from localize.registry import TAP_STRIDE

    assert all(s.taps[t].stride == TAP_STRIDE[t] for s in BACKBONE_SPECS.values() for t in s.taps)


def test_unknown_backbone_and_missing_role_are_typed():
    with pytest.raises(UnknownBackbone, match="resnet"):
        backbone_spec("resnet-9000")
    with pytest.raises(MissingRole, match="'refine' role") as exc:
        BACKBONE_SPECS["efficientnet-lite0"].role(REFINE_ROLE)
    assert "vgg16" in str(exc.value) and "efficientnet-lite1" in str(exc.value)


def _query(src, tmp_path, col, row, size=320):
    with rasterio.open(src) as ds:
        prof = ds.profile | {"width": size, "height": size, "transform": ds.window_transform(Window(col, row, size, size))}
        data = ds.read(window=Window(col, row, size, size))
        truth = to_lonlat(ds.crs, *(prof["transform"] @ (size / 2, size / 2)))
    q = tmp_path / f"q{col}-{row}.tif"
    with rasterio.open(q, "w", **{k: v for k, v in prof.items() if k not in ("blockxsize", "blockysize", "tiled")}) as out:
        out.write(data)
    return q, (float(truth[0]), float(truth[1]))


def _index(run_dus, reference, store, backbone, stride):
    code, _, err = run_dus(["index", str(reference), "-o", str(store), "--backbone", backbone, "--window", "300",
                            "--stride", str(stride), "-q"])
    assert code == 0, err
    return store


def test_a_third_backbone_indexes_and_refines_end_to_end(heliopolis, tmp_path, run_dus):
    store = _index(run_dus, heliopolis["reference"], tmp_path / "lite1.h5", "efficientnet-lite1", 30)
    with FeatureStore(store) as st:
        assert st.meta.tap == "head" and st.meta.refine_tap == "reduction_2" and st.reference is not None
        assert st.meta.backbone["backbone"] == "efficientnet-lite1"
    queries = [_query(heliopolis["query"], tmp_path, c, r) for c, r in ((120, 100), (300, 200))]
    out = tmp_path / "p.geojson"
    code, _, err = run_dus(["locate", "--store", str(store), "--backbone", "efficientnet-lite1", "--refine",
                            "--heading", "0", *[str(q) for q, _ in queries], "-o", str(out)])
    assert code == 0, err
    for f, (_, truth) in zip(json.loads(out.read_text())["features"], queries):
        lon, lat = f["geometry"]["coordinates"]
        assert f["properties"]["refined"] and geodesic_m(*truth, lon, lat) < 10


def test_a_backbone_without_the_refine_role_is_refused_in_one_line(heliopolis, tmp_path, run_dus):
    store = _index(run_dus, heliopolis["reference"], tmp_path / "lite0.h5", "efficientnet-lite0", 60)
    with FeatureStore(store) as st:
        assert st.reference is None and st.meta.refine_tap is None  # its stores are as they were
    q, _ = _query(heliopolis["query"], tmp_path, 120, 100)
    out = tmp_path / "p.geojson"
    code, _, err = run_dus(["locate", "--store", str(store), "--backbone", "efficientnet-lite0", "--refine",
                            "--heading", "0", str(q), "-o", str(out)])
    assert code == 2 and "MissingRole" in err and "'refine' role" in err and err.count("\n") == 0, err
    assert not out.exists()
    code, _, err = run_dus(["locate", "--store", str(store), "--backbone", "efficientnet-lite0",
                            "--heading", "0", str(q), "-o", str(out)])
    assert code == 0, err


@pytest.fixture(scope="module")
def small_store(heliopolis, vgg, tmp_path_factory):
    return build_store(heliopolis["reference"], tmp_path_factory.mktemp("meta") / "s.h5", vgg,
                       StoreOptions(window_px=300, stride_px=60)).path


def _with_attrs(src, dst, **attrs):
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as h5:
        for k, v in attrs.items():
            if v is None:
                del h5.attrs[k]
            else:
                h5.attrs[k] = v
    return dst


def test_store_meta_reads_old_names_and_refuses_malformed_attributes(small_store, tmp_path):
    with FeatureStore(small_store) as st:
        meta = st.meta
        assert st.gsd_m == pytest.approx(1.03, abs=0.02) and meta.window_px == 300 and meta.version == 3
    old = _with_attrs(small_store, tmp_path / "old.h5", gsd_m=None, ground_m_per_px=meta.gsd_m)
    with FeatureStore(old) as st:  # stores before the record name the GSD ground_m_per_px
        assert st.meta == meta
    halo = _with_attrs(small_store, tmp_path / "halo.h5", district_window=[5, 6, 100, 80])
    with FeatureStore(halo) as st:  # a store on a halo map reads its own map's window back
        assert st.meta.district_window == (5, 6, 100, 80) and st.meta.to_attrs()["district_window"] == [5, 6, 100, 80]
    for bad in ({"transform": [1.0, 2.0]}, {"backbone": "not json"}, {"window_px": 0}, {"version": 9},
                {"tap": None}, {"stride_px": float("nan")}, {"district_window": [0, 0, 10]},
                {"district_window": [0, 0, 0, 10]}):
        with pytest.raises(StoreError):
            FeatureStore(_with_attrs(small_store, tmp_path / "bad.h5", **bad))


def test_one_peak_finder_stays_finite():
    assert parabola_offset(0.0, 1.0, 0.0) == 0.0
    assert parabola_offset(0.5, 1.0, 0.0) == pytest.approx(-1 / 6)
    assert parabola_offset(0.0, 0.5, 1.0) == 1.0 and parabola_offset(1.0, 0.5, 1.0) == 0.0  # no downward parabola
    assert parabola_offset(-np.inf, 1.0, 0.5) == 0.0 and parabola_offset(np.nan, 1.0, 0.5) == 0.0
    s = np.full((5, 5), -np.inf)
    s[2, 2], s[2, 3] = 1.0, 0.5  # every other neighbour masked
    p = find_peak(s)
    assert (p.i, p.j) == (2, 2) and (p.row, p.col) == (2.0, 2.0)  # a masked neighbour bends nothing
    right = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 2.0], [0.0, 0.0, 0.0]])
    assert find_peak(right).border  # a peak on an open edge: the answer may lie beyond it
    assert not find_peak(right, (True, True, True, False)).border  # that edge is the map's own


def test_a_search_next_to_masked_cells_gives_a_finite_position():
    rng = np.random.default_rng(0)
    cells = rng.normal(size=(8, 30, 30)).astype(np.float32)
    cells /= np.linalg.norm(cells, axis=0, keepdims=True)
    valid = np.ones((30, 30), np.float32)
    valid[:, 12] = 0  # a masked column right beside where the query fits
    ref = ReferenceMap(cells.astype(np.float16), 2.0, valid)
    m = ref.search(torch.from_numpy(cells[:, 13:19, 13:19]), 26.0, 26.0, 12.0)
    assert m is not None and np.isfinite([m.col, m.row]).all()
    assert (m.col, m.row) == pytest.approx((26.0, 26.0), abs=1.0)
