"""dus fetch against real HTTP tile servers on 127.0.0.1 serving generated tiles."""

from __future__ import annotations

import json
import time
from pathlib import Path

import mercantile
import numpy as np
import pytest
import rasterio
from conftest import RecordingSource, gdal_tms_xml, leftovers
from shapely.geometry import box as shapely_box
from shapely.geometry import mapping

from geotiles import fetch
from geotiles.downloader import DownloadOptions
from geotiles.imaging import encode_jpeg, encode_png
from geotiles.server import Reply
from geotiles.sources import expected_pattern, pattern_rgb
from geotiles.tilemath import LngLatBbox, tile_range

BBOX = (31.30, 30.04, 31.33, 30.06)  # about 2.9 x 2.2 km in Cairo
ZOOM = 15


def opts(tmp_path: Path, **kw) -> DownloadOptions:
    return DownloadOptions(cache_dir=tmp_path / "cache", workers=4, backoff=0.05, **kw)


def test_georeferencing_is_exact(tmp_path, serve):
    src = RecordingSource()
    srv = serve(src)
    s = fetch(srv.template(), tmp_path / "m.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        assert ds.crs.to_epsg() == 3857
        assert ds.profile["tiled"] and ds.profile["compress"] == "deflate"
        data = ds.read()
        assert (data == expected_pattern(ds.transform, ds.width, ds.height, ZOOM)).all()
        assert (ds.read_masks(1) == 255).all()
    tr = tile_range(LngLatBbox(*BBOX), ZOOM)
    assert s.tiles_requested == tr.count == s.tiles_fetched == len(src.requests)


def test_crop_keeps_exact_pixels_and_covers_bbox(tmp_path, serve):
    srv = serve(RecordingSource())
    s = fetch(srv.template(), tmp_path / "c.tif", bbox=BBOX, zoom=ZOOM, crop=True, options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        assert (ds.read() == expected_pattern(ds.transform, ds.width, ds.height, ZOOM)).all()
        left, bottom = mercantile.xy(BBOX[0], BBOX[1])
        right, top = mercantile.xy(BBOX[2], BBOX[3])
        b, res = ds.bounds, ds.transform.a
        assert b.left <= left < b.left + res and b.right - res < right <= b.right
        assert b.top - res < top <= b.top and b.bottom <= bottom < b.bottom + res
        assert ds.width < 256 * tile_range(LngLatBbox(*BBOX), ZOOM).width


@pytest.mark.parametrize("scheme", ["tms", "quadkey"])
def test_tms_and_quadkey_templates_give_the_same_map(tmp_path, serve, scheme):
    srv = serve(RecordingSource())
    a = fetch(srv.template("xyz"), tmp_path / "a.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    b = fetch(srv.template(scheme), tmp_path / "b.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    with rasterio.open(a.path) as da, rasterio.open(b.path) as db:
        assert da.transform == db.transform
        assert (da.read() == db.read()).all()


def test_missing_tiles_are_masked_and_counted(tmp_path, serve):
    tiles = tile_range(LngLatBbox(*BBOX), ZOOM).tiles()
    src = RecordingSource(missing=tiles[:2], empty=tiles[2:3], no_content=tiles[3:4])
    srv = serve(src)
    s = fetch(srv.template(), tmp_path / "m.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    assert s.tiles_missing == 4 and s.tiles_fetched == len(tiles) - 4
    assert s.masked_pixels == 4 * 256 * 256
    assert "4 missing" in s.line()
    with rasterio.open(s.path) as ds:
        mask = ds.read_masks(1)
        assert (mask[:256, :256] == 0).all()  # the first tile: masked, not a silent black square
        assert (mask == 0).sum() == 4 * 256 * 256


def test_jpeg_at_png_url_is_sniffed(tmp_path, serve):
    srv = serve(lambda t: encode_jpeg(pattern_rgb(t), 95))
    s = fetch(srv.template(ext="png"), tmp_path / "j.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        diff = np.abs(ds.read().astype(int) - expected_pattern(ds.transform, ds.width, ds.height, ZOOM))
    assert s.tiles_fetched == s.tiles_requested
    assert np.median(diff) <= 3


def test_cache_makes_rerun_free_and_resumes_after_interrupt(tmp_path, serve):
    src = RecordingSource()
    srv = serve(src)
    small = (31.30, 30.04, 31.31, 30.05)
    first = fetch(srv.template(), tmp_path / "part.tif", bbox=small, zoom=ZOOM, options=opts(tmp_path))
    n_first = len(src.requests)
    full = fetch(srv.template(), tmp_path / "full.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    assert full.tiles_cached == first.tiles_requested
    assert len(src.requests) - n_first == full.tiles_requested - first.tiles_requested
    again = fetch(srv.template(), tmp_path / "again.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    assert again.tiles_cached == again.tiles_requested and len(src.requests) == full.tiles_requested


def test_truncated_body_is_never_cached(tmp_path, serve):
    good = lambda t: encode_png(pattern_rgb(t))  # noqa: E731
    srv = serve(lambda t: good(t)[:300])
    s = fetch(srv.template(), tmp_path / "t.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path, retries=1),
              max_missing=1.0)
    assert s.tiles_failed == s.tiles_requested and s.errors
    assert not list((tmp_path / "cache").rglob("*.tile"))
    srv2 = serve(good)
    s2 = fetch(srv2.template(), tmp_path / "t2.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    assert s2.tiles_fetched == s2.tiles_requested


def test_retry_after_is_honoured_on_429_and_503(tmp_path, serve):
    seen: dict = {}

    def flaky(tile):
        n = seen.get(tile, 0)
        seen[tile] = n + 1
        if n == 0:
            return Reply(429, b"slow down", {"Retry-After": "1"})
        if n == 1:
            return Reply(503, b"busy")
        return encode_png(pattern_rgb(tile))

    srv = serve(flaky)
    t0 = time.monotonic()
    s = fetch(srv.template(), tmp_path / "r.tif", bbox=(31.30, 30.04, 31.305, 30.045), zoom=ZOOM,
              options=opts(tmp_path))
    assert time.monotonic() - t0 >= 1.0
    assert s.tiles_fetched == s.tiles_requested and all(v == 3 for v in seen.values())


def test_rate_limit_and_user_agent(tmp_path, serve):
    agents = []
    srv = serve(RecordingSource())
    import geotiles.server as server_mod

    orig = server_mod._Handler.do_GET

    def recording(self):
        agents.append(self.headers.get("User-Agent"))
        orig(self)

    server_mod._Handler.do_GET = recording
    try:
        t0 = time.monotonic()
        s = fetch(srv.template(), tmp_path / "u.tif", bbox=BBOX, zoom=ZOOM,
                  options=opts(tmp_path, rate=40.0, user_agent="dus-test/1"))
        elapsed = time.monotonic() - t0
    finally:
        server_mod._Handler.do_GET = orig
    assert elapsed >= (s.tiles_requested - 1) / 40.0
    assert agents and set(agents) == {"dus-test/1"}


def test_default_user_agent_names_the_project():
    from geotiles.downloader import DEFAULT_USER_AGENT

    assert DEFAULT_USER_AGENT.startswith("deep-urban-signatures/")


def test_geojson_area_masks_outside_pixels(tmp_path, serve):
    srv = serve(RecordingSource())
    poly = shapely_box(31.305, 30.045, 31.32, 30.055)
    gj = tmp_path / "area.geojson"
    gj.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": mapping(poly)}))
    s = fetch(srv.template(), tmp_path / "g.tif", area=gj, zoom=ZOOM, options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        mask = ds.read_masks(1)
        from rasterio.warp import transform as warp

        inside = warp("EPSG:4326", ds.crs, [31.312], [30.05])
        outside = warp("EPSG:4326", ds.crs, [31.3062], [30.0565])
        r, c = ds.index(inside[0][0], inside[1][0])
        assert mask[r, c] == 255
        r, c = ds.index(outside[0][0], outside[1][0])
        assert mask[r, c] == 0
    assert s.masked_pixels > 0


def test_reproject_to_utm_in_true_metres(tmp_path, serve):
    srv = serve(RecordingSource())
    s = fetch(srv.template(), tmp_path / "u.tif", bbox=BBOX, gsd_m=5.0, crs="EPSG:32636", options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        assert ds.crs.to_epsg() == 32636
        assert ds.res == pytest.approx((5.0, 5.0))
        assert s.zoom == 15  # 4.13 m/px on the ground at 30 N is the coarsest zoom finer than 5 m
        m = ds.dataset_mask()
        assert m.mean() > 0.5 * 255
        from rasterio.warp import transform_bounds

        w, so, e, n = transform_bounds(ds.crs, "EPSG:4326", *ds.bounds)
        assert w <= BBOX[0] and e >= BBOX[2] and so <= BBOX[1] and n >= BBOX[3]


def test_cog_has_overviews(tmp_path, serve):
    srv = serve(RecordingSource())
    s = fetch(srv.template(), tmp_path / "c.tif", bbox=BBOX, zoom=16, cog=True, options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert ds.overviews(1)
        assert (ds.read() == expected_pattern(ds.transform, ds.width, ds.height, 16)).all()
    assert leftovers(tmp_path) == []


def test_gdal_wms_driver_reads_the_same(tmp_path, serve):
    srv = serve(RecordingSource())
    s = fetch(srv.template(), tmp_path / "m.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
    xml = tmp_path / "tms.xml"
    xml.write_text(gdal_tms_xml(f"http://127.0.0.1:{srv.port}/${{z}}/${{x}}/${{y}}.png", ZOOM))
    from rasterio.windows import from_bounds

    with rasterio.open(s.path) as ours, rasterio.open(xml) as gdal:
        win = from_bounds(*ours.bounds, transform=gdal.transform)
        assert win.col_off == pytest.approx(round(win.col_off), abs=1e-6)
        assert gdal.window_transform(win).almost_equals(ours.transform, precision=1e-6)
        theirs = gdal.read(window=win.round_offsets().round_lengths(), indexes=[1, 2, 3])
        assert (theirs == ours.read()).all()


# -- bad input: one line, exit code 2, nothing left behind ----------------------

@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--bbox", "31.4", "30.0", "31.3", "30.1", "-z", "15"], "inverted"),
        (["--bbox", "31.3", "30.0", "31.3", "30.1", "-z", "15"], "inverted or empty"),
        (["--bbox", "31.3", "30.0", "31.4", "86", "-z", "15"], "85.0511"),
        (["--bbox", "31.3", "30.0", "31.4", "30.1", "-z", "24"], "zoom"),
        (["--bbox", "31.3", "30.0", "31.4", "30.1", "-z", "15", "--max-tiles", "5"], "tiles asked for"),
    ],
)
def test_bad_area_and_zoom(tmp_path, run_dus, serve, extra, needle):
    srv = serve(RecordingSource())
    out = tmp_path / "o.tif"
    code, _, err = run_dus(["fetch", "-q", "-p", srv.template(), *extra, "-o", str(out)])
    assert code == 2 and needle in err and len(err.splitlines()) == 1
    assert not out.exists() and leftovers(tmp_path) == []


@pytest.mark.parametrize(
    "provider, needle",
    [
        ("http://127.0.0.1:9/tiles/static.png", "must hold"),
        ("nosuchpreset", "unknown provider"),
        ("http://127.0.0.1:9/{z}/{x}/{y}.png", "cannot reach"),
    ],
)
def test_bad_providers(tmp_path, run_dus, provider, needle):
    out = tmp_path / "o.tif"
    code, _, err = run_dus(["fetch", "-q", "-p", provider, "--bbox", *map(str, BBOX), "-z", "13",
                                 "--retries", "1", "-o", str(out)])
    assert code == 2 and needle in err and len(err.splitlines()) == 1
    assert not out.exists() and leftovers(tmp_path) == []


def test_output_in_missing_folder(tmp_path, run_dus, serve):
    srv = serve(RecordingSource())
    code, _, err = run_dus(["fetch", "-p", srv.template(), "--bbox", *map(str, BBOX), "-z", "13",
                                 "-o", str(tmp_path / "nope" / "o.tif")])
    assert code == 2 and "does not exist" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "nope").exists()


def test_cli_summary_line(tmp_path, run_dus, serve):
    srv = serve(RecordingSource())
    out = tmp_path / "o.tif"
    code, stdout, _ = run_dus(["fetch", "-q", "-p", srv.template(), "--bbox", *map(str, BBOX), "--resolution", "5",
                               "-o", str(out)])
    assert code == 0
    lines = stdout.strip().splitlines()
    assert len(lines) == 1 and "zoom 15" in lines[0] and "fetched" in lines[0]
    assert out.exists()


def test_compression_choices(tmp_path, serve):
    from geotiles.errors import InvalidParameter

    srv = serve(RecordingSource(missing=tile_range(LngLatBbox(*BBOX), ZOOM).tiles()[:1]))
    with pytest.raises(InvalidParameter):
        fetch(srv.template(), tmp_path / "x.tif", bbox=BBOX, zoom=ZOOM, compress="lzma", options=opts(tmp_path))
    assert not (tmp_path / "x.tif").exists() and leftovers(tmp_path) == []
    s = fetch(srv.template(), tmp_path / "j.tif", bbox=BBOX, zoom=ZOOM, compress="jpeg", options=opts(tmp_path))
    with rasterio.open(s.path) as ds:
        assert ds.profile["compress"] == "jpeg"
        assert (ds.read_masks(1)[:256, :256] == 0).all() and (ds.read_masks(1) > 0).sum() > 0


def _tiff_blocks(path: Path) -> list[tuple[list[int], list[int]]]:
    """Each IFD's (TileOffsets, TileByteCounts) of a little-endian classic TIFF."""
    import struct

    data = path.read_bytes()
    assert data[:4] == b"II*\x00"
    out, ifd = [], struct.unpack("<I", data[4:8])[0]
    while ifd:
        n = struct.unpack("<H", data[ifd:ifd + 2])[0]
        tags = {}
        for i in range(n):
            entry = data[ifd + 2 + 12 * i:ifd + 14 + 12 * i]
            tag, kind, count = struct.unpack("<HHI", entry[:8])
            if tag in (324, 325):  # TileOffsets, TileByteCounts: SHORT or LONG, inline when they fit
                fmt = f"<{count}{'H' if kind == 3 else 'I'}"
                size = struct.calcsize(fmt)
                at = struct.unpack("<I", entry[8:])[0]
                tags[tag] = list(struct.unpack(fmt, entry[8:8 + size] if size <= 4 else data[at:at + size]))
        out.append((tags[324], tags[325]))
        ifd = struct.unpack("<I", data[ifd + 2 + 12 * n:ifd + 6 + 12 * n])[0]
    return out


def test_a_map_is_written_once_block_by_block(tmp_path, serve):
    """A cropped map with an area's mask (tiles offset from the map's blocks): every block is
    written once, the pixels' in order, so the file holds nothing but its blocks (a block written
    in parts was written again at the file's end: half a district map was dead space)."""
    srv = serve(RecordingSource())
    area = tmp_path / "area.geojson"
    area.write_text(json.dumps({"type": "Feature", "properties": {},
                                "geometry": mapping(shapely_box(31.302, 30.042, 31.328, 30.058))}))
    path = Path(fetch(srv.template(), tmp_path / "m.tif", area=area, zoom=ZOOM, crop=True, options=opts(tmp_path)).path)
    with rasterio.open(path) as ds:
        assert ds.width % 256 and ds.transform.c != mercantile.xy_bounds(
            tile_range(LngLatBbox(31.302, 30.042, 31.328, 30.058), ZOOM).tiles()[0]).left  # offset from the tiles
        assert (ds.read_masks(1) == 0).any()
    (pixels, pixel_bytes), (_, mask_bytes) = _tiff_blocks(path)
    assert pixels == sorted(pixels)
    live = sum(pixel_bytes) + sum(mask_bytes)
    assert path.stat().st_size - live < 8192, "blocks written more than once"
