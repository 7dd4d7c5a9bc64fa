#!/usr/bin/env bash
# Set up (if needed) and run the test suite, without the tests marked slow (the suite stays
# under 15 minutes on 2 cores). Extra arguments go to pytest: `bash scripts/test.sh -m slow`
# runs the slow ones (a second -m replaces the first), `-m ""` everything.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -q -m "not slow" "$@"
