#!/usr/bin/env bash
# Create .venv and install the project with everything it needs. Idempotent: a second run
# with an unchanged pyproject.toml does nothing. torch==2.13.0 goes in first, so nothing later
# pulls another build: DUS_TORCH=cpu (the default) takes the CPU build (PyTorch's CPU index, or a
# wheel the machine's pip already finds, as here, offline); DUS_TORCH=cuda takes PyPI's (on x86_64
# Linux a CUDA build of several GB; on macOS and most ARM boards the CPU build); DUS_TORCH_INDEX
# names another index (a CUDA version's at download.pytorch.org, a mirror).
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
# torch 2.13.0+cpu sorts above PyPI's 2.13.0, so beside PyPI the CPU index's build is the one taken
case "${DUS_TORCH:-cpu}" in
    cpu) where=(--extra-index-url "${DUS_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}") ;;
    cuda) where=(${DUS_TORCH_INDEX:+--index-url "$DUS_TORCH_INDEX"}) ;;
    *) echo "DUS_TORCH must be cpu or cuda, got ${DUS_TORCH}" >&2; exit 2 ;;
esac
.venv/bin/python -m pip install -q "${where[@]}" "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[ml,fast,cluster,drone,test]"
echo "$want" > "$stamp"
