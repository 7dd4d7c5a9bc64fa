"""The demo end to end, on small districts."""

import json

import pytest

from catalog.demo import run_demo


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path):
    r = run_demo(tmp_path / "demo", size_px=640, flight=False, log=lambda m: None)  # the flight: test_flight.py
    out = tmp_path / "demo"
    assert json.loads((out / "report.json").read_text())["stac_items_valid"] == 7
    assert (out / "report.md").read_text().startswith("# Deep Urban Signatures")
    assert len(list((out / "thumbnails").glob("*.png"))) == 14 and (out / "districts.png").is_file()
    assert r["colour_histogram_baseline"]["knn"] < 0.6  # colour alone does not solve it
    assert r["stages"]["classifier"]["cross_provider_accuracy"] > 0.8
    q = r["stages"]["retrieval"]
    pos = json.loads((out / "positions.geojson").read_text())
    assert pos["type"] == "FeatureCollection" and len(pos["features"]) == q["queries"] == 7 * 6
    assert q["refined"]["median_m"] < 10 and q["retrieval"]["mean_m"] < 100
    assert "## Where in the district?" in (out / "report.md").read_text()
    assert "flight" not in r["stages"]
