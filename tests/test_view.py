"""Map pages: ``dus view`` for every result kind, the demo's page and the live map, opened in
headless Chromium (the OS's package, driven by Playwright) with every request off loopback
blocked; the bad inputs of ``dus view`` and ``dus track --web``.

Browser tests carry the ``browser`` marker and skip, saying why, where no Chromium or no
Playwright is installed (``apt-get install chromium``; ``.ci/run`` does it where it can). With
``DUS_SCREENSHOTS=DIR`` they also save each page's screenshot there (the README's pictures).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import time
import urllib.error
import urllib.request
from dataclasses import replace
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

from catalog.livemap import LiveMap, live_page, parse_address
from catalog.resultmap import open_result, result_kind
from catalog.store import DistrictCatalog
from localize.gnss import GnssFix
from localize.links import MessageLog
from localize.trackreport import read_track_csv

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]
LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")


def find_chromium() -> str | None:
    for name in (os.environ.get("DUS_CHROMIUM"), "chromium", "chromium-browser", "google-chrome", "chrome"):
        if name and (path := shutil.which(name)):
            return path
    return None


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium, or a skip that says why there is none."""
    exe = find_chromium()
    if exe is None:
        pytest.skip("no Chromium for the browser tests (apt-get install chromium, or DUS_CHROMIUM=PATH)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("Playwright is not installed (pip install playwright): no browser tests")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Page:
    """A page in the browser with every request off loopback aborted, and what went wrong recorded."""

    def __init__(self, browser, width: int = 1100, height: int = 760) -> None:
        self.page = browser.new_page(viewport={"width": width, "height": height})
        self.errors: list[str] = []
        self.failed: list[str] = []
        self.blocked: list[str] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("requestfailed", lambda r: self.failed.append(r.url))
        self.page.route("**/*", self._route)

    def _route(self, route) -> None:
        u = urlparse(route.request.url)
        if u.scheme in ("file", "data") or (u.scheme in ("http", "https", "ws") and u.hostname in LOOPBACK):
            route.continue_()
        else:
            self.blocked.append(route.request.url)
            route.abort()

    def open(self, url: str) -> None:
        self.page.goto(url)
        self.page.wait_for_selector("body[data-maps-ready]", timeout=20_000)
        self.page.wait_for_timeout(300)  # overlays decode, tiles settle

    def count(self, css: str) -> int:
        return self.page.locator(css).count()

    def click_one(self, css: str) -> None:
        """Click, as a user would, the first ``css`` element that nothing covers at its centre."""
        i = self.page.evaluate("""css => Array.from(document.querySelectorAll(css)).findIndex(el => {
            const r = el.getBoundingClientRect();
            return r.width > 0 && document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2) === el; })""", css)
        assert i >= 0, f"every {css} is covered"
        self.page.locator(css).nth(i).click(force=True)

    def screenshot(self, name: str, tmp: Path, keep: bool = True) -> np.ndarray:
        """The viewport as RGB (``name``: a .jpg); with ``keep``, also written to ``$DUS_SCREENSHOTS``
        when set."""
        from PIL import Image

        jpg = self.page.screenshot(type="jpeg", quality=80)
        out = os.environ.get("DUS_SCREENSHOTS")
        if out and keep:
            Path(out).mkdir(parents=True, exist_ok=True)
            Path(out, name).write_bytes(jpg)
        (tmp / name).write_bytes(jpg)
        return np.asarray(Image.open(io.BytesIO(jpg)).convert("RGB"))

    def clean(self) -> None:
        assert self.errors == [], self.errors
        assert self.failed == [], self.failed
        assert self.blocked == [], self.blocked

    def close(self) -> None:
        self.page.close()


def _points(path: Path) -> int:
    return sum((f.get("geometry") or {}).get("type") == "Point" for f in json.loads(path.read_text())["features"])


@pytest.fixture(scope="module")
def results(demo_flight, tmp_path_factory):
    """Every result kind from the demo's flight stage: its catalog, flight folder and track, a
    message log of the track's fixes, and an evaluate-retrieval folder (4 query windows)."""
    from catalog.cli import main

    out, _ = demo_flight
    cat = out / "flight-catalog"
    tmp = tmp_path_factory.mktemp("results")
    ev = tmp / "ev"
    d = DistrictCatalog.open(cat).district("nasr-city")
    store = next(p for p in (cat / "nasr-city").glob("store-*.h5"))
    with pytest.raises(SystemExit) as exc:
        main(["evaluate-retrieval", "--store", str(store), "--query-map", str(d.artefacts["query-map"].path),
              "--per-district", "4", "--out-dir", str(ev)])
    assert exc.value.code == 0
    log = MessageLog(tmp / "messages.geojsons")
    for f in read_track_csv(out / "track.csv"):
        tracking = f.lon is not None
        log.write(GnssFix(unix_s=1.8e9 + f.time_s, flight_s=f.time_s, fix_type=3 if tracking else 0,
                          lat=f.lat, lon=f.lon, sigma_m=f.sigma_m, horiz_accuracy_m=f.radius95_m, frame=f.frame),
                  f.seconds if tracking else None)
    log.close()
    return {"catalog": cat, "flight": out / "flight", "track": out / "track.geojson", "evaluation": ev,
            "positions": ev / "positions.geojson", "messages": tmp / "messages.geojsons"}


def test_each_result_kind_is_told_and_drawn(results):
    cat = DistrictCatalog.open(results["catalog"])
    for kind in ("catalog", "flight", "track", "evaluation", "positions", "messages"):
        assert result_kind(results[kind]) == kind
        res = open_result(results[kind], None if kind == "catalog" else cat, overlay_px=64)
        names = [ly.name for ly in res.view.layers]
        assert "districts" in names and "reference maps" in names, (kind, names)
        (s, w), (n, e) = res.view.to_dict()["bounds"]
        assert s < n and w < e
    track = open_result(results["track"])
    frames = [f["properties"] for f in json.loads(results["track"].read_text())["features"]
              if "state" in (f.get("properties") or {})]
    pos = next(ly for ly in track.view.layers if ly.name == "tracked positions")
    assert len(pos.features) == sum(p["lon"] is not None for p in frames)
    # each error line runs from the truth to the position, coloured by the error the track recorded
    errs = next(ly for ly in track.view.layers if ly.name == "error lines")
    for f, line in zip([p for p in frames if p["lon"] is not None and p["true_lon"] is not None], errs.features):
        assert line["geometry"]["coordinates"] == [[f["true_lon"], f["true_lat"]], [f["lon"], f["lat"]]]
    ev = open_result(results["evaluation"])
    q = json.loads((results["evaluation"] / "retrieval.json").read_text())["queries"]
    assert str(len(q)) in ev.view.title and f"median {np.median([x['error_m'] for x in q]):.1f} m" in ev.view.note


@pytest.mark.browser
def test_result_pages_open_offline_in_a_browser(results, browser, tmp_path, run_dus):
    """Each page: no console error, no failed or outside request; one marker per point; a click
    shows its numbers; the layer switcher hides a layer; the legend, scale bar and a non-blank map."""
    want = {  # result -> (marker class, how many, layer to switch off, a popup's row)
        "evaluation": ("dus-predicted", _points(results["positions"]), "predicted positions", "error"),
        "track": ("dus-position", _points(results["track"]), "tracked positions", "95 % radius"),
        "flight": ("dus-frame", _points(results["flight"] / "poses.geojson"), "frames (true positions)", "altitude"),
        "messages": ("dus-fix", sum(1 for r in results["messages"].read_text().split("\x1e") if '"Point"' in r),
                     "fixes sent", "horizontal accuracy"),
        "catalog": ("dus-district", len(DistrictCatalog.open(results["catalog"]).districts()), "districts", "slug"),
    }
    for kind, (cls, n, layer, row) in want.items():
        page = tmp_path / f"{kind}.html"
        args = ["view", results[kind], "-o", page] + (["-c", results["catalog"]] if kind != "catalog" else [])
        code, out, err = run_dus(args)
        assert code == 0, err
        p = Page(browser)
        try:
            p.open(page.as_uri())
            assert n > 0 and p.count(f".{cls}") == n, (kind, p.count(f".{cls}"), n)
            assert p.count(".leaflet-control-scale") == 1 and p.page.locator(".dus-legend").is_visible()
            p.click_one(f".{cls}")
            popup = p.page.locator(".leaflet-popup-content")
            popup.wait_for(timeout=5000)
            assert row in popup.inner_text(), (kind, popup.inner_text())
            p.page.locator(".leaflet-popup-close-button").click()
            if kind != "catalog":
                assert p.count(".dus-overlay") >= 1  # the reference maps, inside the page
            shot = p.screenshot(f"view-{kind}.jpg", tmp_path)
            assert shot.std() > 10, kind  # a map, not a blank page
            p.page.get_by_label(layer, exact=True).uncheck()
            assert p.count(f".{cls}") == 0
            p.page.get_by_label(layer, exact=True).check()
            assert p.count(f".{cls}") == n
            p.clean()
        finally:
            p.close()


@pytest.mark.browser
def test_the_demos_page_opens_offline(demo_flight, browser, tmp_path):
    """The demo's index.html (here: the report of its flight stage, as the demo writes it)."""
    from catalog.demoreport import flight_markdown, report_page

    out, result = demo_flight
    md = "# demo\n\ntext\n\n## A flight across a district boundary\n\n" + flight_markdown(result) + "\n"
    page = report_page(out, md)
    p = Page(browser)
    try:
        p.open(page.as_uri())
        assert p.page.locator("table").first.is_visible()  # the report's table, as HTML
        assert p.count(".dus-map") == 1 and p.count(".dus-position") == _points(out / "track.geojson")
        assert p.screenshot("report-page.jpg", tmp_path, keep=False).std() > 10
        p.clean()
    finally:
        p.close()


@pytest.mark.slow
@pytest.mark.browser
def test_the_demo_ends_with_a_page_that_opens_offline(browser, tmp_path):
    """``dus demo`` as a user runs it (a new folder, an empty tile cache): its last line names
    index.html, which opens offline with the report and its two maps."""
    import subprocess
    import sys

    env = {**os.environ, "DUS_CACHE_DIR": str(tmp_path / "cache")}
    out = tmp_path / "demo"
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "catalog", "demo", "--out-dir", str(out)], env=env,
                         capture_output=True, text=True, timeout=900)
    print(f"dus demo: {time.perf_counter() - t0:.0f} s")  # the README's figure; never asserted
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stderr.strip().splitlines()[-1].count(str(out / "index.html")) == 1  # the log goes to stderr
    r = json.loads((out / "report.json").read_text())
    p = Page(browser)
    try:
        p.open((out / "index.html").as_uri())
        assert p.count(".dus-map") == 2
        assert p.count(".dus-predicted") == r["stages"]["retrieval"]["queries"] == _points(out / "positions.geojson")
        assert p.count(".dus-position") == _points(out / "track.geojson") > 0
        assert p.page.locator("img[alt=confusion]").evaluate("i => i.naturalWidth") > 0  # the report's own figures
        p.page.locator(".dus-map").first.scroll_into_view_if_needed()
        p.page.locator(".dus-zoomto a", has_text="Heliopolis").first.click()  # the districts lie km apart
        p.page.wait_for_timeout(500)
        assert p.screenshot("demo-page.jpg", tmp_path).std() > 10
        p.clean()
    finally:
        p.close()


