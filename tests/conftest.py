"""Shared fixtures and helpers: the ``dus`` runner, loopback tile servers, generated maps and
tiles, the shared real data."""

from __future__ import annotations

import threading
from pathlib import Path

import mercantile
import numpy as np
import pytest
import rasterio
from affine import Affine

from geotiles.imaging import encode_png
from geotiles.server import Reply, TileServer
from geotiles.sources import pattern_rgb

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own tile cache, never the user's."""
    monkeypatch.setenv("DUS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))


@pytest.fixture
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED


@pytest.fixture(scope="session")
def vgg():
    """VGG16 with the packaged ImageNet weights."""
    from localize.backbones import load_backbone

    return load_backbone("vgg16", "packaged")


@pytest.fixture(scope="session")
def heliopolis(tmp_path_factory):
    """Reference and query renderings of one 768 px synthetic district, as GeoTIFFs in a
    catalog-style folder ``heliopolis/{reference,query}.tif``: {role: path}."""
    from geotiles import fetch
    from geotiles.synthetic import SyntheticCity

    d = tmp_path_factory.mktemp("maps") / "heliopolis"
    d.mkdir()
    spec = next(s for s in SyntheticCity("synthetic7", "reference", 768).districts if s.slug == "heliopolis")
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DUS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        for role in ("reference", "query"):
            out[role] = d / f"{role}.tif"
            fetch(f"synthetic:synthetic7/{role}@768", out[role], bbox=spec.bbox, zoom=17, crop=True, quiet=True)
    return out


@pytest.fixture(scope="session")
def demo_flight(tmp_path_factory):
    """The demo's flight stage: two adjoining 1024 px synthetic districts (west and east) built
    to the index stage, a 36-frame flight from 240 m west of the first's middle to 100 m east of
    the second's, tracked (tests/test_flight.py, and notebook 04)."""
    from catalog.demo import flight_stage

    out = tmp_path_factory.mktemp("demo-flight")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DUS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        result = flight_stage(out, single_every=0, log=lambda m: None)
    return out, result


@pytest.fixture(scope="session")
def killed_demo(tmp_path_factory):
    """``dus demo`` (640 px districts, no flight) SIGKILLed five times at seeded random moments of
    its first half, then rerun to the end (tests/test_kill.py; the notebooks read its catalog):
    (folder, number of kills, cache folder)."""
    from test_kill import DUS, env_with, run_killed, run_ok

    out = tmp_path_factory.mktemp("killed-demo") / "demo"
    cache = tmp_path_factory.mktemp("cache")
    cmd = [*DUS, "demo", "--out-dir", out, "--size", "640", "--no-flight", "-q"]
    kills = run_killed(cmd, env_with(cache), seed=2, window_s=(3.0, 15.0))
    run_ok(cmd, env_with(cache))
    return out, len(kills)


@pytest.fixture
def run_dus(capsys):
    """Run the ``dus`` console script in-process: ``code, out, err = run_dus([...])`` (err stripped)."""
    from catalog.cli import main

    def run(args) -> tuple[int, str, str]:
        with pytest.raises(SystemExit) as exc:
            main([str(a) for a in args])
        cap = capsys.readouterr()
        return exc.value.code, cap.out, cap.err.strip()

    return run


class RecordingSource:
    """A pattern-tile source that records requests; tiles in ``missing`` answer 404."""

    def __init__(self, missing=(), empty=(), no_content=()) -> None:
        self.missing, self.empty, self.no_content = set(missing), set(empty), set(no_content)
        self.requests: list[mercantile.Tile] = []
        self.lock = threading.Lock()

    def __call__(self, tile: mercantile.Tile):
        with self.lock:
            self.requests.append(tile)
        if tile in self.missing:
            return None
        if tile in self.empty:
            return Reply(200, b"")
        if tile in self.no_content:
            return Reply(204)
        return encode_png(pattern_rgb(tile))


@pytest.fixture
def serve():
    """Start TileServers on 127.0.0.1 for the test; all are stopped after it."""
    servers: list[TileServer] = []

    def start(source) -> TileServer:
        srv = TileServer(source).start()
        servers.append(srv)
        return srv

    yield start
    for s in servers:
        s.stop()


def leftovers(folder: Path) -> list[str]:
    """Temporary or partial files left in a folder."""
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith(".") or p.suffix == ".tmp")


