"""Structure search: orientation fields, their correlation over a whole map, maps described in bands."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import make_map

from geotiles.maps import DistrictMap
from localize import structure
from localize.structure import (
    BORDER,
    StructureMap,
    describe_map,
    orientation_field,
    query_template,
)


def parcels(seed: int, size: int, levels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A seeded patchwork of fields (size, size, 3) uint8 crossed by a few straight roads, and its
    parcel ids; ``levels`` recolours the parcels (one grey per parcel), as a later year's crops
    would, and leaves the roads."""
    rng = np.random.default_rng(seed)
    ids = np.zeros((size, size), np.int64)
    rows = np.sort(rng.choice(np.arange(8, size - 8), size // 25, replace=False))
    for k, (a, b) in enumerate(zip(np.r_[0, rows], np.r_[rows, size])):
        cols = np.sort(rng.choice(np.arange(8, size - 8), size // 20, replace=False))
        for m, (c, d) in enumerate(zip(np.r_[0, cols], np.r_[cols, size])):
            ids[a:b, c:d] = k * 1000 + m
    _, ids = np.unique(ids, return_inverse=True)
    ids = ids.reshape(size, size)
    first = rng.integers(30, 226, ids.max() + 1)  # drawn either way: the roads stay where they are
    grey = (first if levels is None else levels)[ids].astype(np.float32)
    for _ in range(size // 50):
        p, q = rng.integers(0, size, 2), rng.integers(0, size, 2)
        cv2.line(grey, (int(p[0]), 0), (int(q[0]), size - 1), 240.0, 2)
    grey += rng.normal(0, 4, ids.shape)
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, 2), ids


def similarity(f: np.ndarray, g: np.ndarray) -> float:
    """The normalised correlation of two fields (what the search scores)."""
    return float(np.real(np.vdot(f, g)) / (np.linalg.norm(f) * np.linalg.norm(g)))


def test_field_ignores_polarity_and_contrast():
    img, _ = parcels(0, 160)
    f = orientation_field(img)
    # an edge is the same edge whichever side is brighter, and however strong
    assert np.allclose(orientation_field(255 - img), f, atol=1e-5)
    dim = (img.astype(np.float32) * 0.4 + 60).astype(np.uint8)
    assert similarity(orientation_field(dim), f) > 0.95
    assert similarity(orientation_field(np.roll(img, (4, 4), axis=(0, 1))), f) < 0.5  # unlike one moved 4 px
    assert np.abs(f).max() > 0.5  # not a field of zeros


def test_field_turns_with_the_image():
    img, _ = parcels(1, 160)
    f = orientation_field(img)
    # a quarter turn turns every edge by 90 degrees: the doubled angle by 180, the field's sign
    g = orientation_field(np.ascontiguousarray(np.rot90(img)))
    inner = (slice(10, -10), slice(10, -10))
    assert np.allclose(g[inner], -np.rot90(f)[inner], atol=1e-4)


def test_window_is_found_after_every_parcel_changed():
    img, ids = parcels(2, 400)
    sm = StructureMap(orientation_field(img), np.ones(img.shape[:2], np.float32), 1.0)
    later = np.random.default_rng(9).integers(30, 226, ids.max() + 1)  # every field another crop
    new, _ = parcels(2, 400, levels=later)
    for col, row in ((37, 211), (250, 40), (150, 150)):
        s = sm.scores(query_template(new[row:row + 100, col:col + 100]))
        best = sm.peaks(s, 3, exclusion_px=20)
        assert (best[0].col, best[0].row) == (col, row)
        assert best[0].score > 0.5 and best[0].score - best[1].score > 0.1
        assert sm.at(s, best[0].col, best[0].row) == pytest.approx(best[0].score)
        assert all(max(abs(a.col - b.col), abs(a.row - b.row)) > 20 for a in best for b in best if a is not b)


def test_windows_on_invalid_pixels_score_nothing():
    img, _ = parcels(3, 200)
    valid = np.ones((200, 200), np.float32)
    valid[:, :60] = 0
    sm = StructureMap(orientation_field(img), valid, 1.0)
    s = sm.scores(query_template(img[50:150, 20:120]))  # the true place is 40% invalid
    assert s.shape == (200 - 91, 200 - 91)
    assert np.isneginf(s[:, :60 - BORDER]).all() and np.isfinite(s[:, 70:]).all()
    assert sm.peaks(s, 1, 10)[0].col >= 60 - BORDER - 5


@pytest.mark.parametrize("mask", ["none", "internal"])
def test_map_described_in_bands_equals_one_pass(tmp_path, monkeypatch, mask):
    img, _ = parcels(4, 300)
    path = make_map(tmp_path / "m.tif", 300, 300, data=img.transpose(2, 0, 1), hole=(0, 30, 0, 300), mask=mask)
    whole = orientation_field(img * (np.arange(300) >= 30)[:, None, None].astype(np.uint8))
    monkeypatch.setattr(structure, "BAND_CELLS", 64)  # five bands with their halos
    with DistrictMap(path) as m:
        sm = describe_map(m, window_px=100)
    assert sm.cell_px == 1 and sm.shape == (300, 300)
    assert np.allclose(sm.field, whole, atol=1e-5)
    if mask == "internal":
        assert (sm.valid[:30] == 0).all() and (sm.valid[30:] == 1).all()
    else:
        assert (sm.valid == 1).all()


def test_cells_scale_with_the_window(tmp_path):
    img, _ = parcels(5, 320)
    path = make_map(tmp_path / "m.tif", 320, 320, data=img.transpose(2, 0, 1))
    with DistrictMap(path) as m:
        sm = describe_map(m, window_px=250)  # 2.5 map px per cell
    assert sm.cell_px == 2.5 and sm.shape == (128, 128)
