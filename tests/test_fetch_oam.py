"""dus fetch over real OpenAerialMap tile pyramids (../shared/data/oam), served over loopback HTTP."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import rasterio
from conftest import gdal_tms_xml, pyramid_bbox

from geotiles import fetch
from geotiles.downloader import DownloadOptions
from geotiles.sources import directory_source


@pytest.mark.parametrize("area", ["kampala", "virac"])
def test_zoom21_downsampled_matches_zoom19(tmp_path, serve, shared_data, area):
    root = shared_data / "oam" / area
    srv = serve(directory_source(root))
    bbox, tiles19 = pyramid_bbox(root, 19)
    o = DownloadOptions(cache_dir=tmp_path / "cache", workers=8)
    s19 = fetch(srv.template(ext="png"), tmp_path / "z19.tif", bbox=bbox, zoom=19, options=o)
    s21 = fetch(srv.template(ext="png"), tmp_path / "z21.tif", bbox=bbox, zoom=21, options=o)
    assert s19.tiles_fetched == len(tiles19)
    assert s21.tiles_fetched == 16 * len(tiles19)
    # the gap between the two blocks of tiles is reported and masked
    assert s19.tiles_missing == s19.tiles_requested - len(tiles19) > 0
    # some real tiles are PNGs with transparent edges: those pixels are masked too
    assert s19.masked_pixels >= s19.tiles_missing * 256 * 256
    with rasterio.open(s19.path) as a, rasterio.open(s21.path) as b:
        assert b.transform.a * 4 == pytest.approx(a.transform.a, rel=1e-12)
        assert (b.transform.c, b.transform.f) == pytest.approx((a.transform.c, a.transform.f), abs=1e-6)
        assert (b.width, b.height) == (4 * a.width, 4 * a.height)
        lo = a.read().transpose(1, 2, 0).astype(np.float32)
        hi = b.read().transpose(1, 2, 0).astype(np.float32)
        down = cv2.resize(hi, (a.width, a.height), interpolation=cv2.INTER_AREA)
        valid = (a.read_masks(1) > 0) & (cv2.resize(b.read_masks(1), (a.width, a.height), interpolation=cv2.INTER_NEAREST) > 0)
    assert 0.9 * len(tiles19) * 256 * 256 < valid.sum() <= len(tiles19) * 256 * 256
    diff = np.abs(lo - down)[valid]
    assert diff.mean() < 12, diff.mean()  # JPEG at two zooms, resampled differently by the provider
    # a one-pixel misregistration would cost far more on real imagery
    shifted = np.abs(lo[:, 1:] - down[:, :-1])[valid[:, 1:] & valid[:, :-1]]
    assert diff.mean() < shifted.mean()


def test_gdal_wms_driver_on_real_jpeg_tiles(tmp_path, serve, shared_data):
    root = shared_data / "oam" / "kampala"
    srv = serve(directory_source(root))
    bbox, _ = pyramid_bbox(root, 20)
    s = fetch(srv.template(ext="png"), tmp_path / "m.tif", bbox=bbox, zoom=20,
              options=DownloadOptions(cache_dir=tmp_path / "cache"))
    xml = tmp_path / "tms.xml"
    xml.write_text(gdal_tms_xml(f"http://127.0.0.1:{srv.port}/${{z}}/${{x}}/${{y}}.png", 20))
    from rasterio.windows import from_bounds

    with rasterio.open(s.path) as ours, rasterio.open(xml) as gdal:
        win = from_bounds(*ours.bounds, transform=gdal.transform).round_offsets().round_lengths()
        assert gdal.window_transform(win).almost_equals(ours.transform, precision=1e-6)
        theirs = gdal.read(window=win, indexes=[1, 2, 3]).astype(int)
        mine = ours.read().astype(int)
        valid = ours.read_masks(1) > 0
    # the same JPEG bytes decoded by two libjpeg builds (IDCT and chroma upsampling differ)
    d = np.abs(theirs - mine)[:, valid]
    assert d.mean() < 1.0 and (d <= 4).mean() > 0.99, (d.mean(), (d <= 4).mean())
