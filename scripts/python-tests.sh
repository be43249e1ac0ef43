#!/usr/bin/env bash
# The Python package's tests (python/): a virtual environment under the cargo target dir with
# the test dependencies pinned (made on first use, reused after), the Rust half's formatting and
# lints (its own workspace, so the root's gates do not cover it), `pip install ./python` (the
# README's command), then pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${CARGO_TARGET_DIR:-target}/python-venv
pins=("gymnasium==1.4.0" "numpy==2.4.6" "pytest==9.2.0")
if ! "$venv/bin/python" -c "
import sys, importlib.metadata as m
sys.exit(any(m.version(p.split('==')[0]) != p.split('==')[1] for p in sys.argv[1:]))
" "${pins[@]}" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "${pins[@]}"
fi
# PyO3's build script asks this interpreter for the Python it builds against.
export PYO3_PYTHON
PYO3_PYTHON="$(cd "$venv/bin" && pwd)/python"
(cd python && cargo fmt --check && cargo clippy --release --locked --all-targets -- -D warnings)
"$venv/bin/pip" install --quiet --force-reinstall --no-deps ./python
"$venv/bin/pytest" python/tests -q -p no:cacheprovider
