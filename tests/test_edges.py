"""A frame over the edge of its map: the window cut off the frame's centre, where the centred one cannot fit."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from geotiles.geodesy import geodesic_m
from geotiles.maps import DistrictMap
from localize.featurestore import FeatureStore, StoreOptions, build_store
from localize.locate import Locator
from localize.search import upper_left, window_inland
from localize.views import share_on_image, shifted_view, to_network

#: The reference map keeps its columns from here on: the query map shows the ground west of them too.
CUT = 250


class _Store:
    """What views.to_network asks of a store."""

    def __init__(self, window_px: int, input_px: int, gsd_m: float) -> None:
        from localize.features import Grid

        self.grid, self.gsd_m = Grid(window_px=window_px, input_px=input_px, cell=32), gsd_m


@pytest.mark.parametrize("heading", [0.0, 37.0])
def test_a_shifted_view_is_the_view_about_that_point(heading):
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur((rng.random((401, 401, 3)) * 255).astype(np.uint8), (0, 0), 2)
    st, shift = _Store(200, 224, 1.0), (30.0, -20.0)
    view, on = shifted_view(image, 1.0, st, heading, shift)
    # the same image moved so that the point lies at its centre, cut about its centre
    a = np.radians(heading)
    dx = np.cos(a) * shift[0] + np.sin(a) * shift[1]
    dy = -np.sin(a) * shift[0] + np.cos(a) * shift[1]
    moved = cv2.warpAffine(image, np.float32([[1, 0, -dx], [0, 1, -dy]]), (401, 401), borderMode=cv2.BORDER_REFLECT)
    want = to_network(moved, 1.0, st, heading)
    assert np.abs(view.astype(float) - want.astype(float))[20:-20, 20:-20].mean() < 0.5
    assert on.all() and share_on_image(image.shape, 1.0, st, heading, shift) == 1.0
    # a window cut far off the centre lies partly off the image: the mask and the share agree
    view, on = shifted_view(image, 1.0, st, heading, (150.0, 40.0))
    share = share_on_image(image.shape, 1.0, st, heading, (150.0, 40.0))
    assert 0.5 < share < 0.95 and on.mean() == pytest.approx(share, abs=0.02)


@pytest.fixture(scope="module")
def edge_store(heliopolis, vgg, tmp_path_factory):
    """A store of 300 px windows over the reference map less its first CUT columns."""
    d = tmp_path_factory.mktemp("edge")
    with rasterio.open(heliopolis["reference"]) as src:
        w = Window(CUT, 0, src.width - CUT, src.height)
        profile = {**src.profile, "width": int(w.width), "height": int(w.height),
                   "transform": src.window_transform(w)}
        with rasterio.open(d / "reference.tif", "w", **profile) as dst:
            dst.write(src.read(window=w))
    return build_store(d / "reference.tif", d / "s.h5", vgg, StoreOptions(window_px=300, stride_px=30)).path


def _frame(heliopolis, col: float, row: float, side: int = 424) -> tuple[np.ndarray, float, tuple[float, float]]:
    """A north-up frame of the query map about its pixel (col, row): (RGB, gsd_m, its centre's lon/lat)."""
    with DistrictMap(heliopolis["query"]) as q:
        rgb, valid = q.read(Window(col - side / 2, row - side / 2, side, side))
        assert valid.all()
        lon, lat = q.georef.lonlat(col, row)
        return np.ascontiguousarray(rgb.transpose(1, 2, 0)), q.gsd_m, (float(lon), float(lat))


def test_a_frame_over_the_edge_is_found_with_a_shifted_window(edge_store, heliopolis, vgg):
    # the frame's centre lies 130 px inside the cut map: its centred 300 px window would start 20 px
    # past the edge, while the frame (424 px) reaches 62 px further in than that window
    image, gsd, (lon, lat) = _frame(heliopolis, CUT + 130, 400)
    with FeatureStore(edge_store) as st, Locator([st], vgg, refine=True) as loc:
        assert not window_inland(st, *upper_left(st, lon, lat))
        best = loc.locate(image, gsd, 0.0)[0]
        assert best.refined and best.offset_px is not None and best.offset_px[0] > 0  # cut east of the centre
        assert loc.inland(best)  # the matched window lies on the map, away from its edge
        assert geodesic_m(lon, lat, best.lon, best.lat) < 6
        # the tracker's step, from a prediction 15 m off: the same
        plon, plat = st.georef.lonlat(*(np.array(st.georef.px(lon, lat)) + [-8.0, 10.0]))
        near = loc.near(image, gsd, 0.0, st.district, float(plon), float(plat), 30.0)
        assert near is not None and near.offset_px is not None and loc.inland(near)
        assert geodesic_m(lon, lat, near.lon, near.lat) < 6
        # a frame centred farther out than the frame can reach: the tracker's step finds nothing there
        image, gsd, (lon, lat) = _frame(heliopolis, CUT + 40, 400)
        assert loc.near(image, gsd, 0.0, st.district, lon, lat, 20.0) is None


def test_a_new_track_searches_either_side_of_an_unlearnt_compass(edge_store, heliopolis, vgg):
    """A track on probation whose compass reads 11 degrees off (its bias not learnt yet): the search
    around its prediction at the compass heading is too unsure for a fix, the one 4 degrees
    nearer the truth is not; once the bias has been learnt, no such second search is made."""
    from localize.track import Tracker, TrackOptions, _Filter

    image, gsd, (lon, lat) = _frame(heliopolis, CUT + 260, 380)
    with FeatureStore(edge_store) as st, Locator([st], vgg, refine=True) as loc:
        def tracker(**options) -> Tracker:
            t = Tracker(loc, TrackOptions(**options))
            t.track = _Filter(t._xy(lon, lat) + [6.0, -4.0], np.zeros(2), 5.0, 1.0)
            t.probation, t.last_time = 2, 0.0
            return t

        plain = tracker(near_turn_deg=0.0)
        _, fix, answer = plain._tracking_step(image, gsd, 11.0, 1.0)
        assert not fix and (answer is None or answer.confidence < 0.45)
        turned = tracker()
        _, fix, answer = turned._tracking_step(image, gsd, 11.0, 1.0)
        assert fix and geodesic_m(lon, lat, answer.lon, answer.lat) < 6
        learnt = tracker()
        learnt.probation, learnt.heading_fixes = 0, 5
        _, fix, _ = learnt._tracking_step(image, gsd, 11.0, 1.0)
        assert not fix


def test_an_unsure_fix_whose_surroundings_disagree_is_refused(edge_store, heliopolis, vgg):
    """A near answer below ``context_sure`` is no fix when the frame's ground beyond the store's
    window disagrees with the map about it (``TrackOptions.context_fix``): the true frame agrees,
    the same window amid bare ground does not; a sure answer is not asked."""
    from dataclasses import replace

    from localize.track import Tracker, TrackOptions, _Filter

    image, gsd, (lon, lat) = _frame(heliopolis, CUT + 270, 380)
    pasted = np.full_like(image, 150)  # bare ground about it, as dus fly paints where no map covers
    h = image.shape[0] // 2
    pasted[h - 150:h + 150, h - 150:h + 150] = image[h - 150:h + 150, h - 150:h + 150]  # the store's window
    with FeatureStore(edge_store) as st, Locator([st], vgg, refine=True) as loc:
        t = Tracker(loc, TrackOptions(context_fix=0.22))
        t.track = _Filter(t._xy(lon, lat), np.zeros(2), 5.0, 1.0)
        answer = loc.near(image, gsd, 0.0, st.district, lon, lat, 30.0)
        assert answer is not None and answer.offset_px is None and geodesic_m(lon, lat, answer.lon, answer.lat) < 6
        unsure = replace(answer, confidence=0.6)
        assert not t._out_of_context(image, gsd, unsure)
        assert t._out_of_context(pasted, gsd, unsure)
        assert not t._out_of_context(pasted, gsd, replace(answer, confidence=0.8))
        assert not Tracker(loc, TrackOptions(context_fix=None))._out_of_context(pasted, gsd, unsure)