@pytest.mark.browser
def test_the_live_map_follows_a_replayed_flight(demo_flight, browser, tmp_path):
    """The demo flight's frames and fixes replayed into the live map: the marker moves, the state
    goes lost -> tracking -> lost; a viewer that never reads does not slow the publisher."""
    out, _ = demo_flight
    cat = DistrictCatalog.open(out / "flight-catalog")
    frames = read_track_csv(out / "track.csv")
    states = [f.state for f in frames]
    first = states.index("tracking")
    back = next((i for i in range(first, len(frames)) if states[i] != "tracking"), None)
    if back is None:  # the track held to the end: the replay ends as if the drone flew off the map
        last = frames[-1]
        frames.append(replace(last, frame=last.frame + 1, time_s=last.time_s + 1.0, state="lost", mode="search",
                              fix=False, lon=None, lat=None, sigma_m=None, radius95_m=None, district=None))
        back = len(frames) - 1
    assert states[0] != "tracking"
    maps = {d.slug: d.artefacts["reference-map"].path for d in cat.districts() if "reference-map" in d.artefacts}
    with LiveMap(live_page(cat), "127.0.0.1", 0, tiles=maps) as live:
        p = Page(browser)
        stalled = socket.create_connection(("127.0.0.1", int(urlparse(live.url).port)))
        stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")  # and never reads
        try:
            p.open(live.url)
            status = p.page.locator(".dus-status")

            def replay(k: int) -> None:
                f = frames[k]
                live.frame(f)
                live.message(GnssFix(unix_s=1.8e9 + f.time_s, flight_s=f.time_s, fix_type=3 if f.lon is not None else 0,
                                     lat=f.lat, lon=f.lon, horiz_accuracy_m=f.radius95_m, frame=f.frame),
                             f.seconds if f.lon is not None else None)

            for k in range(first):
                replay(k)
            p.page.wait_for_function("document.querySelector('.dus-status').dataset.state === 'lost' || "
                                     "document.querySelector('.dus-status').dataset.state === 'tentative'")
            replay(first)
            p.page.wait_for_function("document.querySelector('.dus-status').dataset.state === 'tracking'")
            at = p.page.evaluate("() => window.dusMaps[0].live.marker.getLatLng()")
            assert abs(at["lat"] - frames[first].lat) < 1e-9 and abs(at["lng"] - frames[first].lon) < 1e-9
            for k in range(first + 1, back):
                replay(k)
            p.page.wait_for_function(f"window.dusMaps[0].live.frames === {back}")
            moved = p.page.evaluate("() => window.dusMaps[0].live.marker.getLatLng()")
            assert abs(moved["lng"] - frames[back - 1].lon) < 1e-9 and moved != at
            assert p.page.evaluate("() => window.dusMaps[0].live.trail.getLatLngs().length") == back - first
            p.page.wait_for_function("document.querySelectorAll('.leaflet-tile-loaded').length > 0")
            p.screenshot("live.jpg", tmp_path)
            t0 = time.perf_counter()
            for _ in range(2000):  # the stalled viewer's queue fills and drops; the publisher goes on
                live.publish("fix", {"unix_s": time.time(), "fix_type": 0})
            assert time.perf_counter() - t0 < 2.0
            replay(back)
            p.page.wait_for_function("document.querySelector('.dus-status').dataset.state !== 'tracking'")
            assert status.get_attribute("data-state") in ("lost", "tentative")
            assert "Hz" in status.inner_text()
            p.clean()
        finally:
            stalled.close()
            p.close()
        # read-only: nothing but the page, its events and the catalog's tiles
        for path, code in (("/etc/passwd", 404), ("/tiles/../catalog.json", 404), ("/tiles/1/5/5.png", 404)):
            with pytest.raises(urllib.error.HTTPError) as exc:
                urllib.request.urlopen(live.url.rstrip("/") + path, timeout=5)
            assert exc.value.code == code, path
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(urllib.request.Request(live.url + "events", data=b"x", method="POST"), timeout=5)
        assert exc.value.code == 405
        with pytest.raises(urllib.error.HTTPError) as exc:  # a name rebound to loopback (DNS rebinding)
            urllib.request.urlopen(urllib.request.Request(live.url, headers={"Host": "evil.example"}), timeout=5)
        assert exc.value.code == 403


