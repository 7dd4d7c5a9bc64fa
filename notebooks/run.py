"""Execute the notebooks headless (nbclient) and write the executed copies and their figures.

The notebooks in git hold no outputs. This runs each one with its parameter cell (the cell
tagged ``parameters``) overridden, and writes ``OUT/NAME.ipynb`` (executed) and every figure
it shows as ``OUT/figures/NAME-K.png``; the figures each notebook saves itself land in
``OUT/NAME/``.

Run: .venv/bin/python notebooks/run.py [--catalog demo-out/catalog] [--flight demo-out]
     [--out build/notebooks] [--set NAME=VALUE ...] [NOTEBOOK ...]
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
NOTEBOOKS = sorted(HERE.glob("[0-9][0-9]-*.ipynb"))


def parameters(nb, values: dict[str, object]) -> None:
    """Override assignments in the cell tagged ``parameters`` (unknown names are added)."""
    cell = next(c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", []))
    lines, seen = [], set()
    for line in cell.source.splitlines():
        name = line.split("=", 1)[0].strip()
        if "=" in line and name in values:
            lines.append(f"{name} = {values[name]!r}  # set by notebooks/run.py")
            seen.add(name)
        else:
            lines.append(line)
    lines += [f"{k} = {v!r}  # set by notebooks/run.py" for k, v in values.items() if k not in seen]
    cell.source = "\n".join(lines)


def run(path: Path, out: Path, values: dict[str, object], timeout: int = 1200) -> dict:
    """Execute one notebook; returns its name, seconds and figure files."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    parameters(nb, {**values, "OUT": str(out / path.stem)})
    t = time.perf_counter()
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(Path.cwd())}}).execute()
    seconds = time.perf_counter() - t
    out.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, out / path.name)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    written = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            png = o.get("data", {}).get("image/png")
            if png:
                f = figs / f"{path.stem}-{len(written) + 1}.png"
                f.write_bytes(base64.b64decode(png))
                written.append(str(f))
    return {"notebook": path.name, "seconds": round(seconds, 1), "figures": written}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("notebooks", nargs="*", type=Path, help="Notebooks to run [default: all four].")
    ap.add_argument("--catalog", default=None, help="CATALOG of notebooks 01-03 [default: their own, demo-out/catalog].")
    ap.add_argument("--flight", default=None, help="FLIGHT of notebook 04 [default: demo-out].")
    ap.add_argument("--out", type=Path, default=Path("build/notebooks"))
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="Another parameter, as a Python literal (e.g. PER_DISTRICT=5, WINDOWS=[200,500]).")
    a = ap.parse_args(argv)
    import ast

    values: dict[str, object] = {}
    for item in a.set:
        k, v = item.split("=", 1)
        values[k.strip()] = ast.literal_eval(v)
    done = []
    for nb in a.notebooks or NOTEBOOKS:
        v = dict(values)
        if a.catalog and not nb.name.startswith("04"):
            v["CATALOG"] = a.catalog
        if a.flight and nb.name.startswith("04"):
            v["FLIGHT"] = a.flight
        v = {k: x for k, x in v.items() if k in nb.read_text()} if nb.exists() else v
        done.append(run(nb, a.out, v))
        print(json.dumps(done[-1]), file=sys.stderr)
    print(json.dumps(done, indent=2))


if __name__ == "__main__":
    main()