#: The four ways a GeoTIFF marks invalid pixels (see geotiles.maps.MASK_KINDS).
MASK_KINDS = ("none", "nodata", "alpha", "internal")


def make_map(path, width, height, seed=0, crs="EPSG:3857", origin=(3_490_000.0, 3_510_000.0), res=1.19,
             hole=None, mask="internal", data=None):
    """A random RGB GeoTIFF; ``hole`` (r0, r1, c0, c1) is invalid, marked the ``mask`` way:
    ``internal`` (a mask band), ``alpha`` (a fourth band), ``nodata`` (0 in every band), or
    ``none`` (no mask at all: the hole is just black)."""
    rng = np.random.default_rng(seed)
    if data is None:
        data = rng.integers(1, 255, (3, height, width), dtype=np.uint8)
    data = data.copy()
    valid = np.ones((height, width), bool)
    if hole:
        r0, r1, c0, c1 = hole
        valid[r0:r1, c0:c1] = False
        data[:, ~valid] = 0
    profile = dict(driver="GTiff", width=width, height=height, count=3, dtype="uint8", crs=crs,
                   transform=Affine(res, 0, origin[0], 0, -res, origin[1]), tiled=True, blockxsize=128,
                   blockysize=128)
    if mask == "alpha":
        profile.update(count=4, photometric="RGB", alpha="YES")
    elif mask == "nodata":
        profile.update(nodata=0)
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True):
        with rasterio.open(path, "w", **profile) as ds:
            ds.write(data, (1, 2, 3))
            if mask == "alpha":
                ds.write(valid.astype(np.uint8) * 255, 4)
            elif mask == "internal":
                ds.write_mask(valid.astype(np.uint8) * 255)
    return path


def gdal_tms_xml(url: str, zoom: int, bands: int = 3) -> str:
    """A GDAL WMS-driver service description for an XYZ server."""
    half = 20037508.342789244
    return f"""<GDAL_WMS>
  <Service name="TMS"><ServerUrl>{url}</ServerUrl></Service>
  <DataWindow>
    <UpperLeftX>{-half}</UpperLeftX><UpperLeftY>{half}</UpperLeftY>
    <LowerRightX>{half}</LowerRightX><LowerRightY>{-half}</LowerRightY>
    <TileLevel>{zoom}</TileLevel><TileCountX>1</TileCountX><TileCountY>1</TileCountY><YOrigin>top</YOrigin>
  </DataWindow>
  <Projection>EPSG:3857</Projection><BlockSizeX>256</BlockSizeX><BlockSizeY>256</BlockSizeY>
  <BandsCount>{bands}</BandsCount><ZeroBlockHttpCodes>204,404</ZeroBlockHttpCodes><MaxConnections>4</MaxConnections>
</GDAL_WMS>"""


def pyramid_bbox(root, zoom):
    """The lon/lat bbox of every tile a pyramid folder holds at ``zoom``, and the tiles."""
    tiles = [mercantile.Tile(int(p.parent.name), int(p.stem), zoom) for p in (root / str(zoom)).glob("*/*.png")]
    bounds = [mercantile.bounds(t) for t in tiles]
    eps = 1e-9  # keep the box strictly inside the outer tiles' edges
    return (min(b.west for b in bounds) + eps, min(b.south for b in bounds) + eps,
            max(b.east for b in bounds) - eps, max(b.north for b in bounds) - eps), tiles


def png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width`` x ``height`` px (its one data chunk is tiny)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b"")