def test_bad_results_and_a_taken_port_are_one_line(results, tmp_path, run_dus, demo_flight):
    out, _ = demo_flight
    (tmp_path / "other.json").write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [1, 2]}, "properties": {"a": 1}}]}))
    (tmp_path / "empty.geojson").write_text('{"type": "FeatureCollection", "features": []}')
    (tmp_path / "table.csv").write_text("a,b\n1,2\n")
    (tmp_path / "folder").mkdir()
    far = json.loads(results["track"].read_text())
    for f in far["features"]:
        if (f.get("geometry") or {}).get("type") == "Point":
            f["geometry"]["coordinates"][1] += 1.0
        for k in ("lat", "true_lat"):
            if f["properties"].get(k) is not None:
                f["properties"][k] += 1.0
    (tmp_path / "far.geojson").write_text(json.dumps(far))
    cases = {
        "other.json": "not a result dus writes", "empty.geojson": "holds no feature", "table.csv": "not a message log",
        "folder": "not a result dus writes", "missing.geojson": "no such file", "far.geojson": "none of the",
    }
    for name, needle in cases.items():
        code, _, err = run_dus(["view", tmp_path / name, "-c", results["catalog"], "-o", tmp_path / "p.html"])
        assert code == 2 and needle in err and len(err.splitlines()) == 1, (name, err)
        assert not (tmp_path / "p.html").exists()
    code, _, err = run_dus(["view", results["track"], "-o", tmp_path / "p.png"])
    assert code == 2 and ".html" in err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        code, _, err = run_dus(["track", results["flight"], "-c", results["catalog"], "--web", f"127.0.0.1:{port}",
                                "-o", tmp_path / "t.geojson"])
    assert code == 2 and "port is taken" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "t.geojson").exists()
    assert parse_address("8080") == ("127.0.0.1", 8080) and parse_address("[::1]:9") == ("::1", 9)
    code, _, err = run_dus(["track", results["flight"], "-c", results["catalog"], "--web", "nope",
                            "-o", tmp_path / "t.geojson"])
    assert code == 2 and "[HOST:]PORT" in err


