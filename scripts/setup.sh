#!/usr/bin/env bash
# Create .venv and install the project with everything it needs. Idempotent: a second run
# with an unchanged pyproject.toml does nothing. torch==2.13.0 (CPU build) goes in first,
# so nothing later pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.dus-installed
want=$(sha256sum pyproject.toml | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c "import geotiles, localize, catalog, torch" 2>/dev/null; then
    exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[ml,cluster,test]"
echo "$want" > "$stamp"
