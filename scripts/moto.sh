#!/usr/bin/env bash
# Installs the S3-compatible test server (moto's `moto_server`, from PyPI, pinned) into
# target/moto-venv on first use, and prints the path of its `moto_server`.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${CARGO_TARGET_DIR:-target}/moto-venv
version=5.1.22
if ! "$venv/bin/python" -c "import moto, sys; sys.exit(moto.__version__ != '$version')" 2>/dev/null; then
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet "moto[server]==$version" >&2
fi
echo "$(cd "$venv/bin" && pwd)/moto_server"
