"""The notebooks: stored without outputs, run headless on the small default (the demo's catalog
and the demo's flight, made by the session fixtures), each showing figures; and the
reproduction report generated from the same catalog."""

from __future__ import annotations

import json
import sys

import nbformat
import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "notebooks"))
import run as notebooks  # noqa: E402

#: The small default CI runs them on (the parameter cells document the full defaults).
SMALL = {"02": {"WINDOWS": [300, 500], "TRAIN_PER_DISTRICT": 8, "TEST_PER_DISTRICT": 6, "VIEWS": 0},
         "03": {"PER_DISTRICT": 2}}


def test_notebooks_are_stored_without_outputs():
    assert [p.name[:2] for p in notebooks.NOTEBOOKS] == ["01", "02", "03", "04"]
    for p in notebooks.NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert all(not c.outputs and c.execution_count is None for c in code), f"{p.name} holds outputs"
        params = [c for c in code if "parameters" in c.metadata.get("tags", [])]
        assert len(params) == 1 and params[0] is code[0], p.name
        assert ("FLIGHT" if p.name.startswith("04") else "CATALOG") in params[0].source


@pytest.mark.slow
def test_notebooks_run_headless_and_show_figures(killed_demo, demo_flight, tmp_path):
    demo, _ = killed_demo
    flight, _ = demo_flight
    build = tmp_path / "build" / "notebooks"
    for p in notebooks.NOTEBOOKS:
        values = {"FLIGHT": str(flight)} if p.name.startswith("04") else {"CATALOG": str(demo / "catalog")}
        r = notebooks.run(p, build, {**values, **SMALL.get(p.name[:2], {})})
        assert r["figures"], f"{p.name} showed no figure"
        executed = nbformat.read(build / p.name, as_version=4)
        errors = [o for c in executed.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors
        assert all((build / "figures" / f).is_file() for f in map(lambda s: s.split("/")[-1], r["figures"]))
        assert any((build / p.stem).glob("*.png")), f"{p.name} saved no figure of its own"


@pytest.mark.slow
def test_reproduction_report_is_generated_from_the_catalog(killed_demo, tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import reproduction

    demo, _ = killed_demo
    out = tmp_path / "reproduction.md"
    reproduction.main(["--catalog", str(demo / "catalog"), "-o", str(out)])
    text = out.read_text()
    report = json.loads((demo / "report.json").read_text())
    acc = report["stages"]["classifier"]["cross_provider_accuracy"]
    assert "91.2%" in text and "200.75" in text and f"{acc:.1%}" in text
    assert f"{report['stages']['retrieval']['retrieval']['mean_m']:.1f} m mean" in text


@pytest.mark.slow
def test_notebooks_run_in_order_in_a_fresh_folder(tmp_path, monkeypatch):
    """As a new user would: no demo made before; 01 makes the demo its defaults name, 02 keeps the
    windows that catalog holds (and says which it left out), 04 flies the flight the demo lacks."""
    monkeypatch.chdir(tmp_path)
    build = tmp_path / "build" / "notebooks"
    for p in notebooks.NOTEBOOKS:
        small = {k: v for k, v in SMALL.get(p.name[:2], {}).items() if k != "WINDOWS"}  # the default windows
        r = notebooks.run(p, build, small)
        executed = nbformat.read(build / p.name, as_version=4)
        errors = [o for c in executed.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, (p.name, errors[:1])
        assert r["figures"], f"{p.name} showed no figure"
    assert (tmp_path / "demo-out" / "flight-catalog" / "catalog.json").is_file()
