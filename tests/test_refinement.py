"""Refinement from stored block3 cells, any heading, GSD errors, camera readings, the evaluation protocol."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest
import torch
from rasterio.windows import Window
from torch.nn import functional as F

from geotiles.geodesy import geodesic_m
from geotiles.maps import DistrictMap
from localize.errors import QueryError
from localize.evaluation import Protocol, query_windows
from localize.featurestore import FeatureStore, StoreOptions, build_store
from localize.locate import Locator
from localize.queries import (
    CameraReading,
    fov_from_focal_35mm,
    image_metadata,
    read_camera_table,
    read_query,
)
from localize.refine import ReferenceMap, correlate, fine_search, fine_tap
from localize.views import search_poses, to_network


@pytest.fixture(scope="module")
def store300(heliopolis, vgg, tmp_path_factory):
    """A store of 300 px windows: wide queries (sqrt(2) windows, turned) fit the 768 px maps."""
    return build_store(heliopolis["reference"], tmp_path_factory.mktemp("s300") / "s.h5", vgg,
                       StoreOptions(window_px=300, stride_px=30)).path


def test_fft_correlation_equals_convolution():
    g = torch.Generator().manual_seed(0)
    region, query = torch.randn(16, 40, 37, generator=g), torch.randn(16, 25, 25, generator=g)
    want = F.conv2d(region[None], query[None])[0, 0].numpy()
    got = correlate(region, query)
    assert got.shape == want.shape == (16, 13)
    assert np.allclose(got, want, atol=1e-3 * np.abs(want).max())


def test_search_finds_the_offset_and_refuses_a_peak_on_its_edge():
    rng = np.random.default_rng(0)
    # smooth random features, like real ones: the surface rises towards the true offset
    cells = np.stack([cv2.GaussianBlur(rng.normal(size=(60, 60)).astype(np.float32), (0, 0), 4) for _ in range(8)])
    cells /= np.linalg.norm(cells, axis=0, keepdims=True)
    ref = ReferenceMap(cells.astype(np.float16), cell_px=2.0)
    q = torch.from_numpy(cells[:, 20:36, 25:41].copy())  # the window at cell (20, 25): map px (50, 40)
    m = ref.search(q, col=50 + 6, row=40 - 4, margin_px=10)  # the candidate is 3 and 2 cells off
    assert not m.border and (m.col, m.row) == pytest.approx((50, 40), abs=0.3) and m.peak > 0.99
    assert m.margin > 0.1  # no rival comes close
    far = ref.search(q, col=50 + 20, row=40, margin_px=10)  # the place lies beyond the search
    assert far.border
    masked = ReferenceMap(cells.astype(np.float16), 2.0, valid=np.where(np.arange(60)[None] < 30, 0.0, 1.0)
                          * np.ones((60, 1)))
    m = masked.search(q, col=50, row=40, margin_px=10)  # the true window lies on masked cells
    assert m is None or m.col >= 60 - 1e-6


def test_store_keeps_refinement_cells(store300, heliopolis):
    with h5py.File(store300) as h5:
        assert h5.attrs["version"] == 3 and h5.attrs["refine_tap"] == "block3_conv3"
        cells, valid = h5["refine/cells"], h5["refine/valid"]
        assert cells.dtype == np.float16 and cells.shape[0] == 64 and valid.shape == cells.shape[1:]
        assert (valid[:] == 255).all()  # the synthetic map has no masked pixels
        norms = np.linalg.norm(cells[:, :5, :5].astype(np.float32), axis=0)
        assert np.allclose(norms, 1, atol=2e-2)
    with FeatureStore(store300) as st:
        assert st.reference.cell_px == pytest.approx(300 / 224 * 4)


def test_poses():
    assert [p.heading_deg for p in search_poses(10.0)] == [10.0]
    tol = search_poses(350.0, 15.0)
    assert [round(p.heading_deg, 1) for p in tol] == [335.0, 342.5, 350.0, 357.5, 5.0]
    assert len(search_poses(None)) == 36 and len(search_poses(0.0, 0.0, 0.1)) == 5
    for bad in ({"heading_deg": float("nan")}, {"heading_deg": 0.0, "heading_tolerance_deg": 200.0},
                {"heading_deg": 0.0, "scale_tolerance": 0.5}):
        with pytest.raises(Exception) as exc:
            search_poses(**bad)
        assert type(exc.value).__name__ == "QueryError"


@pytest.mark.parametrize("rotate, tolerance, scale", [("known", 0.0, 0.0), ("tolerance", 15.0, 0.0),
                                                     ("unknown", 0.0, 0.0), ("none", 0.0, 0.08)])
def test_any_heading_and_a_wrong_gsd_are_recovered(store300, heliopolis, vgg, rotate, tolerance, scale):
    protocol = Protocol(rotate=rotate, heading_tolerance_deg=tolerance or 15.0, scale_error=scale)
    with FeatureStore(store300) as st, Locator([st], vgg, refine=True) as loc:
        # the whole circle is 36 poses per query: one query there, two elsewhere
        for pq in query_windows(heliopolis["query"], 300, 1 if rotate == "unknown" else 2, seed=3, protocol=protocol):
            q = pq.image
            assert q.rgb.shape[0] == int(np.ceil(300 * 2 ** 0.5))  # wide enough to turn
            best = loc.locate(q.rgb, pq.told_gsd_m, pq.told_heading_deg, heading_tolerance_deg=pq.heading_tolerance_deg,
                              scale_tolerance=pq.scale_tolerance)[0]
            tlon, tlat = q.centre_lonlat()
            assert best.refined and geodesic_m(tlon, tlat, best.lon, best.lat) < 10
            assert abs((best.heading_deg - pq.true_heading_deg + 180) % 360 - 180) < 4
            assert best.scale == pytest.approx(q.gsd_m / pq.told_gsd_m, abs=0.03)
            assert 0 < best.confidence < 1


def test_the_fine_stage_at_twice_the_scale_reads_block3(store300, heliopolis, vgg):
    assert (fine_tap(1.0), fine_tap(1.5), fine_tap(2.0), fine_tap(4.0)) == \
        ("block2_conv2", "block2_conv2", "block3_conv3", "block3_conv3")
    for bad in (0.5, 4.5, float("nan")):
        with pytest.raises(QueryError):
            fine_tap(bad)
    with FeatureStore(store300) as st, DistrictMap(heliopolis["reference"]) as ref:
        with pytest.raises(QueryError):
            Locator([st], vgg, refine=True, fine_scale=0.9)
        rgb, _ = ref.read(Window(300, 100, 300, 300))  # a window of the map itself, as a query
        image = np.ascontiguousarray(rgb.transpose(1, 2, 0))
        for k in (1, 2):
            tap = fine_tap(k)
            view = to_network(image, st.gsd_m, st, 0.0, size=st.grid.input_px * k)
            q = vgg.features(torch.from_numpy(np.ascontiguousarray(view.transpose(2, 0, 1)))[None], tap)[0]
            q = q / q.norm(dim=0, keepdim=True).clamp_min(1e-6)
            # started 3 px off on each axis, it comes back to the window's own place
            m = fine_search(vgg, ref, q, 303.0, 97.0, st.grid.scale * k, 10.0, tap)
            assert not m.border and (m.col, m.row) == pytest.approx((300, 100), abs=0.5) and m.peak > 0.9
        q = next(query_windows(heliopolis["query"], 300, 1, seed=2)).image
        with Locator([st], vgg, refine=True, fine_scale=2.0) as loc:
            c = loc.locate(q.rgb, q.gsd_m, 0.0)[0]
        assert c.refined and geodesic_m(*q.centre_lonlat(), c.lon, c.lat) < 8


def test_confidence_separates_right_from_wrong(store300, heliopolis, vgg):
    with FeatureStore(store300) as st, Locator([st], vgg, refine=True) as loc:
        q = next(query_windows(heliopolis["query"], 300, 1, seed=1)).image
        right = loc.locate(q.rgb, q.gsd_m, 0.0)[0]
        noise = np.random.default_rng(0).integers(0, 255, q.rgb.shape, dtype=np.uint8)
        wrong = loc.locate(noise, q.gsd_m, 0.0)[0]
        assert right.confidence > 0.5 and (not wrong.refined or wrong.confidence < right.confidence / 2)


def jpeg_with_camera(path, rgb, yaw=None, rel_alt=None, f35=None):
    """A JPEG carrying DJI-style XMP (yaw, relative altitude) and EXIF (35 mm focal length)."""
    from PIL import Image

    img = Image.fromarray(rgb)
    exif = Image.Exif()
    if f35:
        exif.get_ifd(0x8769)[0xA405] = f35
    img.save(path, format="JPEG", quality=95, exif=exif)
    if yaw is not None or rel_alt is not None:
        attrs = (f' drone-dji:GimbalYawDegree="{yaw:+.1f}"' if yaw is not None else "") + \
                (f' drone-dji:RelativeAltitude="{rel_alt:+.2f}"' if rel_alt is not None else "")
        xmp = (b"http://ns.adobe.com/xap/1.0/\x00" + f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf='
               f'"http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description xmlns:drone-dji="http://www.dji.com/'
               f'drone-dji/1.0/"{attrs}/></rdf:RDF></x:xmpmeta>'.encode())
        data = path.read_bytes()
        seg = b"\xff\xe1" + (len(xmp) + 2).to_bytes(2, "big") + xmp
        path.write_bytes(data[:2] + seg + data[2:])
    return path


def test_image_metadata_and_camera_table(tmp_path):
    rgb = np.full((300, 400, 3), 120, np.uint8)
    p = jpeg_with_camera(tmp_path / "dji.jpg", rgb, yaw=-30.0, rel_alt=120.5, f35=24)
    m = image_metadata(p)
    assert m.heading_deg == pytest.approx(330.0) and m.altitude_m == pytest.approx(120.5)
    assert m.fov_deg == pytest.approx(fov_from_focal_35mm(24, 400, 300)) and 70 < m.fov_deg < 75
    q = read_query(p, m)
    assert q.heading_deg == pytest.approx(330) and q.gsd_m == pytest.approx(2 * 120.5 * np.tan(np.radians(m.fov_deg) / 2) / 400)
    assert image_metadata(jpeg_with_camera(tmp_path / "plain.jpg", rgb)) == CameraReading()
    (tmp_path / "cams.csv").write_text("image,heading,altitude,gsd\ndji.jpg,12,,0.5\nplain.jpg,,100,\n")
    table = read_camera_table(tmp_path / "cams.csv")
    assert table[tmp_path / "dji.jpg"] == CameraReading(heading_deg=12.0, gsd_m=0.5)
    merged = m.merged(table[tmp_path / "dji.jpg"]).merged(CameraReading(gsd_m=0.7))
    assert merged == CameraReading(heading_deg=12.0, altitude_m=120.5, fov_deg=m.fov_deg, gsd_m=0.7)
    (tmp_path / "bad.csv").write_text("image,heading\ndji.jpg,north\n")
    with pytest.raises(Exception, match="line 2"):
        read_camera_table(tmp_path / "bad.csv")


def test_cli_locate_with_a_camera_table_and_metadata(store300, heliopolis, tmp_path, run_dus):
    wrote = []
    for k, pq in enumerate(query_windows(heliopolis["query"], 300, 2, seed=4, protocol=Protocol(rotate="known"))):
        q = pq.image
        p = jpeg_with_camera(tmp_path / f"q{k}.jpg", q.rgb, yaw=pq.true_heading_deg if k == 0 else None)
        wrote.append((p, q, pq))
    gsd = wrote[0][1].gsd_m
    # image 0 says its heading in XMP; image 1's heading and both GSDs come from the table
    (tmp_path / "cams.csv").write_text(f"image,heading,gsd\nq0.jpg,,{gsd}\nq1.jpg,{wrote[1][2].true_heading_deg},{gsd}\n")
    out = tmp_path / "p.geojson"
    code, stdout, err = run_dus(["locate", "--store", store300, "--cameras", tmp_path / "cams.csv", "--refine",
                                 "-o", out])
    assert code == 0, err
    feats = json.loads(out.read_text())["features"]
    assert len(feats) == 2 and len(stdout.strip().splitlines()) == 2
    for f, (_, q, pq) in zip(feats, wrote):
        lon, lat = f["geometry"]["coordinates"]
        p = f["properties"]
        assert geodesic_m(*q.centre_lonlat(), lon, lat) < 10
        assert p["told_heading_deg"] == pytest.approx(pq.true_heading_deg, abs=0.1)
        assert {"confidence", "heading_deg", "scale", "gsd_estimate_m", "support"} <= set(p)
    # without the metadata and the table, nothing says the GSD
    code, _, err = run_dus(["locate", "--store", store300, wrote[0][0], "--no-metadata", "-o", tmp_path / "x.geojson"])
    assert code == 2 and "gsd" in err and err.count("\n") == 0


@pytest.mark.parametrize("args, needle", [
    (["--heading-tolerance", "200"], "200"), (["--scale-tolerance", "0.5"], "0.5"), (["--heading", "north"], "north"),
    (["--heading", "nan"], "heading"), (["--heading", "inf"], "heading"), (["--fine-scale", "0.5"], "0.5"),
    (["--fine-scale", "8", "--refine"], "8")])
def test_cli_bad_pose_input(store300, tmp_path, run_dus, args, needle):
    png = tmp_path / "q.png"
    cv2.imwrite(str(png), np.zeros((400, 400, 3), np.uint8))
    out = tmp_path / "p.geojson"
    code, _, err = run_dus(["locate", "--store", store300, png, "--gsd", "1.0", *args, "-o", out])
    assert code == 2 and needle in err and err.count("\n") == 0 and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("args", [["--scale-error", "0.7"], ["--rotate", "sideways"],
                                  ["--heading-tolerance", "-1"], ["--fine-scale", "0"]])
def test_cli_bad_protocol_input(store300, heliopolis, tmp_path, run_dus, args):
    code, _, err = run_dus(["evaluate-retrieval", "--store", store300, "--query-map", heliopolis["query"],
                            *args, "--out-dir", tmp_path / "ev"])
    assert code == 2 and err.count("\n") == 0 and not (tmp_path / "ev").exists(), err


def test_cli_evaluate_retrieval_turned_queries(store300, heliopolis, tmp_path, run_dus):
    ev = tmp_path / "ev"
    code, out, err = run_dus(["evaluate-retrieval", "--store", store300, "--query-map", heliopolis["query"],
                              "--per-district", "3", "--rotate", "tolerance", "--scale-error", "0.05", "--seed", "2",
                              "--out-dir", ev, "-q"])
    assert code == 0, err
    res = json.loads((ev / "retrieval.json").read_text())
    assert res["protocol"] == {"rotate": "tolerance", "heading_tolerance_deg": 15.0, "scale_error": 0.05}
    q = res["queries"]
    assert len(q) == 3 and all(x["error_m"] < 15 and x["heading_error_deg"] < 5 for x in q)
    assert res["all"]["refined"]["recall_10m"] >= 2 / 3
    rows = res["all"]["by_confidence"]
    assert rows[0]["threshold"] == 0 and rows[0]["kept"] == 1 and rows[0]["precision"] == 1.0
    assert (ev / "retrieval.png").stat().st_size > 1000 and "precision" in (ev / "retrieval.md").read_text()


def test_pose_pruning_keeps_the_true_heading_for_the_network(store300, heliopolis, vgg):
    protocol = Protocol(rotate="unknown")
    with FeatureStore(store300) as st, Locator([st], vgg, refine=True) as loc, \
            Locator([st], vgg, refine=True, prune_keep=None) as every:
        for pq in query_windows(heliopolis["query"], 300, 3, seed=5, protocol=protocol):
            poses = search_poses(None)
            s = loc.search(st, pq.image.rgb, pq.told_gsd_m, poses)
            kept, tried = s.prune()
            assert tried == 36 and kept < 24 and len(s.poses) == kept and len(s._structure) == kept
            off = min(abs((p.heading_deg - pq.true_heading_deg + 180) % 360 - 180) for p in s.poses)
            assert off <= 5.0  # the pose nearest the true heading (10 degree steps) is among those kept
            # no orientation field to rank by (refinement off), or pruning off: every pose goes on
            assert every.search(st, pq.image.rgb, pq.told_gsd_m, poses).prune() == (36, 36)
    with FeatureStore(store300) as st, Locator([st], vgg) as plain:
        assert plain.search(st, pq.image.rgb, pq.told_gsd_m, search_poses(None)).prune() == (36, 36)