def test_catalog_maps_as_tiles_and_web_maps_by_name(results):
    """``dus serve -c``'s tiles (the GeoTIFFs warped to Web Mercator) hold the map's own pixels;
    xyzservices names resolve to their templates for ``--basemap`` and ``dus fetch``."""
    import mercantile
    import rasterio
    from PIL import Image
    from rasterio.warp import transform

    from catalog.webmap import tile_layer
    from geotiles.errors import ProviderError
    from geotiles.providers import resolve_provider
    from geotiles.server import TileServer
    from geotiles.sources import maps_source

    d = DistrictCatalog.open(results["catalog"]).district("nasr-city")
    path = d.artefacts["reference-map"].path
    w, s, e, n = d.bbox
    lon, lat = w + 0.37 * (e - w), s + 0.61 * (n - s)
    tile = mercantile.tile(lon, lat, 17)
    with TileServer(maps_source([path])) as srv:
        body = urllib.request.urlopen(srv.template("xyz", "png").format(z=17, x=tile.x, y=tile.y), timeout=10).read()
        with pytest.raises(urllib.error.HTTPError):  # no map there: no tile
            urllib.request.urlopen(srv.template("xyz", "png").format(z=17, x=1, y=1), timeout=10)
    img = np.asarray(Image.open(io.BytesIO(body)))
    assert img.shape == (256, 256, 4) and (img[..., 3] == 255).all()
    b = mercantile.xy_bounds(tile)
    with rasterio.open(path) as src:
        for fx, fy in ((0.25, 0.25), (0.5, 0.5), (0.8, 0.3)):  # tile pixel -> map pixel, same colour
            x, y = b.left + fx * (b.right - b.left), b.top - fy * (b.top - b.bottom)
            (mx,), (my,) = transform("EPSG:3857", src.crs, [x], [y])
            want = next(src.sample([(mx, my)]))[:3].astype(np.float64)
            got = img[int(fy * 256), int(fx * 256), :3].astype(np.float64)
            assert np.abs(got - want).mean() < 25, (got, want)
    p = resolve_provider("Esri.WorldImagery")
    assert p.template.endswith("/tile/{z}/{y}/{x}") and "Esri" in p.terms
    assert resolve_provider("openstreetmap.mapnik").template == "https://tile.openstreetmap.org/{z}/{x}/{y}.png"
    with pytest.raises(ProviderError, match="xyzservices knows none"):
        resolve_provider("Nowhere.Tiles")
    layer = tile_layer("OpenStreetMap.Mapnik")
    assert layer.kind == "tiles" and not layer.visible and "OpenStreetMap" in layer.attribution
